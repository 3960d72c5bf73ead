"""The configuration refuses what it must, naming the key, the value and the rule."""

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


def test_invalid_toml_is_refused(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[hexapod\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(f)


def test_text_round_trips():
    cfg = config.load(overrides={"safety": {"force_limit_n": 0.5}})
    again = config.from_dict(__import__("tomllib").loads(cfg.text))
    assert again.to_dict() == cfg.to_dict()
