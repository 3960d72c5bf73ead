"""`rig doctor --confirm FACT`: the safe probes that settle a fact docs/protocols.md marks unconfirmed.

The stack was written from public documents and tested against its own mocks; a few things about
the real devices no public text settles (how a C-887 takes `#24` in the middle of a line, how many
TCP clients it serves, what its identification answers say, which fields a Net F/T serves in its
calibration page). Each probe here asks the device once, at rest, and prints what came back, for
the lab to compare with docs/protocols.md and report.

Rules every probe keeps:
- it prints exactly what it will send, and to which address, before it sends anything (and with
  `--dry-run` only that);
- nothing that can move the hexapod is ever sent: queries, and `#24` (a stop) on a platform at
  rest. A fact that only a motion could settle (what `VLS` answers while moving) is not offered;
- the answers are reported as they came (repr, bounded), not judged: a probe fails only when the
  device does not answer at all.

    PROBES: name -> Probe;  run_probe(cfg, name, say, dry_run=False) -> exit status (0 or 4)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.config import Config

Say = Callable[[str], Any]
SHOWN_BYTES = 2000  # an answer is printed up to this many bytes
ANSWER_S = 1.0  # how long a probe waits for each answer


@dataclass(frozen=True)
class Probe:
    device: str
    question: str  # the unconfirmed fact, as docs/protocols.md puts it
    sends: str  # exactly what goes to the device, in order
    run: Callable[[Config, Say], list[str]]  # the findings, one line each


def _shown(answer: bytes | None) -> str:
    if answer is None:
        return f"no answer within {ANSWER_S:g} s"
    more = f" ... ({len(answer)} bytes)" if len(answer) > SHOWN_BYTES else ""
    return repr(answer[:SHOWN_BYTES]) + more


def _client(cfg: Config):
    """The GCS client alone, opened: no identification queries, nothing sent yet."""
    from drivers.hexapod import GcsClient

    h = cfg["hexapod"]
    c = GcsClient(h["url"], ANSWER_S, False, h["connect_timeout_s"],
                  write_timeout_s=h["write_timeout_s"], stop_timeout_s=h["stop_timeout_s"])  # fmt: skip
    c.open()
    return c


# ------------------------------------------------------------------------------------ hexapod
def _identity(cfg: Config, say: Say) -> list[str]:
    c = _client(cfg)
    try:
        return [f"{text}: {_shown(c.probe(data, ANSWER_S))}"
                for text, data in (("*IDN?", b"*IDN?\n"), ("VER?", b"VER?\n"), ("HLP?", b"HLP?\n"),
                                   ("#4", b"\x04"), ("#7", b"\x07"))]  # fmt: skip
    finally:
        c.close()


def _stop_mid_line(cfg: Config, say: Say) -> list[str]:
    c = _client(cfg)
    try:
        before = c.probe(b"\x05", ANSWER_S)  # #5: is anything moving? (it must not be)
        if not _at_rest(before):
            return [f"#5 before the probe: {_shown(before)}: the platform is not at rest (or did "
                    "not say); nothing else was sent"]  # fmt: skip
        c.probe(b"POS? X", 0)
        time.sleep(0.05)  # the partial line has reached the controller on its own
        after_stop = c.probe(b"\x18\n", ANSWER_S)  # #24 mid-line, then the line feed
        code = c.probe(b"ERR?\n", ANSWER_S)
        moving = c.probe(b"\x05", ANSWER_S)
    finally:
        c.close()
    return [
        f"#5 before: {_shown(before)} (at rest)",
        f"answer after 'POS? X', #24, LF: {_shown(after_stop)}: "
        + (
            "the partial line was run (when #24 cut it, or when LF completed it)"
            if after_stop
            else "the partial line was dropped"
        ),
        f"ERR? after: {_shown(code)}: "
        + {
            b"10": "#24 acted (error 10, stopped by command)",
            b"0": "#24 was not taken as a stop",
        }.get((code or b"").strip(), "see the manual"),
        f"#5 after: {_shown(moving)}",
    ]


def _at_rest(answer: bytes | None) -> bool:
    from drivers.hexapod.codec import ProtocolError, parse_mask

    if answer is None:
        return False
    try:
        return not any(parse_mask(answer).values())
    except ProtocolError:
        return False


def _clients(cfg: Config, say: Say) -> list[str]:
    if not str(cfg["hexapod"]["url"]).startswith("tcp://"):
        return [f"hexapod.url = {cfg['hexapod']['url']}: this probe needs a TCP link (a serial "
                "line has one client by nature)"]  # fmt: skip
    first = _client(cfg)
    try:
        a = first.probe(b"*IDN?\n", ANSWER_S)
        try:
            second = _client(cfg)
        except Exception as e:  # a refusal is the finding
            return [f"first connection *IDN?: {_shown(a)}",
                    f"second connection: refused ({type(e).__name__}: {e})"]  # fmt: skip
        try:
            b = second.probe(b"*IDN?\n", ANSWER_S)
        finally:
            second.close()
        again = first.probe(b"*IDN?\n", ANSWER_S)
    finally:
        first.close()
    return [
        f"first connection *IDN?: {_shown(a)}",
        f"second connection (the first still open) *IDN?: {_shown(b)}",
        f"first connection again: {_shown(again)}: "
        + (
            "both connections are served at once"
            if a and b and again
            else "one connection at a time"
        ),
    ]


def _latency(cfg: Config, say: Say, n: int = 100) -> list[str]:
    c = _client(cfg)
    rows = []
    try:
        for text, data in (("#5", b"\x05"), ("POS?", b"POS?\n"), ("ERR?", b"ERR?\n")):
            times, lost = [], 0
            for _ in range(n):
                t0 = time.perf_counter()
                if c.probe(data, ANSWER_S) is None:
                    lost += 1
                    continue
                times.append((time.perf_counter() - t0) * 1e3)
            if times:
                p50, p99 = np.percentile(times, (50, 99))
                rows.append(f"{text}: {len(times)} round trips, p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
                            f"max {max(times):.2f} ms, {lost} unanswered")  # fmt: skip
            else:
                rows.append(f"{text}: no answer in {n} tries")
    finally:
        c.close()
    return rows


# ------------------------------------------------------------------------------------ Net F/T
def _netft_page(cfg: Config, say: Say) -> list[str]:
    import xml.etree.ElementTree as ET

    from drivers.ftsensor.calibration import read_document

    ft = cfg["ftsensor"]
    body = read_document(ft["host"], int(ft["http_port"]), 2.0)
    try:
        root = ET.fromstring(body)
    except ET.ParseError as e:
        return [f"netftapi2.xml ({len(body)} bytes) is not XML: {e}", f"it begins {_shown(body)}"]
    fields = [(el.tag, (el.text or "").strip()) for el in root]
    used = ("cfgcpf", "cfgcpt", "cfgfu", "cfgtu", "scfgfu", "scfgtu")
    lines = [f"netftapi2.xml: {len(body)} bytes, root <{root.tag}>, {len(fields)} fields"]
    lines += [f"  {tag} = {text[:80]!r}{'  (read by the stack)' if tag in used else ''}"
              for tag, text in fields]  # fmt: skip
    missing = [u for u in used[:4] if u not in {t for t, _ in fields}]
    lines.append(f"fields the stack needs and did not find: {missing or 'none'}")
    return lines


PROBES: dict[str, Probe] = {
    "hexapod-identity": Probe(
        "hexapod",
        "the exact *IDN?, VER? and HLP? text and the #4 format of a C-887",
        "*IDN? LF, VER? LF, HLP? LF, then the single bytes #4 (0x04) and #7 (0x07); each answer "
        "is printed as it came",
        _identity,
    ),  # fmt: skip
    "hexapod-stop-mid-line": Probe(
        "hexapod",
        "whether a C-887 acts on #24 arriving in the middle of an unfinished command line",
        "#5 (0x05: is anything moving? if so, nothing more is sent), then 'POS? X' with no line "
        "feed, #24 (0x18, a stop, on a platform at rest), the line feed, ERR? LF and #5 again; "
        "nothing that moves",
        _stop_mid_line,
    ),  # fmt: skip
    "hexapod-clients": Probe(
        "hexapod",
        "the number of simultaneous TCP clients a C-887 serves",
        "*IDN? LF on one connection, a second connection and *IDN? LF on it, then *IDN? LF on "
        "the first again",
        _clients,
    ),  # fmt: skip
    "hexapod-latency": Probe(
        "hexapod",
        "the real command latency of a C-887",
        "100 each of #5 (0x05), POS? LF and ERR? LF, one at a time, each answer awaited",
        _latency,
    ),  # fmt: skip
    "netft-http-page": Probe(
        "ftsensor",
        "which fields a Net F/T serves in its calibration page netftapi2.xml",
        "one HTTP GET /netftapi2.xml (bounded to 1 MiB and 5 s, as a session reads it)",
        _netft_page,
    ),  # fmt: skip
}


def _where(cfg: Config, device: str) -> str:
    if device == "hexapod":
        return cfg["hexapod"]["url"]
    ft = cfg["ftsensor"]
    return f"http://{ft['host']}:{ft['http_port']}"


def run_probe(cfg: Config, name: str, say: Say, dry_run: bool = False) -> int:
    """Print what the probe sends, send it (unless dry_run), print what came back. 0 when the
    device answered, 4 when it could not be reached."""
    p = PROBES[name]
    say(f"rig doctor --confirm {name}: {p.question} (docs/protocols.md, unconfirmed)")
    say(f"will send to the {p.device} at {_where(cfg, p.device)}: {p.sends}")
    if dry_run:
        say("--dry-run: nothing was sent")
        return 0
    try:
        findings = p.run(cfg, say)
    except Exception as e:  # an absent device is the answer, never a traceback
        say(f"the {p.device} could not be probed: {type(e).__name__}: {e}")
        return 4
    for line in findings:
        say(line)
    say("compare with docs/protocols.md and tell us what your device answered")
    return 0
