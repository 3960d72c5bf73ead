"""The control endpoint (rig.control): who may STOP and clear, and the display's image codec.

Every request goes through a real socket to an endpoint on 127.0.0.1 with exactly the headers a
browser (or an attacker's page) would send. The latch is the real StopLatch on a recording
stop_now, so "nothing tripped" means #24 was never asked for.
"""

from __future__ import annotations

import getpass
import http.client
import json
import os
import pty
import socket
import threading
import time

import numpy as np
import pytest

from mocks.oct.render import Renderer, Surface
from rig import bus
from rig.console import terminal_operator
from rig.control import TOKEN_HEADER, ControlEndpoint
from rig.fanout import StreamFanout
from rig.images import decode_image, encode_image, needle_image, page_image
from rig.messages import MalformedMessage, decode_message
from rig.safety import OPERATOR, StopLatch

DISPLAY_PORT = 8050
PAGE = f"http://127.0.0.1:{DISPLAY_PORT}"


class Rig:
    """A StopLatch whose stop_now counts the #24s it was asked for."""

    def __init__(self):
        self.stops = 0
        self.latch = StopLatch(self._stop_now)

    def _stop_now(self):
        self.stops += 1


@pytest.fixture
def endpoint():
    rig = Rig()
    with ControlEndpoint(lambda: rig.latch, display_ports=(DISPLAY_PORT,)) as control:
        yield control, rig


def request(control: ControlEndpoint, method: str, path: str, headers: dict, body: bytes = b""):
    """(status, JSON body or {}, response headers) of one request with exactly these headers."""
    conn = http.client.HTTPConnection("127.0.0.1", control.port, timeout=5)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for k, v in headers.items():
            for one in v if isinstance(v, list) else [v]:
                conn.putheader(k, one)
        if body or method == "POST":
            conn.putheader("Content-Length", str(len(body)))
        conn.endheaders(body or None)
        r = conn.getresponse()
        raw = r.read()
        return r.status, (json.loads(raw) if raw else {}), dict(r.getheaders())
    finally:
        conn.close()


def good(control: ControlEndpoint, **extra) -> dict:
    h = {"Host": f"127.0.0.1:{control.port}", "Origin": PAGE, TOKEN_HEADER: control.token}
    h.update(extra)
    return {k: v for k, v in h.items() if v is not None}


def post(control, path, body: dict | None = None, **headers):
    return request(control, "POST", path, good(control, **headers), json.dumps(body or {}).encode())


# --- STOP ------------------------------------------------------------------------------------


def test_stop_from_the_display_page_trips_the_one_latch_with_cause_operator(endpoint):
    control, rig = endpoint
    status, body, headers = post(control, "/stop")
    assert status == 200 and body == {"stopped": True, "latched": True, "cause": OPERATOR}
    assert rig.stops == 1 and rig.latch.is_set()  # #24 asked for once, by the latch
    assert rig.latch.cause == OPERATOR and "who: display" in rig.latch.tripped.detail
    assert rig.latch.status == "stopped: operator"
    assert headers["Access-Control-Allow-Origin"] == PAGE  # the page may read the answer
    status, body, _ = post(control, "/stop")  # a second STOP finds the latch set: first trip wins
    assert status == 200 and body["latched"] is False and rig.stops == 1
    assert control.counters()["stops"] == 2


def test_requests_without_the_token_or_from_another_origin_are_refused_and_nothing_trips(endpoint):
    control, rig = endpoint
    port = control.port
    wrong = control.token[:-1] + ("A" if control.token[-1] != "A" else "B")
    cases = [
        ("token", {TOKEN_HEADER: None}),
        ("token", {TOKEN_HEADER: wrong}),
        ("token", {TOKEN_HEADER: control.token[:10]}),
        ("token", {TOKEN_HEADER: [control.token, control.token]}),
        ("origin", {"Origin": None}),  # not the page: a browser's cross-origin POST sends one
        ("origin", {"Origin": "http://evil.example"}),
        ("origin", {"Origin": "null"}),
        ("origin", {"Origin": f"http://127.0.0.1:{DISPLAY_PORT + 1}"}),
        ("origin", {"Origin": f"https://127.0.0.1:{DISPLAY_PORT}"}),
        ("host", {"Host": f"evil.example:{port}"}),  # a DNS-rebound name
        ("host", {"Host": f"127.0.0.1:{port + 1}"}),
    ]
    for reason, headers in cases:
        before = control.refused[reason]
        status, body, resp = post(control, "/stop", **headers)
        assert status == 403, (reason, headers, status)
        assert body["error"].startswith("refused:") and control.refused[reason] == before + 1
        if reason != "token":  # an unknown origin cannot read why
            assert "Access-Control-Allow-Origin" not in resp
    assert rig.stops == 0 and not rig.latch.is_set()
    assert control.refused == {"host": 2, "origin": 5, "token": 4, "method": 0, "path": 0,
                               "body": 0}  # fmt: skip


def test_a_stop_whose_page_leaves_at_once_still_trips_the_latch(endpoint):
    control, rig = endpoint
    head = (f"POST /stop HTTP/1.1\r\nHost: 127.0.0.1:{control.port}\r\nOrigin: {PAGE}\r\n"
            f"{TOKEN_HEADER}: {control.token}\r\nContent-Length: 0\r\n\r\n")  # fmt: skip
    with socket.create_connection(("127.0.0.1", control.port), timeout=5) as sock:
        sock.sendall(head.encode())  # and gone, without reading the answer
    deadline = time.monotonic() + 10
    while not rig.latch.is_set():
        assert time.monotonic() < deadline, "the STOP of a page that left never tripped"
        time.sleep(0.01)
    assert rig.stops == 1 and rig.latch.cause == OPERATOR


def test_the_preflight_answers_only_the_display_page_and_get_is_refused(endpoint):
    control, rig = endpoint
    pre = {"Access-Control-Request-Method": "POST",
           "Access-Control-Request-Headers": "content-type,x-rig-token"}  # fmt: skip
    status, _, headers = request(control, "OPTIONS", "/stop", {**good(control), **pre})
    assert status == 204 and headers["Access-Control-Allow-Origin"] == PAGE
    assert TOKEN_HEADER in headers["Access-Control-Allow-Headers"]
    status, _, headers = request(
        control, "OPTIONS", "/stop", {**good(control, Origin="http://evil.example"), **pre}
    )
    assert status == 403 and "Access-Control-Allow-Origin" not in headers
    assert request(control, "GET", "/stop", good(control))[0] == 405  # no side effect on a GET
    assert post(control, "/elsewhere")[0] == 404
    assert rig.stops == 0 and not rig.latch.is_set()


def test_a_stop_before_the_session_has_its_latch_is_answered_not_lost_silently():
    with ControlEndpoint(lambda: None, display_ports=(DISPLAY_PORT,)) as control:
        status, body, _ = post(control, "/stop")
    assert status == 409 and "not connected" in body["error"]


def test_each_session_gets_its_own_random_token_in_the_page_fragment():
    a, b = ControlEndpoint(), ControlEndpoint()
    assert a.token != b.token and len(a.token) >= 40  # 32 random bytes, URL-safe
    assert a.token_ok(a.token) and not a.token_ok(b.token) and not a.token_ok(None)
    with a:
        assert a.fragment == f"control={a.port}&token={a.token}"
        assert a.link == f"http://127.0.0.1:{a.port}/#token={a.token}"


# --- clearing from the page ------------------------------------------------------------------


def test_the_page_clears_only_while_the_operator_is_asked_and_only_the_stop_it_confirmed(endpoint):
    control, rig = endpoint
    post(control, "/stop")
    trip = rig.latch.tripped
    status, s, _ = post(control, "/status")
    assert status == 200 and s["stopped"] and s["cause"] == OPERATOR
    assert s["t_ns"] == str(trip.t_ns) and s["clear_allowed"] is False
    status, body, _ = post(control, "/clear", {"t_ns": s["t_ns"], "cause": s["cause"]})
    assert status == 409 and "not asking" in body["error"]  # nobody asks: no clear
    with control.offer_clear(trip) as offer:
        assert post(control, "/status")[1]["clear_allowed"] is True
        status, body, _ = post(control, "/clear", {"t_ns": s["t_ns"], "cause": "force limit"})
        assert status == 409 and offer.wait(0) is None  # the confirmation named another stop
        status, body, _ = post(control, "/clear", {"t_ns": s["t_ns"], "cause": OPERATOR},
                               **{TOKEN_HEADER: "x"})  # fmt: skip
        assert status == 403 and offer.wait(0) is None
        status, body, _ = post(control, "/clear", {"t_ns": s["t_ns"], "cause": OPERATOR})
        assert status == 200 and body["cleared"] is True
        assert offer.wait(0) == f"{getpass.getuser()} (display)"
    assert rig.latch.is_set()  # the endpoint answers the prompt; the procedure clears the latch
    assert post(control, "/status")[1]["clear_allowed"] is False  # the prompt is over
    status, _, _ = request(control, "POST", "/clear", good(control), b"[1, 2]")
    assert status == 400 and control.refused["body"] == 1


def test_the_terminal_prompt_takes_the_first_answer_from_the_terminal_or_the_page(endpoint):
    control, rig = endpoint
    post(control, "/stop")
    trip = rig.latch.tripped
    master, slave = pty.openpty()
    tty = os.fdopen(slave, "r")
    try:
        decide = terminal_operator(page=control, stdin=tty)
        got: list = []
        asker = threading.Thread(target=lambda: got.append(decide(trip)))
        asker.start()
        deadline = time.monotonic() + 10
        while not post(control, "/status")[1]["clear_allowed"]:
            assert time.monotonic() < deadline, "the prompt never offered the page a clear"
            time.sleep(0.02)
        s = post(control, "/status")[1]
        assert post(control, "/clear", {"t_ns": s["t_ns"], "cause": s["cause"]})[0] == 200
        asker.join(10)
        assert got == [f"{getpass.getuser()} (display)"]
        asker = threading.Thread(target=lambda: got.append(decide(trip)))
        asker.start()
        os.write(master, b"y\n")  # the terminal answers first this time
        asker.join(10)
        assert got[1] == getpass.getuser()
        assert terminal_operator(quiet=True, page=control, stdin=tty)(trip) is None
    finally:
        tty.close()
        os.close(master)
    read, write = os.pipe()
    with os.fdopen(read) as pipe:  # no terminal: nobody is asked, the page is not offered it
        assert terminal_operator(page=control, stdin=pipe)(trip) is None
    os.close(write)


# --- the image codec -------------------------------------------------------------------------


def rendered(indentation_mm: float, tip_y_mm: float, tilt=(0.0, 0.0)):
    r = Renderer()
    s = Surface(indentation_mm=indentation_mm, tip_x_mm=0.2, tip_y_mm=tip_y_mm, tilt_deg=tilt)
    zs, _ = r.surface_samples(s)
    return r.render(s), zs, int(np.argmin(np.abs(r.y_mm[0] - tip_y_mm)))


def frames(header: dict, payload: np.ndarray) -> list[bytes]:
    """The multipart message Publisher.publish sends for this header and payload."""
    h = {**header, "dtype": payload.dtype.str, "shape": list(payload.shape)}
    return [b"image", json.dumps(h).encode(), payload.tobytes()]


def test_the_image_is_the_bscan_through_the_needle_and_the_surface_depth_map():
    vol, zs, tip_row = rendered(0.8, -0.7, tilt=(4.0, -3.0))
    bscan, depth, y, dip = needle_image(vol)
    assert abs(y - tip_row) <= 1 and dip > 20  # the dip below the tilted surface is the needle
    assert np.abs(depth - zs).max() <= 1.0  # the surface's sample in every A-scan
    assert bscan.shape == (32, 430) and bscan.dtype == np.uint8 and bscan.max() == 255
    assert np.array_equal(bscan.argmax(axis=1), vol[:, y, :].argmax(axis=1))
    flat, _, _ = rendered(0.0, 0.5)
    assert needle_image(flat)[2] == 16  # no dip: the centre row


def test_an_image_message_round_trips_through_the_bus_checks():
    vol, _, _ = rendered(0.6, 0.4)
    header, payload = encode_image(812, 123_456_789, vol)
    msg = decode_message(frames(header, payload))
    img = decode_image(msg)
    bscan, depth, y, _ = needle_image(vol)
    assert img.frame_index == 812 and img.t_ns == 123_456_789 and img.needle_y == y
    assert np.array_equal(img.bscan, bscan) and np.array_equal(img.depth, depth)
    page = page_image(img, epoch_ns=123_000_000, now_ns=173_456_789)
    assert page["type"] == "image" and page["frame_index"] == 812 and page["age_s"] == 0.05
    assert page["bscan"]["rows"] == 32 and page["bscan"]["cols"] == 430
    assert page["depth"]["rows"] == 32 and page["depth"]["cols"] == 32


def test_an_image_message_that_breaks_the_format_is_rejected():
    vol, _, _ = rendered(0.6, 0.4)
    header, payload = encode_image(1, 1, vol)
    bad = [
        ("dtype", header, payload.astype(np.float32)),
        ("shape", header, payload[None]),
        ("field", {**header, "bscan_width": payload.shape[1]}, payload),
        ("field", {**header, "needle_y": 32}, payload),
        ("field", {k: v for k, v in header.items() if k != "frame_index"}, payload),
        ("field", {**header, "frame_index": -1}, payload),
    ]
    for reason, h, p in bad:
        with pytest.raises(MalformedMessage) as e:
            decode_message(frames(h, p))
        assert e.value.reason == reason, (reason, str(e.value))
    with pytest.raises(MalformedMessage, match="parts"):
        decode_message([b"image", json.dumps(header).encode()])
    over = payload.copy()
    over[0, 0] = 300  # a B-scan value the format forbids
    with pytest.raises(MalformedMessage, match="0..255"):
        decode_image(decode_message(frames(header, over)))
    deep = payload.copy()
    deep[0, -1] = 430  # a depth past the B-scan
    with pytest.raises(MalformedMessage, match="bscan_width"):
        decode_image(decode_message(frames(header, deep)))


def test_the_session_publishes_images_at_a_reduced_rate_beside_every_volume():
    from drivers.oct import Volume

    vol, _, _ = rendered(0.5, 0.0)
    with bus.Publisher("tcp://127.0.0.1:0") as pub, bus.Subscriber(pub.endpoint) as sub:
        bus.connect(pub, sub)
        fan = StreamFanout(pub)
        t0 = time.monotonic()
        for i in range(60):
            fan.on_volume(Volume(i, 0, 0, time.monotonic_ns(), vol))
            time.sleep(1 / 60)
        elapsed = time.monotonic() - t0
        got: list = []
        while (m := sub.recv(500)) is not None:
            got.append(m)
    volumes = [m for m in got if m.topic == "volume"]
    images = [decode_image(m) for m in got if m.topic == "image"]
    assert len(volumes) == 60 and fan.image_errors == 0
    assert 2 <= len(images) == fan.images <= elapsed * 10 + 1  # ~10 Hz, never one per volume
    assert images[0].frame_index == 0 and images[-1].frame_index > images[0].frame_index


def test_rig_display_takes_the_sessions_control_link_and_refuses_anything_else():
    from rig.cli import UsageError
    from rig.commands.display import control_fragment

    assert control_fragment("http://127.0.0.1:41691/#token=abc-_1") == "control=41691&token=abc-_1"
    for bad in ("http://127.0.0.1:41691/", "http://evil.example:41691/#token=abc",
                "https://127.0.0.1:41691/#token=abc", "http://127.0.0.1/#token=abc",
                "http://127.0.0.1:99999/#token=abc", "127.0.0.1:41691"):  # fmt: skip
        with pytest.raises(UsageError, match="--control") as e:
            control_fragment(bad)
        assert e.value.exit_code == 2
