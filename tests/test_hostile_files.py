"""Files that are not what a reader expects: cut short, foreign, text, folders, missing, damaged.

The superblock parser (versions 0 to 3, user blocks, lookup3 checksums) is checked against files
the HDF5 library writes and against Bob Jenkins' published hash values; every read path that
could hang inside the library (SWMR retries on a cut file) runs in a child with a deadline.
"""

from __future__ import annotations

import ctypes
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from _recorder_helpers import record

from recorder import ExperimentFileError, h5file, open_experiment
from rig.cli import main as rig

ROOT = Path(__file__).resolve().parent.parent
N = 120
SHAPE = (16, 16, 64)  # 32 kB a volume: the file is a few MB, the cuts fall among the volumes


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("hostile") / "exp-000.h5"
    record(p, N, flush_every=8, shape=SHAPE)
    return p


def cut(src: Path, dst: Path, n: int) -> Path:
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def leading_rows_inside(whole: Path, names, size: int) -> int:
    """Oracle from the whole file: leading rows whose chunk, in every column, ends by `size`."""
    k = N
    with h5py.File(whole, "r") as f:
        for name in names:
            ds = f[name]
            c = ds.chunks[0]
            for row in range(0, N, c):
                info = ds.id.get_chunk_info_by_coord((row,) + (0,) * (ds.ndim - 1))
                if info.byte_offset + info.size > size:
                    k = min(k, row)
                    break
    return k


def run_child(code: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)  # fmt: skip
    p.wall_s = time.monotonic() - t
    return p


@pytest.mark.parametrize("fraction", [0.25, 0.5, 0.9])
def test_a_cut_file_is_refused_naming_the_cut_and_its_last_intact_volume(whole, tmp_path, fraction):
    size = whole.stat().st_size
    n = int(size * fraction)
    p = cut(whole, tmp_path / "exp-000.h5", n)
    with pytest.raises(ExperimentFileError) as info:
        open_experiment(p)
    e = info.value
    assert e.kind == "truncated" and e.path == p
    assert f"{p}: truncated at byte {n} of {size}" in str(e)
    # the rows it calls intact are exactly those every column of which lies inside the cut
    oracle = leading_rows_inside(whole, ("oct/volume", "oct/t_ns", "oct/t_recv_ns",
                                         "oct/frame_index"), n)  # fmt: skip
    k = e.detail["volumes"]
    assert 0 < k <= oracle and k >= oracle - 8  # an index block past the cut may hide a few
    t = (k - 1) * 16_666_667 / 1e9
    assert f"last intact volume {k - 1} (frame {k - 1}) at t={t:.3f} s" in str(e)
    # read on purpose, it gives exactly what was written and nothing after
    with open_experiment(p, allow_truncated=True) as x:
        assert x.mode == "truncated" and x.n_volumes == k
        for i in range(k):
            assert np.all(x.volume(i) == i + 1), i
        assert x["oct/frame_index"].tolist() == list(range(k))
        assert np.all(np.diff(x["force/t_ns"]) == 2_000_000)


def test_rig_inspect_answers_a_cut_file_at_once_with_one_line_never_complete(whole, tmp_path):
    # the issue: 2 kB hung 500 s inside the SWMR open; 25 % said "complete" with zero volumes
    for n in (2048, whole.stat().st_size // 4):
        p = cut(whole, tmp_path / f"cut-{n}.h5", n)
        r = run_child(
            f"import sys; from rig.cli import main; sys.exit(main(['inspect', {str(p)!r}]))"
        )
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 3, (r.stdout, r.stderr)
        assert len(lines) == 1 and lines[0].startswith(
            f"rig inspect: {p}: truncated at byte {n} of "
        )
        assert "complete" not in r.stdout + r.stderr
        assert r.wall_s < 30


def test_the_training_data_layer_fails_clearly_on_a_cut_file(whole, tmp_path):
    p = cut(whole, tmp_path / "exp-000.h5", whole.stat().st_size // 2)
    r = run_child(
        f"from inference.data import load_experiment; load_experiment({str(p)!r}, 'depth')",
        timeout=120,
    )
    assert r.returncode != 0
    assert f"ExperimentFileError: {p}: truncated at byte" in r.stderr
    assert not list(tmp_path.glob("*.cache-*"))  # nothing made of data that was never written


def test_an_swmr_open_of_a_cut_file_is_bounded(whole, tmp_path):
    """HDF5's own SWMR open retries a bad checksum 100 times with a doubling sleep (minutes);
    open_swmr bounds the retries, so even a forced SWMR open of a cut file returns."""
    p = cut(whole, tmp_path / "cut.h5", 2048)
    code = (
        "from recorder import h5file\n"
        f"try:\n    f = h5file.open_swmr({str(p)!r}); f.attrs.get('status'); f.close()\n"
        "except (OSError, RuntimeError, KeyError) as e:\n    print('refused', type(e).__name__)\n"
    )
    r = run_child(code, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.wall_s < 30


def _write(path: Path, kind: str) -> Path:
    if kind == "text":
        path.write_text("force,time\n0.1,0.0\n")
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "foreign hdf5":
        with h5py.File(path, "w") as f:
            f["images"] = np.zeros((3, 4))
    elif kind == "schema 2":
        record(path, 4, shape=SHAPE)
        with h5py.File(path, "a") as f:
            f.attrs["schema"] = 2
    elif kind == "missing dataset":
        record(path, 4, shape=SHAPE)
        with h5py.File(path, "a") as f:
            del f["force/tip"]
    elif kind == "directory":
        path.mkdir()
    elif kind == "truncated":
        record(path, 40, shape=SHAPE)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


HOSTILE = {
    "text": "not an HDF5 file (no HDF5 signature; it starts with text 'force,time",
    "empty": "an empty file (0 bytes), not an HDF5 file",
    "foreign hdf5": "not an experiment file: HDF5, but without the root attribute 'schema'",
    "schema 2": "schema = 2, this reader reads schema 1",
    "missing dataset": "wrong schema: no dataset /force/tip",
    "directory": "a directory, not an experiment file",
    "missing": "no such file",
    "truncated": "truncated at byte",
}


@pytest.mark.parametrize("kind", list(HOSTILE))
@pytest.mark.parametrize("command", ["inspect", "plot"])
def test_inspect_and_plot_name_the_file_and_what_is_wrong_in_one_line(
    tmp_path, capsys, kind, command
):
    p = _write(tmp_path / "exp-000.h5", kind)
    png = tmp_path / "out.png"
    code = rig([command, str(p), *(["-o", str(png)] if command == "plot" else [])])
    out, err = capsys.readouterr()
    assert code == 3
    assert out == ""
    assert err.count("\n") == 1 and err.startswith(f"rig {command}: {p}: {HOSTILE[kind]}"), err
    assert not png.exists()


def test_a_damaged_superblock_is_refused_by_its_checksum(whole, tmp_path):
    p = tmp_path / "exp-000.h5"
    data = bytearray(whole.read_bytes())
    data[28] ^= 0x01  # one bit of the end-of-file address
    p.write_bytes(bytes(data))
    with pytest.raises(h5file.SuperblockError, match="checksum mismatch"):
        h5file.read_superblock(p)
    with pytest.raises(ExperimentFileError, match=r"damaged HDF5 superblock \(checksum mismatch\)"):
        open_experiment(p)
    with pytest.raises(OSError):  # the library agrees that it is damaged
        h5py.File(p, "r")


def test_lookup3_gives_bob_jenkins_published_values():
    # lookup3.c, driver5(): hashlittle of "" and of "Four score and seven years ago"
    assert h5file.lookup3(b"", 0) == 0xDEADBEEF
    assert h5file.lookup3(b"", 0xDEADBEEF) == 0xBD5B7DDE
    assert h5file.lookup3(b"Four score and seven years ago", 0) == 0x17770551
    assert h5file.lookup3(b"Four score and seven years ago", 1) == 0xCD628161


def _set_istore_k(fcpl, k: int) -> None:
    fn = ctypes.CDLL(h5py.h5p.__file__).H5Pset_istore_k
    fn.argtypes = [ctypes.c_int64, ctypes.c_uint]
    assert fn(fcpl.id, k) >= 0


def _file_of_version(path: Path, version: int, user_block: int = 0) -> Path:
    fcpl = h5py.h5p.create(h5py.h5p.FILE_CREATE)
    if user_block:
        fcpl.set_userblock(user_block)
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    low, high = {
        0: (h5py.h5f.LIBVER_EARLIEST, h5py.h5f.LIBVER_V18),
        1: (h5py.h5f.LIBVER_EARLIEST, h5py.h5f.LIBVER_V18),
        2: (h5py.h5f.LIBVER_V18, h5py.h5f.LIBVER_V18),
        3: (h5py.h5f.LIBVER_LATEST, h5py.h5f.LIBVER_LATEST),
    }[version]
    fapl.set_libver_bounds(low, high)
    if version == 1:  # a non-default chunk B-tree K is what makes the library write version 1
        _set_istore_k(fcpl, 64)
    fid = h5py.h5f.create(bytes(path), h5py.h5f.ACC_TRUNC, fcpl=fcpl, fapl=fapl)
    with h5py.File(fid) as f:
        f["x"] = np.arange(1000)
    return path


@pytest.mark.parametrize(
    "version,user_block", [(0, 0), (1, 0), (2, 0), (3, 0), (3, 1024), (0, 512)]
)
def test_superblocks_of_every_version_read_as_the_library_wrote_them(tmp_path, version, user_block):
    p = _file_of_version(tmp_path / "f.h5", version, user_block)
    sb = h5file.read_superblock(p)
    assert (sb.version, sb.offset) == (version, user_block)
    assert sb.end == p.stat().st_size and not sb.truncated  # what the library checks on open
    assert not sb.open_for_write
    cut(p, tmp_path / "cut.h5", sb.end - 100)
    assert h5file.read_superblock(tmp_path / "cut.h5").truncated
    with pytest.raises(OSError, match="truncated file"):  # the library sees the same cut
        h5py.File(tmp_path / "cut.h5", "r")


def test_clearing_the_open_flags_rewrites_a_checksum_the_library_accepts(tmp_path):
    p = tmp_path / "f.h5"
    f = h5py.File(p, "w", libver="latest")
    f["x"] = np.arange(10)
    f.swmr_mode = True
    f.flush()
    copy = tmp_path / "left-open.h5"
    copy.write_bytes(p.read_bytes())  # as a killed SWMR writer leaves it
    f.close()
    sb = h5file.read_superblock(copy)
    assert sb.open_for_write and sb.swmr_write
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(copy, "r")
    after = h5file.clear_open_flags(copy)
    assert not after.open_for_write and after.version == 3
    with h5py.File(copy, "r") as g:
        assert g["x"][()].tolist() == list(range(10))


# --- files that declare more (or other) rows than were written --------------------------------


def recorded(path: Path, n_volumes: int = 24) -> dict:
    """A closed file written as a session writes it, through recorder.Recorder, whose counters
    (`<stream>.written`) say what it wrote; returns those counters."""
    from _recorder_helpers import make_writer, vol, wr

    from recorder.recorder import Recorder

    rec = Recorder(make_writer(path, volume_shape=SHAPE), wrench_period_ns=2_000_000).start()
    t0 = 10**12
    for k in range(8 * n_volumes + 40):
        rec.put_wrench(wr(k, t0 + k * 2_000_000), tip=(0.0, 0.0, 0.001 * k))
    for i in range(n_volumes):
        rec.put_volume(vol(i, t0 + i * 16_666_667, SHAPE))
        rec.put_pose(t0 + i * 16_666_667, [0, 0, -0.01 * i, 0, 0, 0], [0, 0, -0.01 * i, 0, 0, 0])
    return rec.close("complete")


def resize_stream(path: Path, prefix: str, rows: int) -> None:
    """Every dataset of one stream set to `rows` (h5py resize: no data written)."""
    with h5py.File(path, "a") as f:
        for name in f[prefix]:
            f[f"{prefix}/{name}"].resize(rows, axis=0)


def inspect_line(p: Path, capsys) -> tuple[int, str, str]:
    code = rig(["inspect", str(p)])
    out, err = capsys.readouterr()
    return code, out, err


def test_a_closed_file_resized_to_5m_wrench_rows_is_inconsistent_for_inspect_and_plot(
    tmp_path, capsys
):
    p = tmp_path / "exp-000.h5"
    written = recorded(p)["wrench"]["written"]
    assert rig(["inspect", str(p)]) == 0 and "complete" in capsys.readouterr().out  # control
    resize_stream(p, "force", 5_000_000)
    with pytest.raises(ExperimentFileError) as info:
        open_experiment(p)
    e = info.value
    assert e.kind == "inconsistent" and e.detail["rows"] == 5_000_000
    assert e.detail["recorded"] == written and e.detail["dataset"].startswith("force/")
    assert f"holds 5000000 rows, but its recorder wrote {written}" in str(e)
    for command in ("inspect", "plot"):
        png = tmp_path / "out.png"
        code = rig([command, str(p), *(["-o", str(png)] if command == "plot" else [])])
        out, err = capsys.readouterr()
        assert code == 3 and out == "", (code, out)
        assert err.count("\n") == 1 and err.startswith(f"rig {command}: {p}: inconsistent: /force/")
        assert "5000000" in err and str(written) in err and not png.exists()


def test_a_stream_shorter_than_its_recorder_wrote_is_inconsistent(tmp_path):
    p = tmp_path / "exp-000.h5"
    written = recorded(p)["pose"]["written"]
    resize_stream(p, "hexapod", written // 2)
    with pytest.raises(ExperimentFileError, match=rf"/hexapod/\w+ holds {written // 2} rows, but "
                       rf"its recorder wrote {written} \(counters pose.written\)"):  # fmt: skip
        open_experiment(p)


def test_a_file_without_counters_lengthened_past_its_data_is_inconsistent(whole, tmp_path):
    """A file the writer wrote alone (no recorder counters): its last rows lie in chunks that
    were never written, and that is found without reading them."""
    p = tmp_path / "exp-000.h5"
    p.write_bytes(whole.read_bytes())
    resize_stream(p, "force", 5_000_000)
    with pytest.raises(ExperimentFileError) as info:
        open_experiment(p)
    assert info.value.kind == "inconsistent"
    assert "holds 5000000 rows, but its last row lies in a chunk that was never written" in str(
        info.value
    )


def test_a_file_whose_second_half_is_zeroed_is_damaged_for_inspect_never_complete(
    whole, tmp_path, capsys
):
    data = bytearray(whole.read_bytes())
    data[len(data) // 2 :] = bytes(len(data) - len(data) // 2)
    p = tmp_path / "exp-000.h5"
    p.write_bytes(bytes(data))
    code, out, err = inspect_line(p, capsys)
    assert code == 3 and out == "" and "complete" not in err
    assert err.count("\n") == 1 and err.startswith(f"rig inspect: {p}: damaged: "), err


def test_a_file_whose_root_attribute_heap_is_damaged_fails_verify_and_inspect(
    whole, tmp_path, capsys
):
    """Its datasets open, so the reader opens it; the status cannot be read, and inspect says
    so rather than show a blank status."""
    data = bytearray(whole.read_bytes())
    at = data.rfind(b"GCOL")  # the global heap holding the variable-length root attributes
    assert at > 0
    data[at] ^= 0x20
    p = tmp_path / "exp-000.h5"
    p.write_bytes(bytes(data))
    with open_experiment(p) as e, pytest.raises(ExperimentFileError) as info:
        e.verify()
    assert info.value.kind == "damaged" and "cannot be read" in str(info.value)
    code, out, err = inspect_line(p, capsys)
    assert code == 3 and out == "" and err.startswith(f"rig inspect: {p}: damaged: root attribute")


def test_volumes_missing_in_the_middle_of_a_file_fail_verify_and_inspect(whole, tmp_path, capsys):
    """Rows 60..118 of /oct/volume never written (cut off and lengthened again, the last one
    written): the last row's chunk is there, so only walking the chunk index finds the hole."""
    p = tmp_path / "exp-000.h5"
    p.write_bytes(whole.read_bytes())
    with h5py.File(p, "a") as f:
        ds = f["oct/volume"]
        ds.resize(60, axis=0)
        ds.resize(N, axis=0)
        ds[N - 1] = np.full(SHAPE, N, np.uint16)
    with open_experiment(p) as e:
        assert e.n_volumes == N  # opens: every cheap check passes
        with pytest.raises(ExperimentFileError) as info:
            e.verify()
    assert info.value.detail == {"dataset": "oct/volume", "rows": N, "intact": 60}
    code, out, err = inspect_line(p, capsys)
    assert code == 3 and out == "" and "complete" not in err
    assert f"damaged: only the first 60 of {N} rows of /oct/volume" in err


def test_a_whole_file_passes_verify(whole):
    with open_experiment(whole) as e:
        e.verify()
        assert e.status == "complete"
