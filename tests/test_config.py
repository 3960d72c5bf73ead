"""The configuration refuses what it must, naming the key, the value and the rule."""

import os
import stat
import sys
from pathlib import Path

import pytest

from rig import config
from rig.config import ConfigError


def test_default_loads_and_validates():
    cfg = config.load()
    assert cfg.hexapod.url.startswith("tcp://")
    assert cfg["ftsensor"]["rate_hz"] == 500.0


def test_user_file_merges_over_default(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text('[hexapod]\nurl = "serial:///dev/ttyUSB0?baud=115200"\nmax_velocity = 5\n')
    cfg = config.load(f)
    assert cfg.hexapod.url == "serial:///dev/ttyUSB0?baud=115200"
    assert cfg.hexapod.max_velocity == 5.0 and isinstance(cfg.hexapod.max_velocity, float)
    assert cfg.hexapod.read_timeout_s == 2.0


@pytest.mark.parametrize(
    "text, key, words",
    [
        ("[hexapod]\nmax_velocty = 5\n", "hexapod.max_velocty", "unknown key"),
        ("[hexapd]\nurl = 'tcp://x:1'\n", "hexapd", "unknown key"),
        # one stale setting for the wrench stream: the old driver key is refused, naming it
        ("[ftsensor]\nstale_periods = 25\n", "ftsensor.stale_periods", "unknown key"),
        ("[hexapod]\nmax_velocity = 'fast'\n", "hexapod.max_velocity", "must be a number"),
        ("[hexapod]\nmax_velocity = -1.0\n", "hexapod.max_velocity", "must be > 0"),
        ("[ftsensor]\ntransport = 'usb'\n", "ftsensor.transport", "one of"),
        ("[tool]\nneedle_axis = [0, 0, 2]\n", "tool.needle_axis", "unit vector"),
        ("[hexapod]\nworkspace_min = [0, 0, 0]\n", "hexapod.workspace_min", "6 values"),
        ("[hexapod]\nworkspace_min = [30, 0, 0, 0, 0, 0]\n", "hexapod.workspace_min[0]", "<"),
        ("[safety]\nestimate_stop = 1\n", "safety.estimate_stop", "boolean"),
    ],
)
def test_bad_values_are_refused_with_key_value_and_rule(tmp_path, text, key, words):
    f = tmp_path / "rig.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(f)
    assert e.value.key == key
    assert words in str(e.value)
    assert key in str(e.value)


def test_the_removed_ftsensor_stale_periods_names_the_one_stale_setting(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[ftsensor]\nstale_periods = 25\n")
    with pytest.raises(ConfigError) as e:
        config.load(f)
    assert "unknown key; set safety.wrench_stale_periods instead" in str(e.value)
    assert "stale_periods" not in config.load()["ftsensor"].to_dict()


def test_invalid_toml_is_refused(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[hexapod\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(f)


def test_text_round_trips():
    cfg = config.load(overrides={"safety": {"force_limit_n": 0.5}})
    again = config.from_dict(__import__("tomllib").loads(cfg.text))
    assert again.to_dict() == cfg.to_dict()


# --- values that used to pass validation and failed later (or never made sense) ---------------


def refused(tmp_path, text: str) -> ConfigError:
    f = tmp_path / "rig.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(f)
    return e.value


def only_error(e: ConfigError, key: str, *words: str) -> str:
    """The one error of `e`: its key, and the rule's words, in the message."""
    assert [p.key for p in e.errors] == [key], e.errors
    text = str(e)
    assert key in text, text
    for w in words:
        assert w in text, (w, text)
    return text


def test_a_tcp_url_with_no_host_or_port_is_refused(tmp_path):
    e = refused(tmp_path, "[hexapod]\nurl = 'tcp://'\n")
    only_error(e, "hexapod.url", "tcp://HOST:PORT", "no host")


def test_a_tcp_url_with_a_non_numeric_port_is_refused(tmp_path):
    e = refused(tmp_path, "[oct]\nurl = 'tcp://192.168.0.20:http'\n")
    only_error(e, "oct.url", "tcp://HOST:PORT", "port 'http'", "1..65535")


def test_a_tcp_url_with_a_port_out_of_range_or_zero_is_refused(tmp_path):
    e = refused(tmp_path, "[hexapod]\nurl = 'tcp://10.0.0.5:70000'\n")
    only_error(e, "hexapod.url", "port 70000", "1..65535")
    e = refused(tmp_path, "[hexapod]\nurl = 'tcp://10.0.0.5:0'\n")
    only_error(e, "hexapod.url", "port 0")


def test_a_serial_url_with_no_device_and_a_non_numeric_baud_is_refused(tmp_path):
    e = refused(tmp_path, "[hexapod]\nurl = 'serial://?baud=abc'\n")
    only_error(e, "hexapod.url", "serial:///dev/DEVICE?baud=N", "no device path", "baud 'abc'")


def test_a_serial_url_with_an_unknown_option_is_refused(tmp_path):
    e = refused(tmp_path, "[hexapod]\nurl = 'serial:///dev/ttyUSB0?baud=115200&parity=E'\n")
    only_error(e, "hexapod.url", "unknown option 'parity'")


def test_a_replay_url_naming_a_missing_file_is_refused(tmp_path):
    missing = tmp_path / "exp-000.h5"
    e = refused(tmp_path, f"[oct]\nurl = 'replay://{missing}'\n")
    only_error(e, "oct.url", "replay://FILE", "no such file", str(missing))


def test_a_replay_url_naming_an_existing_file_passes(tmp_path):
    rec = tmp_path / "exp-000.h5"
    rec.write_bytes(b"")
    f = tmp_path / "rig.toml"
    f.write_text(f"[oct]\nurl = 'replay://{rec}'\n")
    assert config.load(f).oct.url == f"replay://{rec}"


def test_a_negative_mock_seed_is_refused(tmp_path):
    e = refused(tmp_path, "[mock]\nseed = -1\n")
    only_error(e, "mock.seed", "0 <= value <= 4294967295")


@pytest.mark.parametrize("key", ["workspace_min", "workspace_max"])
def test_a_workspace_of_1e300_is_refused(tmp_path, key):
    sign = "-" if key == "workspace_min" else ""
    e = refused(tmp_path, f"[hexapod]\n{key} = [{sign}1e300, 0, 0, 0, 0, 0]\n")
    assert e.errors[0].key == f"hexapod.{key}"
    assert "X Y Z within +-1000 mm" in str(e) and f"hexapod.{key}" in str(e)


def test_a_volume_shape_of_4096_cubed_is_refused(tmp_path):
    e = refused(tmp_path, "[oct]\nshape = [4096, 4096, 4096]\n")
    only_error(e, "oct.shape", "128 GiB", "at most 64 MiB")


def test_a_volume_queue_that_cannot_fit_in_memory_is_refused(tmp_path):
    e = refused(tmp_path, "[oct]\nshape = [256, 256, 512]\nqueue_size = 240\n")
    only_error(e, "oct.queue_size", "at most 4 GiB")


def test_a_reconnect_backoff_above_its_maximum_is_refused(tmp_path):
    e = refused(tmp_path, "[oct]\nreconnect_backoff_s = 10.0\nreconnect_max_s = 5.0\n")
    only_error(e, "oct.reconnect_backoff_s", "must be <= oct.reconnect_max_s = 5.0")


@pytest.mark.parametrize("key", ["force_limit_n", "estimate_limit_n", "predict_limit_n"])
def test_a_force_limit_of_1e_300_is_refused(tmp_path, key):
    e = refused(tmp_path, f"[safety]\n{key} = 1e-300\n")
    only_error(e, f"safety.{key}", "0.01 <= value <= 36")


def test_a_force_limit_at_or_below_the_contact_threshold_is_refused(tmp_path):
    e = refused(tmp_path, "[safety]\nforce_limit_n = 0.05\n[session]\ncontact_threshold_n = 0.05\n")
    only_error(e, "session.contact_threshold_n", "must be < safety.force_limit_n = 0.05")


@pytest.mark.parametrize(
    "text, key, words",
    [
        ("[bus]\nendpoint = 'tcp://127.0.0.1:abc'\n", "bus.endpoint", "port 'abc'"),
        ("[bus]\nendpoint = 'tcp://:5555'\n", "bus.endpoint", "no host"),
        ("[bus]\nendpoint = 'udp://127.0.0.1:5555'\n", "bus.endpoint", "ipc://PATH"),
        ("[bus]\nendpoint = 'ipc://'\n", "bus.endpoint", "no path"),
        ("[bus]\nendpoint = 'tcp://[::1:5555'\n", "bus.endpoint", "IPv6"),
        ("[bus]\nestimate_endpoint = 'tcp://127.0.0.1'\n", "bus.estimate_endpoint", "no port"),
        ("[bus]\nestimate_endpoint = 'tcp://bad host:5556'\n", "bus.estimate_endpoint", "host"),
        ("[display]\nhost = 'http://127.0.0.1'\n", "display.host", "host name or IP"),
        ("[display]\nhost = ''\n", "display.host", "host name or IP"),
        ("[display]\nport = 70000\n", "display.port", "65535"),
        ("[serve]\nrcvhwm = 0\n", "serve.rcvhwm", "1 <= value"),
        ("[ftsensor]\nhost = '192.168.1.1:80'\n", "ftsensor.host", "host name or IP"),
        ("[mock]\nhost = 'local host'\n", "mock.host", "host name or IP"),
    ],
)
def test_bus_serve_display_and_device_addresses_are_parsed(tmp_path, text, key, words):
    only_error(refused(tmp_path, text), key, words)


@pytest.mark.parametrize(
    "endpoint",
    ["tcp://127.0.0.1:0", "tcp://*:5555", "tcp://[::1]:5555", "tcp://lab-pc.local:5555",
     "ipc:///tmp/rig-bus", "inproc://rig"],
)  # fmt: skip
def test_every_kind_of_bus_endpoint_passes(endpoint):
    cfg = config.load(overrides={"bus": {"endpoint": endpoint, "estimate_endpoint": endpoint}})
    assert cfg.bus.endpoint == endpoint


@pytest.mark.parametrize(
    "text, key",
    [
        ("[safety]\nforce_limit_n = nan\n", "safety.force_limit_n"),
        ("[mock]\nnetft_noise_n = inf\n", "mock.netft_noise_n"),
        ("[hexapod]\nworkspace_min = [-20, -20, -inf, -10, -10, -10]\n", "hexapod.workspace_min"),
        ("[tool]\ncom_mm = [0.0, nan, -18.0]\n", "tool.com_mm"),
        ("[mock]\nsurface_z_mm = -inf\n", "mock.surface_z_mm"),
        ("[oct]\nfov_mm = [3.0, 3.0, inf]\n", "oct.fov_mm"),
    ],
)
def test_a_non_finite_number_anywhere_is_refused(tmp_path, text, key):
    only_error(refused(tmp_path, text), key, "finite")


def test_every_error_of_a_file_is_reported_at_once(tmp_path):
    e = refused(
        tmp_path,
        "[hexapod]\nurl = 'tcp://'\nmax_velocity = -1.0\nmax_velocty = 5\n"
        "[mock]\nseed = -1\n[safety]\nforce_limit_n = 'high'\n",
    )
    keys = [p.key for p in e.errors]
    assert keys == [
        "hexapod.max_velocty", "safety.force_limit_n", "hexapod.url", "hexapod.max_velocity",
        "mock.seed",
    ]  # fmt: skip
    lines = str(e).splitlines()
    assert len(lines) == 5
    for p, line in zip(e.errors, lines, strict=True):
        assert line.startswith(f"config error: {tmp_path / 'rig.toml'}: {p.key} = {p.value!r}: ")
        assert p.rule in line


def test_a_config_that_is_a_folder_is_refused(tmp_path):
    e = refused_path(tmp_path)
    only_error(e, "--config", str(tmp_path), "is a directory")


def refused_path(path) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        config.load(path)
    return e.value


def test_a_missing_config_is_refused(tmp_path):
    only_error(refused_path(tmp_path / "rig.toml"), "--config", "does not exist")


def test_a_config_that_is_not_utf8_names_file_line_and_column(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_bytes(b"[ftsensor]\n# f\xfcr\nhost = '192.168.1.1'\n")
    only_error(refused_path(f), "--config", str(f), "not UTF-8", "line 2, column 4")


def test_invalid_toml_names_the_file_line_and_column(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[hexapod]\nmax_velocity = 5\n[oct\n")
    only_error(refused_path(f), "--config", str(f), "not valid TOML", "line 3, column 5")


def test_a_single_value_is_checked_by_its_key_rule_under_another_name():
    with pytest.raises(ConfigError) as e:
        config.check_value("bus.endpoint", "tcp://127.0.0.1:x", name="--bus")
    only_error(e.value, "--bus", "port 'x'")
    assert config.check_value("bus.endpoint", "tcp://127.0.0.1:0") == "tcp://127.0.0.1:0"


def test_a_user_file_gives_exactly_its_values_where_set_and_the_declared_defaults_elsewhere(
    tmp_path,
):
    """(Replaces test_session.py's check of default [mock] values.) Every key, in every section:
    the user's value where the file sets it, the declaration's default everywhere else."""
    from rig import settings

    user = {
        "hexapod": {"url": "serial:///dev/ttyUSB0?baud=115200", "max_velocity": 5},
        "tool": {"needle_length_mm": 38.5, "com_mm": [0, 0, -20]},
        "mock": {"clock_offset_ns": [0, 0], "clock_drift_ppm": [0.0, 0.0], "jitter_ns": 0},
        "safety": {"estimate_stop": True},
    }
    f = tmp_path / "rig.toml"
    f.write_text(
        '[hexapod]\nurl = "serial:///dev/ttyUSB0?baud=115200"\nmax_velocity = 5\n'
        "[tool]\nneedle_length_mm = 38.5\ncom_mm = [0, 0, -20]\n"
        "[mock]\nclock_offset_ns = [0, 0]\nclock_drift_ppm = [0.0, 0.0]\njitter_ns = 0\n"
        "[safety]\nestimate_stop = true\n"
    )
    cfg = config.load(f)
    for k in settings.keys():
        got = cfg[k.section][k.name]
        want = user.get(k.section, {}).get(k.name, k.default)
        assert got == want, k.dotted
        if isinstance(k.default, float):  # an integer in the file is held as the declared float
            assert isinstance(got, float), k.dotted
        if isinstance(k.default, list) and k.default and isinstance(k.default[0], float):
            assert all(isinstance(x, float) for x in got), k.dotted
    assert cfg.to_dict() == config.from_dict(user).to_dict()


# --- inputs that are not a config file at all: bounded before they are read ----------------


def test_dev_zero_as_config_is_refused_as_a_character_device_naming_the_size_limit():
    e = refused_path("/dev/zero")
    only_error(e, "--config", "/dev/zero", "a character device", "not a regular file")
    assert f"at most {config.MAX_CONFIG_BYTES} bytes" in str(e)


@pytest.mark.timeout(30)
def test_a_fifo_as_config_is_refused_without_blocking_on_it(tmp_path):
    fifo = tmp_path / "rig.toml"
    os.mkfifo(fifo)  # no writer ever opens it: a blocking open or read would hang here
    only_error(refused_path(fifo), "--config", str(fifo), "a FIFO", "not a regular file")


def test_a_config_over_the_size_limit_is_refused_naming_its_size_and_the_limit(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_bytes(b"# comment\n" * (config.MAX_CONFIG_BYTES // 10 + 1))
    size = f.stat().st_size
    only_error(refused_path(f), "--config", str(f), f"is {size} bytes",
               f"at most {config.MAX_CONFIG_BYTES} bytes")  # fmt: skip


def test_a_config_whose_stat_says_empty_is_still_bounded_while_it_is_read(tmp_path, monkeypatch):
    """/proc files report 0 bytes and a file can grow after its stat: the read itself stops."""
    f = tmp_path / "rig.toml"
    f.write_bytes(b"# comment\n" * (config.MAX_CONFIG_BYTES // 10 + 1))
    real_fstat = os.fstat

    def fstat_reporting_zero(fd):
        st = list(real_fstat(fd))
        st[stat.ST_SIZE] = 0
        return os.stat_result(st)

    monkeypatch.setattr(os, "fstat", fstat_reporting_zero)
    only_error(refused_path(f), "--config", str(f),
               f"more than {config.MAX_CONFIG_BYTES} bytes")  # fmt: skip


@pytest.mark.parametrize(
    "nested", ["[" * 100_000 + "]" * 100_000, "{a = " * 5000 + "1" + "}" * 5000]
)
def test_a_config_nested_100k_deep_is_one_config_error_not_a_recursion_error(tmp_path, nested):
    f = tmp_path / "rig.toml"
    f.write_text(f"[hexapod]\nmax_velocity = {nested}\n")
    only_error(refused_path(f), "--config", str(f), "too deeply",
               f"recursion limit of {sys.getrecursionlimit()}")  # fmt: skip


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ["dev zero", "fifo", "oversize", "deep"])
def test_rig_config_show_refuses_unbounded_inputs_with_exit_2_and_one_line(tmp_path, capsys, kind):
    from rig import cli

    f = tmp_path / "rig.toml"
    if kind == "dev zero":
        f = Path("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(f)
    elif kind == "oversize":
        f.write_bytes(b"#" * (config.MAX_CONFIG_BYTES + 1))
    else:
        f.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    assert cli.main(["config", "--show", "--config", str(f)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"rig config: config error: --config = '{f}': ")
    assert "Traceback" not in err
