"""The machinery of rig/settings.py: a declared key, and a section that reads as a mapping.

Kept apart so that rig/settings.py holds nothing but the declarations.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from dataclasses import field, fields
from typing import Any

from rig.rules import Rule


def setting(default: Any, doc: str, unit: str = "", rule: Rule | None = None) -> Any:
    """A declared key: its default, one-line meaning, unit and rule (see the module docstring)."""
    meta = {"doc": doc, "unit": unit, "rule": rule}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


class _ReadOnlyMapping(Mapping):
    """Field access by name as a read-only mapping (for a frozen dataclass)."""

    def __getitem__(self, key: str) -> Any:
        if isinstance(key, str) and key in self._names():
            return getattr(self, key)
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict:
        return {
            k: v.to_dict() if isinstance(v, _ReadOnlyMapping) else copy.deepcopy(v)
            for k, v in self.items()
        }


class SectionBase(_ReadOnlyMapping):
    """One `[section]`: typed attributes, and a read-only mapping of its keys."""


# --- the sections -------------------------------------------------------------------------------
