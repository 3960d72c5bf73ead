"""Several `--config` files merge in order, key by key: a later file never puts back a default
that an earlier one set (a safety limit quietly back at its default was the bug), and every
message and `rig config --show` name the file each value came from."""

from __future__ import annotations

import pytest

from rig import cli
from rig.config import ConfigError, config_args, load, merge_files

RIG = "[hexapod]\nmax_velocity = 5.0\n[safety]\nforce_limit_n = 0.8\n"
TOOL = "[tool]\nmass_kg = 0.02\n[safety]\nbias_step_n = 0.06\n"


@pytest.fixture
def files(tmp_path):
    rig, tool = tmp_path / "rig.toml", tmp_path / "tool.toml"
    rig.write_text(RIG)
    tool.write_text(TOOL)
    return rig, tool


def test_a_second_file_keeps_the_safety_limit_the_first_one_set(files):
    rig, tool = files
    cfg = load([rig, tool])
    assert cfg["safety"]["force_limit_n"] == 0.8  # set by rig.toml, not touched by tool.toml
    assert cfg["hexapod"]["max_velocity"] == 5.0
    assert cfg["safety"]["bias_step_n"] == 0.06 and cfg["tool"]["mass_kg"] == 0.02
    assert load(rig)["safety"]["force_limit_n"] == 0.8  # one path, as before


def test_a_later_file_wins_key_by_key(files, tmp_path):
    rig, _ = files
    later = tmp_path / "later.toml"
    later.write_text("[safety]\nforce_limit_n = 0.5\n")
    cfg = load([rig, later])
    assert cfg["safety"]["force_limit_n"] == 0.5 and cfg["hexapod"]["max_velocity"] == 5.0
    assert merge_files([rig, later])[1]["safety.force_limit_n"] == str(later)


def test_an_error_names_the_file_that_set_the_key(files, tmp_path):
    rig, tool = files
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nbias_band_n = 7.0\n")
    with pytest.raises(ConfigError) as e:
        load([rig, bad, tool])
    assert f"config error: {bad}: safety.bias_band_n = 7.0" in str(e.value)


def test_a_child_process_gets_the_same_files_in_the_same_order(files):
    rig, tool = files
    assert config_args([rig, tool]) == ["--config", str(rig), "--config", str(tool)]
    assert config_args(None) == [] and config_args(rig) == ["--config", str(rig)]


def test_rig_config_show_merges_repeated_configs_and_names_each_values_file(files, capsys):
    rig, tool = files
    assert cli.main(["config", "--show", "--config", str(rig), "--config", str(tool)]) == 0
    out = capsys.readouterr().out
    assert f"#   safety.force_limit_n = 0.8  <- {rig}" in out
    assert f"#   tool.mass_kg = 0.02  <- {tool}" in out
    assert "\nforce_limit_n = 0.8\n" in out and "\nmax_velocity = 5.0\n" in out


def test_every_command_that_takes_config_takes_it_repeated(files):
    import argparse
    import importlib

    rig, tool = files
    required = {"calibrate": ["tool"], "serve": ["--checkpoint", "x.pt"], "config": ["--show"]}
    for command in ("session", "calibrate", "mock", "display", "lsl", "serve", "config"):
        module = importlib.import_module(f"rig.commands.{command}")
        parser = argparse.ArgumentParser()
        module.add_arguments(parser)
        args = [*required.get(command, []), "--config", str(rig), "--config", str(tool)]
        known, _ = parser.parse_known_args(args)
        assert known.config == [rig, tool], command
