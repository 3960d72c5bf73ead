"""The doctor's table: one row per check, with a verdict and, when it is not ok, what to do."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

OK, WARN, FAIL = "ok", "warn", "FAIL"


@dataclass(frozen=True)
class Check:
    device: str
    check: str
    measured: str
    expected: str
    verdict: str  # OK, WARN or FAIL
    fix: str = ""

    def as_dict(self) -> dict[str, str]:
        return asdict(self)


class Rows(list):
    """The checks so far; `add` takes a bool verdict (True: OK, False: FAIL) or WARN."""

    def add(self, device: str, check: str, measured: Any, expected: Any, verdict: str | bool,
            fix: str = "") -> None:  # fmt: skip
        if isinstance(verdict, bool):
            verdict = OK if verdict else FAIL
        self.append(Check(device, check, str(measured), str(expected), verdict,
                          fix if verdict != OK else ""))  # fmt: skip


def why(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"


def failed(checks: list[Check]) -> list[Check]:
    return [c for c in checks if c.verdict == FAIL]
