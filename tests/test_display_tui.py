"""`rig display --tui` says "no session" when nothing feeds it, not "running (latch clear)"."""

from __future__ import annotations

import io

from rich.console import Console

from rig import bus
from rig.bus import Message
from rig.display import DisplayState
from rig.display_tui import render_tui


def _banner(st: DisplayState, now_ns: int) -> str:
    buf = io.StringIO()
    Console(file=buf, width=100, color_system=None).print(render_tui(st.snapshot(now_ns)))
    return buf.getvalue()


def test_with_nothing_received_the_terminal_says_no_session():
    st = DisplayState()
    text = _banner(st, st.epoch_ns + 5_000_000_000)
    assert "no session: nothing received yet" in text and "running" not in text


def test_a_live_session_is_running_and_a_silent_one_is_named_by_its_datas_age():
    st = DisplayState()
    t = st.epoch_ns + 1_000_000_000
    st.apply(Message("wrench", bus.wrench_header(t, 1, 0, [0.0, 0.0, 0.2]), None), t_recv_ns=t)
    assert "running (latch clear)" in _banner(st, t + 100_000_000)
    after = _banner(st, t + 7_500_000_000)  # the session ended 7.5 s ago
    assert "no session: its last data is 7.5 s old" in after and "running" not in after
