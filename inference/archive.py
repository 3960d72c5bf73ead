"""The checkpoint's zip archive, checked without torch: what a command can refuse at once.

`torch.save` writes a zip archive; torch.load allocates each member at the size the archive
declares. `check_archive` reads only the central directory, so `rig session --estimate` can
refuse a file that is no checkpoint (an image, a truncated download, a decompression bomb)
before anything starts, without importing torch into the session's process.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

# What a checkpoint's zip archive may declare, uncompressed, in all (and so in any one member).
# torch.load allocates each member at the size the archive declares and inflates it there, so a
# 2 MB file of deflated zeros declaring 1.5 GiB took serve/evaluate/export to 1.8 GB RSS before
# anything could refuse it. Measured (torch 2.13): the zoo's largest model checkpoint is 8.0 MB
# (resnet3d-s-w, resnet3d-st-w; 7.99 MB of weights), its training state (<out>.last.pt: weights,
# Adam moments, EMA) 32.0 MB; 256 MiB is 8 times the largest training state.
MAX_ARCHIVE_BYTES = 256 << 20


class CheckpointError(ValueError):
    """A file that is not a checkpoint of ours, or cannot be read or written as one.

    `path` is the file, `problem` what is wrong with it; str() is `"checkpoint <path>:
    <problem>"`, one line. `exit_code` 3 is rig.cli's "bad file or path".
    """

    exit_code = 3

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"checkpoint {self.path}: {problem}")


def _mib(n: int) -> str:
    return f"{n / (1 << 20):.1f} MiB"


def check_archive(path: str | os.PathLike, require_pickle: bool = False) -> None:
    """CheckpointError unless the sizes the archive declares (its central directory: no member
    is inflated here) stay within MAX_ARCHIVE_BYTES, in all and per member; `require_pickle`:
    and it holds the pickle torch.save writes (`<name>/data.pkl`)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            members = z.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError) as e:
        raise CheckpointError(path, f"not a readable zip archive ({e})") from None
    except OSError as e:
        raise CheckpointError(path, f"cannot be read ({e.strerror or e})") from None
    if not members:
        raise CheckpointError(path, "an empty zip archive, not a checkpoint written by rig train")
    largest = max(members, key=lambda m: m.file_size)
    total = sum(m.file_size for m in members)
    if total > MAX_ARCHIVE_BYTES:
        raise CheckpointError(
            path,
            f"refused before loading: its archive declares {total} bytes ({_mib(total)}) "
            f"uncompressed in {len(members)} members, the largest {largest.filename!r} of "
            f"{largest.file_size} bytes, in {path.stat().st_size} bytes on disk; a checkpoint "
            f"may declare at most {MAX_ARCHIVE_BYTES} bytes ({_mib(MAX_ARCHIVE_BYTES)})",
        )
    if require_pickle and not any(
        m.filename == "data.pkl" or m.filename.endswith("/data.pkl") for m in members
    ):
        raise CheckpointError(path, "a zip archive without data.pkl: not a checkpoint written by "
                                    "rig train (torch.save)")  # fmt: skip
