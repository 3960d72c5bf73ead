"""What follows from the declarations of rig/settings.py: the JSON Schema of rig.toml
(`rig config --schema`) and the documented default file (`rig config --write-default`)."""

from __future__ import annotations

import json
import textwrap
from typing import Any

import tomli_w

from rig.settings import SECTIONS, Key, keys


def _json_type(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        return {"type": "array", "items": _json_type(value[0]) if value else {}}
    raise TypeError(f"no JSON type for {value!r}")


def _merge_schema(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        if k in ("items",) and isinstance(v, dict):
            out[k] = {**out.get(k, {}), **v}
        elif k == "prefixItems":
            out[k] = [{**out.get("items", {}), **x} for x in v]
        else:
            out[k] = v
    return out


def _description(k: Key) -> str:
    unit = f" [{k.unit}]" if k.unit else ""
    rule = f" ({k.rule.text})" if k.rule is not None else ""
    return f"{k.doc}{unit}{rule}"


def json_schema() -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of rig.toml: a user file holds any subset of the keys."""
    props: dict[str, dict] = {}
    for section, cls in SECTIONS.items():
        props[section] = {
            "type": "object",
            "description": " ".join((cls.__doc__ or "").split()),
            "additionalProperties": False,
            "properties": {},
        }
    for k in keys():
        entry = _json_type(k.default)
        if k.rule is not None:
            entry = _merge_schema(entry, k.rule.schema)
        entry["description"] = _description(k)
        entry["default"] = k.default
        if k.unit:
            entry["x-unit"] = k.unit
        props[k.section]["properties"][k.name] = entry
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "octforce-rig configuration (rig.toml)",
        "description": "A user file holds only the keys it changes; they are merged over "
        "rig/default.toml. rig/config.py also applies cross-checks a schema cannot express "
        "(e.g. each workspace_min < workspace_max) and parses addresses completely.",
        "type": "object",
        "additionalProperties": False,
        "properties": props,
    }


def json_schema_text() -> str:
    return json.dumps(json_schema(), indent=2) + "\n"


# The default file: its header, then per section its docstring and one line (or more) per key.
HEADER = """\
# The documented default configuration of the OCT force rig.
#
# GENERATED from the declarations in rig/settings.py by `rig config --write-default`: edit those,
# not this file (tests/test_settings.py fails when the two differ).
#
# A user file (`--config rig.toml`) holds only the keys it changes; it is merged over this file
# and the result is validated before anything connects or binds: an unknown key, a wrong type, a
# value outside its range or an address that does not parse is refused with the key, the value and
# the rule, every error of the file at once (see rig/settings.py, rig/rules.py and
# rig/config.py's cross-checks). A TOML file is UTF-8; nan and inf are refused everywhere.
# Each key's comment: its meaning [unit] (range or choices). `rig config --schema` prints the same
# as a JSON Schema for editors; `rig config --show --config rig.toml` prints a merged configuration.
# Poses are [X, Y, Z, U, V, W] in mm and degrees (PI's order: U about X, then V, then W).
"""

_COMMENT_COLUMN = 40
_WIDTH = 100


def _toml_value(value: Any) -> str:
    """One value as TOML, arrays inline (tomli_w writes long arrays one item per line)."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(x) for x in value) + "]"
    return tomli_w.dumps({"k": value}).strip()[len("k = ") :]


def _brief(k: Key) -> str:
    """The comment of a key in the default file: meaning [unit] (rule, where it adds to that)."""
    unit = f" [{k.unit}]" if k.unit else ""
    rule = ""
    if k.rule is not None and k.rule.why is None:  # an address's form is in its meaning already
        text = k.rule.text.removeprefix("must satisfy ").removeprefix("must be ")
        text = text.replace(" and <= inf", "").replace("each satisfy ", "each ")
        text = text.replace("each be ", "each ")
        rule = f" ({text})"
    return f"{k.doc}{unit}{rule}"


def _key_lines(k: Key) -> list[str]:
    assignment = f"{k.name} = {_toml_value(k.default)}"
    if len(assignment) >= _COMMENT_COLUMN + 12:  # a long value: its comment goes above it
        return [f"# {line}" for line in textwrap.wrap(_brief(k), _WIDTH - 2)] + [assignment]
    column = max(_COMMENT_COLUMN, len(assignment) + 1)
    comment = textwrap.wrap(_brief(k), _WIDTH - column - 2, break_on_hyphens=False)
    lines = [f"{assignment.ljust(column)}# {comment[0]}"]
    lines += [f"{' ' * column}# {more}" for more in comment[1:]]
    return lines


def default_toml() -> str:
    """rig/default.toml as the declarations state it."""
    out = [HEADER]
    by_section: dict[str, list[Key]] = {}
    for k in keys():
        by_section.setdefault(k.section, []).append(k)
    for section, cls in SECTIONS.items():
        out.append(f"[{section}]")
        doc = " ".join((cls.__doc__ or "").split())
        out += [f"# {line}" for line in textwrap.wrap(doc, _WIDTH - 2)]
        for k in by_section[section]:
            out += _key_lines(k)
        out.append("")
    return "\n".join(out)
