"""HDF5 files below the library: the superblock, who writes a file, and opens that cannot hang.

The HDF5 library trusts a file: cut short (a copy that stopped, a full disk), it reads the missing
bytes as zeros or, in SWMR mode, retries a failed checksum with a doubling sleep for minutes. So
the recorder looks at the file itself first (the superblock is a documented structure of a few
dozen bytes, "HDF5 File Format Specification", section II.A), and only then lets h5py touch it:

    read_superblock(path) -> Superblock   (versions 0, 1, 2, 3; SuperblockError otherwise)
        .end (the address one past the file's last byte), .truncated (file shorter than .end),
        .open_for_write / .swmr_write (v3 status flags: a writer has it open, or died with it so)
    clear_open_flags(path)   what `h5clear -s` does: the v2/v3 status flags cleared, the
                             checksum (Jenkins lookup3) rewritten, the end address raised to the
                             file's size when the file is longer
    writer_pids(path)        processes of this machine holding the file open for writing
                             (None when /proc cannot tell)
    open_swmr(path)          an SWMR read whose metadata retries are bounded (milliseconds)
    open_view(path, sb)      a read-only, plain (non-SWMR) open of a file as if `h5clear -s` had
                             run and as if it ran to its end address, missing bytes read as
                             zeros: which rows of it were really written is the caller's check
                             (`intact_rows`), the file itself is never changed
    intact_rows(ds, size)    leading rows of a chunked dataset whose chunks lie inside the file
"""

from __future__ import annotations

import contextlib
import ctypes
import io
import os
from dataclasses import dataclass

SIGNATURE = b"\x89HDF\r\n\x1a\n"
FLAG_WRITE = 0x01  # v3 status flags: the file is open for writing
FLAG_SWMR_WRITE = 0x04  # ... by an SWMR writer
SWMR_READ_ATTEMPTS = 24  # HDF5's retries sleep 1, 2, 4 ... ns: 24 tries sleep at most ~17 ms
MAX_USER_BLOCK = 1 << 40


class SuperblockError(ValueError):
    """The file is no HDF5 file, or its superblock is cut or damaged; the message says which."""

    def __init__(self, problem: str, kind: str):
        super().__init__(problem)
        self.problem, self.kind = problem, kind


@dataclass(frozen=True)
class Superblock:
    offset: int  # where it starts: 0, or past a user block (512, 1024, 2048 ...)
    version: int
    size_offsets: int
    flags: int  # file consistency / status flags
    base: int  # base address (absolute); other addresses are relative to it
    eof: int  # end-of-file address
    root: int  # root group object header (relative)
    file_size: int
    flags_at: int  # absolute positions of the flags, the end-of-file address, the checksum
    flags_len: int
    eof_at: int
    checksum_at: int | None  # None for versions 0 and 1 (no checksum)

    @property
    def end(self) -> int:
        """One past the last byte of the file's data: its size when whole. (The library stores
        it as the physical size, user block included, and compares it with the file's size.)"""
        return self.eof

    @property
    def truncated(self) -> bool:
        return self.file_size < self.end

    @property
    def open_for_write(self) -> bool:
        """A writer has the file open, or died with it open (v3 only: older ones keep no flags)."""
        return self.version >= 3 and bool(self.flags & FLAG_WRITE)

    @property
    def swmr_write(self) -> bool:
        return self.version >= 3 and bool(self.flags & FLAG_SWMR_WRITE)


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 `hashlittle`, HDF5's metadata checksum (H5_checksum_lookup3)."""
    m = 0xFFFFFFFF

    def rot(x: int, k: int) -> int:
        return ((x << k) | (x >> (32 - k))) & m

    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & m
    i = 0
    while n - i > 12:
        a = (a + int.from_bytes(data[i : i + 4], "little")) & m
        b = (b + int.from_bytes(data[i + 4 : i + 8], "little")) & m
        c = (c + int.from_bytes(data[i + 8 : i + 12], "little")) & m
        a = (a - c) & m ^ rot(c, 4)
        c = (c + b) & m
        b = (b - a) & m ^ rot(a, 6)
        a = (a + c) & m
        c = (c - b) & m ^ rot(b, 8)
        b = (b + a) & m
        a = (a - c) & m ^ rot(c, 16)
        c = (c + b) & m
        b = (b - a) & m ^ rot(a, 19)
        a = (a + c) & m
        c = (c - b) & m ^ rot(b, 4)
        b = (b + a) & m
        i += 12
    if n == i:
        return c  # only for an empty key: a key of 12k bytes ends in the final mix below
    rest = data[i:] + bytes(12 - (n - i))
    a = (a + int.from_bytes(rest[0:4], "little")) & m
    b = (b + int.from_bytes(rest[4:8], "little")) & m
    c = (c + int.from_bytes(rest[8:12], "little")) & m
    c = (c ^ b) - rot(b, 14) & m
    a = (a ^ c) - rot(c, 11) & m
    b = (b ^ a) - rot(a, 25) & m
    c = (c ^ b) - rot(b, 16) & m
    a = (a ^ c) - rot(c, 4) & m
    b = (b ^ a) - rot(a, 14) & m
    c = (c ^ b) - rot(b, 24) & m
    return c


def _uint(buf: bytes, at: int, size: int) -> int:
    return int.from_bytes(buf[at : at + size], "little")


def _preview(head: bytes) -> str:
    text = head[:24]
    if text and all(32 <= ch < 127 or ch in (9, 10, 13) for ch in text):
        return f"it starts with text {text.decode('ascii')!r}"
    return f"it starts with bytes {text[:12].hex(' ')}"


def read_superblock(path: str | os.PathLike) -> Superblock:
    """The superblock, read with plain file I/O (the HDF5 library is not involved)."""
    fd = os.open(os.fspath(path), os.O_RDONLY)
    try:
        size = os.fstat(fd).st_size
        if size == 0:
            raise SuperblockError("an empty file (0 bytes), not an HDF5 file", "not hdf5")
        at = 0
        while True:  # the signature is at 0 or past a user block of 512 * 2^k bytes
            if os.pread(fd, 8, at) == SIGNATURE:
                break
            at = 512 if at == 0 else at * 2
            if at >= size or at > MAX_USER_BLOCK:
                head = os.pread(fd, 64, 0)
                raise SuperblockError(
                    f"not an HDF5 file (no HDF5 signature; {_preview(head)})", "not hdf5"
                )
        buf = os.pread(fd, 256, at)
    finally:
        os.close(fd)

    def cut(need: int) -> None:
        if len(buf) < need:
            raise SuperblockError(
                f"truncated at byte {size}: the file ends inside its HDF5 superblock", "truncated"
            )

    cut(9)
    version = buf[8]
    if version in (0, 1):
        cut(24)
        so, sl = buf[13], buf[14]
        if so not in (2, 4, 8, 16) or sl not in (2, 4, 8, 16):
            raise SuperblockError(f"damaged HDF5 superblock (offset size {so})", "damaged")
        addr = 24 if version == 0 else 28
        cut(addr + 4 * so + 2 * so)
        base, _free, eof, _driver = (_uint(buf, addr + k * so, so) for k in range(4))
        root = _uint(buf, addr + 4 * so + so, so)  # root symbol table entry: name, then header
        return Superblock(
            at, version, so, _uint(buf, 20, 4), base, eof, root, size,
            at + 20, 4, at + addr + 2 * so, None,
        )  # fmt: skip
    if version in (2, 3):
        cut(12)
        so, sl = buf[9], buf[10]
        if so not in (2, 4, 8, 16) or sl not in (2, 4, 8, 16):
            raise SuperblockError(f"damaged HDF5 superblock (offset size {so})", "damaged")
        end = 12 + 4 * so
        cut(end + 4)
        if lookup3(buf[:end]) != _uint(buf, end, 4):
            raise SuperblockError("damaged HDF5 superblock (checksum mismatch)", "damaged")
        base, _ext, eof, root = (_uint(buf, 12 + k * so, so) for k in range(4))
        return Superblock(
            at, version, so, buf[11], base, eof, root, size, at + 11, 1, at + 12 + 2 * so,
            at + end,
        )  # fmt: skip
    raise SuperblockError(f"HDF5 superblock version {version}: this reader knows 0 to 3", "version")


def superblock_cleared(sb: Superblock, path: str | os.PathLike) -> dict[int, bytes]:
    """The bytes to write at which offsets for `h5clear -s`: flags cleared, end address raised
    to the file size when the file is longer, checksum recomputed (v2/v3)."""
    if sb.checksum_at is None:
        return {sb.flags_at: bytes(sb.flags_len)}
    n = sb.checksum_at - sb.offset
    with open(path, "rb") as f:
        f.seek(sb.offset)
        raw = bytearray(f.read(n))
    raw[sb.flags_at - sb.offset] = 0
    eof = max(sb.eof, sb.file_size)
    raw[sb.eof_at - sb.offset : sb.eof_at - sb.offset + sb.size_offsets] = eof.to_bytes(
        sb.size_offsets, "little"
    )
    return {sb.offset: bytes(raw) + lookup3(bytes(raw)).to_bytes(4, "little")}


def clear_open_flags(path: str | os.PathLike) -> Superblock:
    """`h5clear -s` in place (the library refuses a file whose writer died while it was open)."""
    sb = read_superblock(path)
    patches = superblock_cleared(sb, path)
    fd = os.open(os.fspath(path), os.O_RDWR)
    try:
        for at, data in patches.items():
            os.pwrite(fd, data, at)
        os.fsync(fd)
    finally:
        os.close(fd)
    return read_superblock(path)


def writer_pids(path: str | os.PathLike) -> list[int] | None:
    """PIDs on this machine with the file open for writing; None when /proc is not readable."""
    try:
        st = os.stat(path)
        procs = [p for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return None
    found = []
    for pid in procs:
        fd_dir = f"/proc/{pid}/fd"
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue
        for fd in fds:
            try:
                s = os.stat(f"{fd_dir}/{fd}")
                if (s.st_dev, s.st_ino) != (st.st_dev, st.st_ino):
                    continue
                with open(f"/proc/{pid}/fdinfo/{fd}") as info:
                    flags = next(int(x.split()[1], 8) for x in info if x.startswith("flags:"))
            except (OSError, StopIteration, ValueError):
                continue
            if flags & os.O_ACCMODE in (os.O_WRONLY, os.O_RDWR):
                found.append(int(pid))
                break
    return found


def _set_read_attempts():
    """H5Pset_metadata_read_attempts (h5py does not wrap it), from the library h5py loaded."""
    import h5py

    fn = ctypes.CDLL(h5py.h5p.__file__).H5Pset_metadata_read_attempts
    fn.argtypes = [ctypes.c_int64, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def open_swmr(path: str | os.PathLike):
    """An SWMR read open whose checksum retries are bounded to SWMR_READ_ATTEMPTS (HDF5's own
    default, 100 doubling sleeps, waits for minutes on a bad or cut file). Raises OSError when
    the bound cannot be set: then the caller does not open the file SWMR."""
    import h5py

    try:
        set_attempts = _set_read_attempts()
    except (OSError, AttributeError) as e:
        raise OSError(f"cannot bound HDF5's SWMR read retries: {e}") from e
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_LATEST, h5py.h5f.LIBVER_LATEST)
    if set_attempts(fapl.id, SWMR_READ_ATTEMPTS) < 0:
        raise OSError("H5Pset_metadata_read_attempts failed")
    fid = h5py.h5f.open(
        os.fsencode(os.fspath(path)), h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ, fapl=fapl
    )
    return h5py.File(fid)


class _View(io.RawIOBase):
    """The file read-only, with patched bytes laid over it and zeros from its end to `size`."""

    def __init__(self, path: str | os.PathLike, size: int, patches: dict[int, bytes]):
        super().__init__()
        self._fd = os.open(os.fspath(path), os.O_RDONLY)
        self.real_size = os.fstat(self._fd).st_size
        self.size = max(size, self.real_size)
        self._patches = patches
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        base = (0, self._pos, self.size)[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, b) -> int:
        mv = memoryview(b).cast("B")
        pos = self._pos
        n = max(0, min(len(mv), self.size - pos))
        got = 0
        while got < n and pos + got < self.real_size:
            k = os.preadv(self._fd, [mv[got:n]], pos + got)
            if k <= 0:
                break
            got += k
        mv[got:n] = bytes(n - got)
        for at, data in self._patches.items():
            lo, hi = max(at, pos), min(at + len(data), pos + n)
            if lo < hi:
                mv[lo - pos : hi - pos] = data[lo - at : hi - at]
        self._pos = pos + n
        return n

    def close(self) -> None:
        if not self.closed:
            with contextlib.suppress(OSError):
                os.close(self._fd)
        super().close()


def open_view(path: str | os.PathLike, sb: Superblock):
    """(h5py.File, view): a plain read of the file as `h5clear -s` would leave it, running to its
    end address. It cannot hang (no SWMR retries) and changes nothing on disk. Close the h5py
    file before the view."""
    import h5py

    view = _View(path, sb.end, superblock_cleared(sb, path) if sb.version >= 2 else {})
    try:
        return h5py.File(view, "r"), view
    except BaseException:
        view.close()
        raise


def intact_rows(ds, real_size: int) -> int:
    """Leading rows of a chunked, row-appended dataset whose chunks are all allocated and lie
    inside the first `real_size` bytes of the file (a chunk past the end was never written)."""
    n = int(ds.shape[0])
    if n == 0:
        return 0
    rows = int(ds.chunks[0]) if ds.chunks else n
    spans: dict[int, tuple[int, int]] = {}

    def seen(info) -> None:
        if info.byte_offset is not None:
            spans[int(info.chunk_offset[0]) // rows] = (int(info.byte_offset), int(info.size))

    try:
        if hasattr(ds.id, "chunk_iter"):
            ds.id.chunk_iter(seen)
        else:
            for i in range(ds.id.get_num_chunks()):
                seen(ds.id.get_chunk_info(i))
    except Exception:  # an index block past the end: the chunks seen so far stand
        pass
    good = 0
    for j in range(-(-n // rows)):
        span = spans.get(j)
        if span is None or span[0] + span[1] > real_size:
            break
        good = min(n, (j + 1) * rows)
    return good
