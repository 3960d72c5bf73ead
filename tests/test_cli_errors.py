"""Every `rig` command on a bad file, path or config ends in one line and a documented exit code.

Each case runs the real console script (`python -m rig.cli`, what `.venv/bin/rig` runs) as a
subprocess and checks what an operator sees: the exit status is the documented one (rig.cli
EXIT_CODES), stderr is exactly one line `rig <command>: ...` naming the file or key at fault, and
there is no traceback. The in-process tests at the end pin the exit-code protocol itself.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pytest
from _recorder_helpers import make_writer, vol, wr

from rig import cli

ROOT = Path(__file__).resolve().parents[1]
CONFIG, BAD_FILE, DEVICE, INTERRUPTED = 2, 3, 4, 130
EPHEMERAL_BUS = '[bus]\nendpoint = "tcp://127.0.0.1:0"\nestimate_endpoint = "tcp://127.0.0.1:0"\n'
MOCK_PORTS = ["--no-serial", "--hexapod-port", "0", "--netft-udp-port", "0", "--netft-tcp-port",
              "0", "--netft-http-port", "0", "--oct-port", "0"]  # fmt: skip


def rig(*args, cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "COLUMNS": "200"}
    return subprocess.run(
        [sys.executable, "-m", "rig.cli", *map(str, args)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip


def one_line_error(r: subprocess.CompletedProcess, code: int, command: str, *names) -> str:
    """The single stderr line of a refused command, checked for its status, prefix and names."""
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, f"stderr is not one line:\n{r.stderr[-3000:]}"
    line = lines[0]
    assert line.startswith(f"rig {command}: "), line
    for name in names:
        assert str(name) in line, (name, line)
    assert r.returncode == code, (r.returncode, line)
    return line


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A good experiment file and the bad inputs: text, wrong-schema HDF5, folders, configs."""
    d = tmp_path_factory.mktemp("inputs")
    good = d / "exp-000.h5"
    w = make_writer(good)
    t0 = 1_000_000_000
    for i in range(4):
        v = vol(i, t0 + i * 16_666_667)
        w.append_volume(v.frame_index, v.t_ns, v.t_recv_ns, v.data)
        w.append_label(0.1 * i, (0.0, 0.0, 0.1 * i), True)
    for k in range(40):
        r = wr(k, t0 + k * 2_000_000)
        w.append_wrench(r.t_ns, r.t_recv_ns, r.rdt_sequence, r.ft_sequence, r.status, r.counts,
                        r.wrench, (0.0, 0.0, 0.001 * k))  # fmt: skip
        w.append_pose(r.t_ns, [0.0, 0.0, -0.01 * k, 0, 0, 0], [0.0, 0.0, -0.01 * k, 0, 0, 0])
    w.close("complete")
    text = d / "notes.h5"
    text.write_text("not an experiment file\n")
    wrong = d / "other.h5"
    with h5py.File(wrong, "w") as f:
        f["x"] = np.arange(3)
    folder = d / "a-folder.h5"
    folder.mkdir()
    plots = d / "plots.png"  # a folder where the PNG would go
    plots.mkdir()
    empty = d / "empty"
    empty.mkdir()
    only_text = d / "only-text"
    only_text.mkdir()
    (only_text / "exp-000.h5").write_text("not hdf5\n")
    ckpt = d / "garbage.pt"
    ckpt.write_bytes(b"garbage, not a checkpoint\n")
    latin1 = d / "latin1.toml"
    latin1.write_bytes(b'[ftsensor]\nhost = "192.168.1.1"\n# Kalibrierung f\xfcr den Sensor\n')
    invalid = d / "broken.toml"
    invalid.write_text("[hexapod]\nurl = 'tcp://127.0.0.1:50000'\n[oct\n")
    return {
        "dir": d, "good": good, "text": text, "wrong": wrong, "folder": folder, "empty": empty,
        "only_text": only_text, "ckpt": ckpt, "latin1": latin1, "invalid": invalid, "plots": plots,
    }  # fmt: skip


# --- control: the good file is read, so a refusal below is about the bad input ---------------


def test_a_good_experiment_file_is_inspected_and_plotted(files, tmp_path):
    r = rig("inspect", files["good"], "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert '"volumes": 4' in r.stdout
    r = rig("plot", files["good"], "-o", tmp_path / "p.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "p.png").stat().st_size > 1000


# --- inspect, plot: a text file, a wrong-schema HDF5, a folder, a missing file ---------------


@pytest.mark.parametrize("command", ["inspect", "plot"])
@pytest.mark.parametrize("bad", ["text", "wrong", "folder"])
def test_inspect_and_plot_refuse_a_file_that_is_not_an_experiment(files, tmp_path, command, bad):
    r = rig(command, files[bad], cwd=tmp_path)
    one_line_error(r, BAD_FILE, command, files[bad])


@pytest.mark.parametrize("command", ["inspect", "plot"])
def test_inspect_and_plot_refuse_a_missing_file(files, tmp_path, command):
    missing = files["dir"] / "exp-404.h5"
    one_line_error(rig(command, missing, cwd=tmp_path), BAD_FILE, command, missing)


@pytest.mark.parametrize("where", ["folder", "under-a-file"])
def test_plot_refuses_an_output_path_that_cannot_be_written(files, tmp_path, where):
    out = files["plots"] if where == "folder" else files["text"] / "plot.png"
    r = rig("plot", files["good"], "-o", out, cwd=tmp_path)
    # the path named is the one that cannot be written: the folder, or the file in the way
    one_line_error(r, BAD_FILE, "plot", files["plots"] if where == "folder" else files["text"])


def test_plot_refuses_an_output_that_is_not_a_figure_format_and_writes_nothing(files, tmp_path):
    out = tmp_path / "figure.h5"
    r = rig("plot", files["good"], "-o", out, cwd=tmp_path)
    one_line_error(r, CONFIG, "plot", out)  # 2: usage or config error
    assert ".png" in r.stderr and not out.exists()


def test_plot_without_a_suffix_writes_and_names_a_png(files, tmp_path):
    r = rig("plot", files["good"], "-o", tmp_path / "figure", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "figure.png").is_file() and "figure.png" in r.stdout


# --- train, evaluate --------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["text", "wrong", "empty", "only_text"])
def test_train_refuses_data_without_experiments(files, tmp_path, bad):
    out = tmp_path / "m.pt"
    r = rig("train", "--data", files[bad], "--model", "resnet2d-s", "--max-steps", "1",
            "--no-progress", "--out", out, cwd=tmp_path)  # fmt: skip
    one_line_error(r, BAD_FILE, "train", files[bad])
    assert not out.exists()


def test_evaluate_refuses_a_garbage_checkpoint(files, tmp_path):
    r = rig("evaluate", "--checkpoint", files["ckpt"], "--data", files["good"], cwd=tmp_path)
    one_line_error(r, BAD_FILE, "evaluate", files["ckpt"])


def test_evaluate_refuses_a_missing_checkpoint(files, tmp_path):
    missing = tmp_path / "nowhere.pt"
    r = rig("evaluate", "--checkpoint", missing, "--data", files["good"], cwd=tmp_path)
    one_line_error(r, BAD_FILE, "evaluate", missing)


# --- the config file: a folder, missing, not UTF-8, not TOML, several errors ------------------


@pytest.mark.parametrize("command", ["display", "session", "mock"])
def test_a_config_that_is_a_folder_is_refused_by_every_command(files, tmp_path, command):
    r = rig(command, "--config", files["folder"], cwd=tmp_path)
    one_line_error(r, BAD_FILE, command, files["folder"], "directory")


def test_a_missing_config_file_is_refused(files, tmp_path):
    missing = tmp_path / "rig.toml"
    one_line_error(rig("display", "--config", missing, cwd=tmp_path), BAD_FILE, "display", missing)


def test_a_config_that_is_not_utf8_names_the_file_and_the_line(files, tmp_path):
    r = rig("session", "--config", files["latin1"], cwd=tmp_path)
    line = one_line_error(r, CONFIG, "session", files["latin1"], "UTF-8", "line 3")
    assert "codec" not in line  # the operator's words, not Python's


def test_invalid_toml_names_the_file_line_and_column(files, tmp_path):
    r = rig("display", "--config", files["invalid"], cwd=tmp_path)
    one_line_error(r, CONFIG, "display", files["invalid"], "not valid TOML", "line 3", "column")


def test_every_error_of_a_config_is_reported_one_line_each(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[hexapod]\nmax_velocity = -1.0\nurl = 'tcp://'\n[mock]\nseed = -1\n")
    r = rig("display", "--config", f, cwd=tmp_path)
    assert r.returncode == CONFIG and "Traceback" not in r.stderr, r.stderr[-3000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 3, r.stderr
    for key, line in zip(("hexapod.url", "hexapod.max_velocity", "mock.seed"), lines, strict=True):
        assert line.startswith("rig display: config error: ") and key in line and str(f) in line


def test_a_bad_url_is_refused_before_anything_binds_or_is_written(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[hexapod]\nurl = 'tcp://'\n" + EPHEMERAL_BUS)
    out = tmp_path / "runs"
    r = rig("session", "--config", f, "--out", out, "--quiet", cwd=tmp_path)
    one_line_error(r, CONFIG, "session", "hexapod.url", "tcp://")
    assert not out.exists()  # no empty session folder left behind


# --- output paths -----------------------------------------------------------------------------


def test_session_refuses_an_output_folder_that_is_a_file(files, tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text(EPHEMERAL_BUS)
    r = rig("session", "--config", f, "--out", files["text"], "--quiet", cwd=tmp_path)
    one_line_error(r, BAD_FILE, "session", files["text"])


def test_mock_refuses_a_truth_file_that_is_a_folder(files, tmp_path):
    r = rig("mock", "--truth", files["folder"], *MOCK_PORTS, cwd=tmp_path, timeout=60)
    one_line_error(r, BAD_FILE, "mock", files["folder"])


def test_display_refuses_a_bus_endpoint_flag_that_is_not_an_endpoint(tmp_path):
    r = rig("display", "--bus", "tcp://127.0.0.1:fivefive", "--port", "0", cwd=tmp_path)
    one_line_error(r, CONFIG, "display", "--bus", "fivefive", "port")


# --- Ctrl-C -----------------------------------------------------------------------------------


def _ctrl_c(args: list[str], ready_prefix: str, cwd: Path) -> tuple[int, str]:
    """Start `rig ARGS`, wait for its ready line, send SIGINT: (exit status, stderr)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    p = subprocess.Popen([sys.executable, "-m", "rig.cli", *args], cwd=cwd, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        ready = p.stdout.readline()
        assert ready.startswith(ready_prefix), ready
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, err


def test_ctrl_c_ends_a_command_with_130_and_no_traceback(tmp_path):
    rc, err = _ctrl_c(["display", "--port", "0", "--no-estimates", "--bus", "tcp://127.0.0.1:1"],
                      "rig display: http://127.0.0.1:", tmp_path)  # fmt: skip
    assert rc == INTERRUPTED, err
    assert "Traceback" not in err and "rig display: interrupted" in err


def test_ctrl_c_ends_rig_serve_with_130_its_stats_and_no_traceback(tmp_path):
    from rig.bench.session import free_port, random_checkpoint

    ckpt = random_checkpoint("resnet2d-s", tmp_path / "r.pt")
    bus_in, bus_out = (f"tcp://127.0.0.1:{free_port()}" for _ in range(2))
    rc, err = _ctrl_c(["serve", "--checkpoint", str(ckpt), "--bus-in", bus_in, "--bus-out",
                       bus_out], '{"ready": "serve"', tmp_path)  # fmt: skip
    assert rc == INTERRUPTED, err  # it was 0
    assert "Traceback" not in err and "rig serve: {'model': 'resnet2d-s'" in err
    assert err.rstrip().endswith("rig serve: interrupted")


# --- the protocol itself (in process) ---------------------------------------------------------


@pytest.fixture
def fake_command(monkeypatch):
    """Registers `rig fake`, whose run() raises whatever the test puts in `raises`."""
    mod = types.ModuleType("fake_rig_command")
    mod.raises = None
    mod.add_arguments = lambda parser: None

    def run(args):
        raise mod.raises

    mod.run = run
    monkeypatch.setitem(sys.modules, "fake_rig_command", mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("fake_rig_command", "raises on purpose"))
    return mod


def test_an_exception_with_an_exit_code_is_one_line_and_that_status(fake_command, capsys):
    class HexapodError(RuntimeError):
        exit_code = DEVICE

    fake_command.raises = HexapodError("hexapod tcp://10.0.0.5:50000: no answer to *IDN?\n in 3 s")
    assert cli.main(["fake"]) == DEVICE
    err = capsys.readouterr().err
    assert err == "rig fake: hexapod tcp://10.0.0.5:50000: no answer to *IDN? in 3 s\n"


@pytest.mark.parametrize(
    "exc, code, line",
    [
        (FileNotFoundError(2, "No such file or directory", "/data/x.h5"), BAD_FILE,
         "rig fake: /data/x.h5: No such file or directory"),
        (IsADirectoryError(21, "Is a directory", "/data"), BAD_FILE, "rig fake: /data: Is a directory"),
        (PermissionError(13, "Permission denied", "/out.png"), BAD_FILE,
         "rig fake: /out.png: Permission denied"),
        (NotADirectoryError(20, "Not a directory", "/f/x"), BAD_FILE, "rig fake: /f/x: Not a directory"),
        (FileNotFoundError("no experiment files (*.h5) in /data"), BAD_FILE,
         "rig fake: no experiment files (*.h5) in /data"),
        (ConnectionRefusedError(111, "Connection refused"), DEVICE, "rig fake: Connection refused"),
    ],
)  # fmt: skip
def test_file_and_connection_errors_are_one_line(fake_command, capsys, exc, code, line):
    fake_command.raises = exc
    assert cli.main(["fake"]) == code
    assert capsys.readouterr().err == line + "\n"


def test_session_errors_are_one_line_a_lost_device_is_a_device_error(fake_command, capsys):
    from rig.session import DeviceLost, SessionError

    fake_command.raises = DeviceLost("no data within 2.0 s from: oct")
    assert cli.main(["fake"]) == DEVICE
    assert capsys.readouterr().err == "rig fake: no data within 2.0 s from: oct\n"
    fake_command.raises = SessionError("hexapod: error 10 pending after the stop; not retracting")
    assert cli.main(["fake"]) == 1
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("exc", [ZeroDivisionError("a bug"), KeyError("a bug"), OSError("h5py")])
def test_anything_else_is_not_hidden(fake_command, exc):
    fake_command.raises = exc
    with pytest.raises(type(exc)):
        cli.main(["fake"])


def test_help_documents_every_exit_code(capsys):
    assert cli.main(["-h"]) == 0
    out = capsys.readouterr().out
    for code, meaning in cli.EXIT_CODES.items():
        assert f"{code:>3}  {meaning}" in out
    readme = (ROOT / "README.md").read_text()
    for code in cli.EXIT_CODES:
        assert f"| {code} |" in readme


@pytest.mark.parametrize(
    "option, address, says",
    [
        ("--bus-in", "tcp://127.0.0.1", "no port"),
        ("--bus-in", "http://127.0.0.1:5555", "scheme 'http'"),
        ("--bus-out", "tcp://127.0.0.1:99999", "port 99999"),
    ],
)
def test_serve_refuses_a_bad_bus_address_when_it_parses_the_command_line(
    tmp_path, option, address, says
):
    """Before the checkpoint is read (it does not exist here) and before ZeroMQ sees it."""
    r = rig("serve", "--checkpoint", tmp_path / "missing.pt", option, address, cwd=tmp_path)
    assert r.returncode == CONFIG, r.stderr
    assert option in r.stderr and says in r.stderr and "Traceback" not in r.stderr
    assert "missing.pt" not in r.stderr
