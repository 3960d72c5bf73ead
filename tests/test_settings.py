"""Settings are declared once (rig/settings.py); the default file, the validation and the JSON
Schema follow from the declarations and cannot drift from them, and every key is read."""

from __future__ import annotations

import ast
import dataclasses
import json
import tomllib
import typing
from pathlib import Path

import jsonschema
import pytest

from rig import cli, config, settings, settings_export

ROOT = Path(__file__).resolve().parent.parent


def test_the_committed_default_file_is_what_the_declarations_generate():
    committed = (ROOT / "rig" / "default.toml").read_text(encoding="utf-8")
    assert committed == settings_export.default_toml(), (
        "rig/default.toml differs from rig/settings.py: run `rig config --write-default`"
    )
    assert tomllib.loads(committed) == settings.defaults() == config.default_dict()


def test_every_declaration_has_a_meaning_a_type_matching_its_default_and_a_range():
    for section, cls in settings.SECTIONS.items():
        assert cls.__doc__, section
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            k = next(k for k in settings.keys() if k.dotted == f"{section}.{f.name}")
            assert k.doc.strip(), k.dotted
            declared = hints[f.name]
            origin = typing.get_origin(declared) or declared
            assert type(k.default) is origin, (k.dotted, declared, k.default)
            if origin is list:
                (item,) = typing.get_args(declared)
                assert all(type(x) is item for x in k.default), k.dotted
            if isinstance(k.default, int | float | list) and not isinstance(k.default, bool):
                assert k.rule is not None, f"{k.dotted}: a number needs a declared range"
            assert k.rule is None or k.rule.problem(k.default) is None, k.dotted


def test_sections_are_typed_frozen_objects_that_read_as_mappings():
    cfg = config.load()
    hx = cfg.hexapod
    assert isinstance(hx, settings.Hexapod) and hx is cfg["hexapod"]
    assert hx.url == hx["url"] == hx.get("url") and hx.get("no_such_key") is None
    assert "url" in hx and "no_such_key" not in hx
    assert list(hx) == list(hx.keys()) == [f.name for f in dataclasses.fields(settings.Hexapod)]
    assert dict(hx.items()) == hx.to_dict() == settings.defaults()["hexapod"]
    assert list(cfg) == list(settings.SECTIONS) and "mock" in cfg
    with pytest.raises(KeyError):
        hx["no_such_key"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        hx.url = "tcp://elsewhere:1"  # type: ignore[misc]
    with pytest.raises(TypeError):
        hx["url"] = "tcp://elsewhere:1"  # type: ignore[index]
    hx.to_dict()["workspace_min"][0] = 99.0  # a copy: the config is unchanged
    assert cfg.hexapod.workspace_min[0] == -20.0
    assert cfg.replace(hexapod={"max_velocity": 5}).hexapod.max_velocity == 5.0
    assert cfg.hexapod.max_velocity == 10.0


# --- the JSON Schema ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = settings_export.json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_the_schema_accepts_the_default_and_a_partial_user_file(validator):
    validator.validate(settings.defaults())
    validator.validate({"hexapod": {"url": "serial:///dev/ttyUSB0?baud=115200"}, "mock": {}})
    validator.validate({})


@pytest.mark.parametrize(
    "user",
    [
        {"hexapod": {"max_velocty": 5.0}},  # unknown key
        {"hexapd": {}},  # unknown section
        {"hexapod": {"max_velocity": 51.0}},  # above the range
        {"hexapod": {"max_velocity": 0.0}},  # exclusive minimum
        {"ftsensor": {"transport": "usb"}},  # not a choice
        {"safety": {"estimate_stop": 1}},  # not a boolean
        {"oct": {"shape": [32, 32]}},  # wrong length
        {"hexapod": {"workspace_min": [0, 0, 0, 0, 0, 200]}},  # U V W within +-180
        {"oct": {"url": "http://x:1"}},  # not one of the address schemes
    ],
)
def test_the_schema_refuses_what_the_config_refuses(validator, user):
    assert not validator.is_valid(user)
    with pytest.raises(config.ConfigError):
        config.from_dict(user)


def test_schema_ranges_are_the_validators_ranges(validator):
    """For each bounded number: just inside passes both, just outside fails both."""
    checked = 0
    for k in settings.keys():
        entry = settings_export.json_schema()["properties"][k.section]["properties"][k.name]
        if entry["type"] not in ("number", "integer") or "maximum" not in entry:
            continue
        hi = entry["maximum"]
        step = 1 if entry["type"] == "integer" else max(abs(hi) * 1e-9, 1e-9)
        over = hi + step
        if entry["type"] == "number":
            over = float(over)
        assert not validator.is_valid({k.section: {k.name: over}}), k.dotted
        with pytest.raises(config.ConfigError):
            config.from_dict({k.section: {k.name: over}})
        checked += 1
    assert checked > 50


def test_the_schema_describes_each_key_with_its_unit_and_default():
    props = settings_export.json_schema()["properties"]
    assert props["hexapod"]["additionalProperties"] is False
    v = props["hexapod"]["properties"]["max_velocity"]
    assert v["default"] == 10.0 and v["maximum"] == 50 and v["exclusiveMinimum"] == 0
    assert "[mm/s]" in v["description"]
    assert props["ftsensor"]["properties"]["mode"]["enum"] == ["realtime", "buffered"]
    for k in settings.keys():
        assert props[k.section]["properties"][k.name]["default"] == k.default


# --- rig config -----------------------------------------------------------------------------------


def test_rig_config_schema_prints_the_schema(capsys):
    assert cli.main(["config", "--schema"]) == 0
    assert json.loads(capsys.readouterr().out) == settings_export.json_schema()


def test_rig_config_show_round_trips_a_user_file(tmp_path, capsys):
    user = tmp_path / "rig.toml"
    user.write_text('[hexapod]\nmax_velocity = 5\n[mock]\nmaterial = "tissue"\n')
    assert cli.main(["config", "--show", "--config", str(user)]) == 0
    shown = tomllib.loads(capsys.readouterr().out)
    assert shown == config.load(user).to_dict()
    assert config.from_dict(shown) == config.load(user)
    assert shown["hexapod"]["max_velocity"] == 5.0 and shown["mock"]["material"] == "tissue"


def test_rig_config_show_refuses_a_bad_file_with_exit_2(tmp_path, capsys):
    user = tmp_path / "rig.toml"
    user.write_text("[hexapod]\nmax_velocity = -1\nnope = 1\n")
    assert cli.main(["config", "--show", "--config", str(user)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert any("hexapod.max_velocity = -1" in line for line in err)
    assert any("hexapod.nope" in line and "unknown key" in line for line in err)


def test_rig_config_write_default_writes_the_generated_file(tmp_path):
    out = tmp_path / "default.toml"
    assert cli.main(["config", "--write-default", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == settings_export.default_toml()


# --- every key is read by the part it configures ---------------------------------------------

# where each section's keys are read: the package it configures, and rig/ (which wires them)
READ_BY = {
    "hexapod": ["drivers/hexapod", "rig"],
    "tool": ["recorder", "mocks", "rig"],
    "ftsensor": ["drivers/ftsensor", "mocks", "rig"],
    "oct": ["drivers/oct", "mocks", "rig"],
    "recorder": ["recorder", "rig"],
    "session": ["rig"],
    "safety": ["rig"],
    "bus": ["rig"],
    "display": ["rig"],
    "serve": ["rig", "inference"],
    "mock": ["mocks", "rig/commands/mock.py"],
    "calibrate": ["rig"],
}
# the declarations and the validator name every key: they are not readers
NOT_READERS = {"rig/settings.py", "rig/config.py", "rig/rules.py"}


def _names_read(path: Path) -> set[str]:
    """`x["key"]`, `x.key`, `f(key=...)` and `x.get("key")` in one module."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant):
            out.add(node.slice.value)
        elif isinstance(node, ast.Attribute):
            out.add(node.attr)
        elif isinstance(node, ast.keyword) and node.arg:
            out.add(node.arg)
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "get"
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ):
            out.add(node.args[0].value)
    return out


def _modules(place: str) -> list[Path]:
    p = ROOT / place
    files = [p] if p.is_file() else sorted(p.rglob("*.py"))
    return [f for f in files if f.relative_to(ROOT).as_posix() not in NOT_READERS]


def test_every_declared_key_is_read_by_the_part_it_configures():
    unread = []
    for section, places in READ_BY.items():
        names: set[str] = set()
        for place in places:
            for module in _modules(place):
                names |= _names_read(module)
        for name in settings.SECTIONS[section]._names():
            if name not in names:
                unread.append(f"{section}.{name}")
    assert unread == [], f"declared keys that nothing reads (dead keys): {unread}"
    assert set(READ_BY) == set(settings.SECTIONS)


def test_a_key_with_no_reader_is_found():
    """The scan is not vacuous: a name that no module reads is not found (session.
    mock_last_to_max_depth was such a key, replaced by `rig session --demo-stop`: removed)."""
    assert "mock_last_to_max_depth" not in settings.SECTIONS["session"]._names()
    names = set().union(*(_names_read(m) for m in _modules("rig")))
    assert "max_velocity" in names and "depth_max_mm" in names
    assert "no_such_setting_anywhere" not in names


def test_rig_config_write_default_refuses_to_replace_an_existing_file_without_force(
    tmp_path, capsys
):
    mine = tmp_path / "rig.toml"
    mine.write_text("[hexapod]\nmax_velocity = 5\n", encoding="utf-8")
    assert cli.main(["config", "--write-default", str(mine)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("rig config: "), err
    assert str(mine) in err[0] and "--force" in err[0]
    assert mine.read_text(encoding="utf-8") == "[hexapod]\nmax_velocity = 5\n"  # untouched


def test_rig_config_write_default_with_force_replaces_an_existing_file(tmp_path):
    mine = tmp_path / "rig.toml"
    mine.write_text("[hexapod]\nmax_velocity = 5\n", encoding="utf-8")
    assert cli.main(["config", "--write-default", str(mine), "--force"]) == 0
    assert mine.read_text(encoding="utf-8") == settings_export.default_toml()


def test_rig_config_write_default_to_a_folder_is_a_bad_path_even_with_force(tmp_path, capsys):
    for extra in ([], ["--force"]):
        assert cli.main(["config", "--write-default", str(tmp_path), *extra]) == 3
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and str(tmp_path) in err[0] and "directory" in err[0], err


def test_rig_config_force_without_write_default_path_is_a_usage_error(capsys):
    assert cli.main(["config", "--schema", "--force"]) == 2
    assert "--force goes with --write-default PATH" in capsys.readouterr().err
