"""The live display: its state, the terminal rendering, and the web page in headless Chromium.

The page is driven with the Chrome DevTools protocol over a websocket. Chromium is required:
`make test` installs Debian's package when missing, and without it these tests fail, never skip.
"""

from __future__ import annotations

import base64
import contextlib
import http.client
import json
import os
import pty
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from rig import bus
from rig.bus import Message, Publisher
from rig.display import DisplayServer, DisplayState
from rig.display_tui import render_text

CHROMIUM = "/usr/bin/chromium"
CAUSE = "force_limit: tip force 1.62 N > 1.50 N (ft_sequence 4711)"


# --- state and terminal ----------------------------------------------------------------------


def msg(topic: str, header: dict) -> Message:
    return Message(topic, header, None)


def test_state_takes_measured_estimated_and_predicted_force():
    st = DisplayState(window_s=10, oct_rate_hz=50.0)
    t = st.epoch_ns + 1_000_000_000
    st.apply(msg("wrench", bus.wrench_header(t, 1, 0, [0.3, 0.0, 0.4])))
    st.apply(msg("wrench", {"t_ns": t + 2_000_000, "tip": [0.0, 0.6, 0.8]}))  # no force_n
    st.apply(msg("estimate", bus.estimate_header(0, t, 7, 0, 0.45, 3_000_000, "resnet4d")))
    st.apply(msg("estimate", bus.estimate_header(1, t, 7, 5, 0.55, 4_000_000, "resnet4d", 2)))
    snap = st.snapshot(now_ns=t + 10_000_000)
    assert snap["m"] == [(1.0, 0.5), (1.002, 1.0)]
    assert snap["e"] == [(1.0, 0.45)]
    assert snap["p"] == [(1.0 + 5 / 50.0, 0.55)]  # plotted at the time it predicts
    assert snap["health"]["skipped"] == 2 and snap["health"]["latency_ms"]["last"] == 4.0


def test_update_carries_only_new_samples_and_window_is_trimmed():
    st = DisplayState(window_s=2)
    t0 = st.epoch_ns
    for i in range(5):
        st.apply(msg("wrench", bus.wrench_header(t0 + i * 1_000_000_000, i, 0, [0, 0, 0.1])))
    assert len(st.take_update(now_ns=t0 + 4_000_000_000)["m"]) == 5
    st.apply(msg("wrench", bus.wrench_header(t0 + 5_000_000_000, 5, 0, [0, 0, 0.2])))
    assert st.take_update(now_ns=t0 + 5_000_000_000)["m"] == [(5.0, 0.2)]
    snap = st.snapshot(now_ns=t0 + 5_000_000_000)
    assert [p[0] for p in snap["m"]] == [2.0, 3.0, 4.0, 5.0]  # window 2 s plus 1 s margin


def test_limits_event_replaces_the_flag_limits():
    st = DisplayState(limits={"force_limit_n": 2.0})
    assert st.snapshot()["limits"]["force_limit_n"] == 2.0
    detail = {"force_limit_n": 1.2, "estimate_limit_n": 1.1, "predict_limit_n": 1.3}
    st.apply(msg("event", bus.event_header("limits", detail)))
    assert st.snapshot()["limits"] == detail
    with pytest.raises(ValueError, match="force_limit"):
        DisplayState(limits={"force": 1.0})


def test_stop_latches_with_its_cause_until_clear():
    st = DisplayState()
    st.apply(msg("event", bus.event_header("operator", "note")))
    assert not st.snapshot()["latch"]["stopped"]
    st.apply(
        msg("event", bus.event_header("stop", {"cause": "estimate_limit", "frame_index": 812}))
    )
    latch = st.snapshot()["latch"]
    assert latch["stopped"] and latch["cause"] == "estimate_limit (frame_index 812)"
    st.apply(msg("event", bus.event_header("clear", "operator")))
    assert not st.snapshot()["latch"]["stopped"]


def test_terminal_display_shows_the_stopped_banner_and_its_cause():
    st = DisplayState(limits={"force_limit_n": 1.5})
    t = st.epoch_ns
    for i in range(20):
        st.apply(msg("wrench", bus.wrench_header(t + i * 2_000_000, i, 0, [0, 0, 0.08 * i])))
    running = render_text(st.snapshot(), width=110)
    assert "running" in running and "STOPPED" not in running
    assert "measured" in running and "1.520" in running and "1.50" in running
    st.apply(msg("event", bus.event_header("stop", CAUSE)))
    stopped = render_text(st.snapshot(), width=110)
    assert "STOPPED" in stopped and CAUSE in stopped
    assert "rates" in stopped and "wrench" in stopped


# --- the web server --------------------------------------------------------------------------


@pytest.fixture
def live():
    """A session-like bus and estimator endpoint, and a display server reading both."""
    session = Publisher("tcp://127.0.0.1:0")
    estimator = Publisher("tcp://127.0.0.1:0")
    server = DisplayServer(session.endpoint, estimator.endpoint, port=0, force_limit=1.5)
    url = server.start()
    server.wait_connected(session)
    server.wait_connected(estimator)
    yield server, url, session, estimator
    server.close()
    session.close()
    estimator.close()


def test_server_serves_the_page_its_assets_and_state_on_loopback_only(live):
    server, url, session, _ = live
    assert url.startswith("http://127.0.0.1:")
    page = urllib.request.urlopen(url, timeout=5).read().decode()
    assert 'id="banner"' in page and "<canvas" in page and 'src="app.js"' in page
    assert "http" not in page.replace(url, "")  # no CDN: every asset is local
    for asset in ("app.js", "style.css"):
        body = urllib.request.urlopen(url + asset, timeout=5).read().decode()
        assert "http://" not in body and "https://" not in body
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(url + "missing", timeout=5)
    assert e.value.code == 404
    session.publish("wrench", bus.wrench_header(time.monotonic_ns(), 1, 0, [0, 0, 0.25]))
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        state = json.loads(urllib.request.urlopen(url + "state.json", timeout=5).read())
        if state["counts"]["measured"]:
            break
        time.sleep(0.05)
    assert state["last"]["measured"] == 0.25 and state["limits"]["force_limit_n"] == 1.5


def test_websocket_sends_a_snapshot_then_updates_at_the_configured_rate(live):
    server, url, session, _ = live
    with ws_connect(url.replace("http", "ws") + "ws", open_timeout=5) as ws:
        first = json.loads(ws.recv(timeout=5))
        assert first["type"] == "snapshot"
        session.publish("wrench", bus.wrench_header(time.monotonic_ns(), 1, 0, [0, 0, 0.3]))
        t0 = time.monotonic()
        updates = [json.loads(ws.recv(timeout=5)) for _ in range(12)]
        elapsed = time.monotonic() - t0
    assert all(u["type"] == "update" for u in updates)
    assert any(u["m"] and u["m"][-1][1] == 0.3 for u in updates)
    assert elapsed > 12 / server.update_hz * 0.5  # paced, not a flood


def state_json(url: str) -> dict:
    return json.loads(urllib.request.urlopen(url + "state.json", timeout=5).read())


def wait_for_state(url: str, done, timeout_s: float = 10.0) -> dict:
    """The served state once `done(state)` holds (polled until a deadline)."""
    deadline = time.monotonic() + timeout_s
    while True:
        state = state_json(url)
        if done(state) or time.monotonic() > deadline:
            return state
        time.sleep(0.05)


@pytest.mark.parametrize(
    "bad",
    [{"latency_ns": "x"}, {"skipped": "x"}, {"skipped": -1}, {"model": ["resnet4d"]}],
    ids=["latency_ns text", "skipped text", "skipped negative", "model a list"],
)
def test_an_estimate_with_a_wrong_field_type_is_counted_and_the_display_keeps_updating(live, bad):
    server, url, _, estimator = live
    t = time.monotonic_ns()
    estimator.publish("estimate", {**bus.estimate_header(0, t, 1, 0, 0.9, 3_000_000, "m"), **bad})
    for i in range(1, 4):  # the same publisher: they arrive after the bad one
        estimator.publish(
            "estimate", bus.estimate_header(i, t + i, 1 + i, 0, 0.1 * i, 2_000_000, "m")
        )
    state = wait_for_state(url, lambda s: s["counts"]["estimated"] >= 3)
    assert state["counts"]["estimated"] == 3, state["health"]  # every good one, not the bad one
    assert state["last"]["estimated"] == 0.3
    health = state["health"]
    assert health["malformed"] == 1 and health["rejects"] == {"field": 1}, health
    assert "estimate" in health["last_error"] and next(iter(bad)) in health["last_error"]
    assert server._feed._thread.is_alive()
    # and later messages still arrive: the bus thread lives on
    estimator.publish("estimate", bus.estimate_header(9, t + 9, 10, 0, 0.7, 2_000_000, "m"))
    state = wait_for_state(url, lambda s: s["counts"]["estimated"] >= 4)
    assert state["last"]["estimated"] == 0.7


def test_a_message_the_bus_rejects_is_counted_in_the_display_health(live):
    """A header rig.bus.decode_message itself refuses (frame_index text) is its Subscriber's
    reject, shown in the same health counters."""
    server, url, _, estimator = live
    t = time.monotonic_ns()
    estimator.publish(
        "estimate", {**bus.estimate_header(0, t, 1, 0, 0.9, 1, "m"), "frame_index": "x"}
    )
    estimator.publish("estimate", bus.estimate_header(1, t, 2, 0, 0.4, 1, "m"))
    state = wait_for_state(
        url, lambda s: s["counts"]["estimated"] >= 1 and s["health"]["malformed"]
    )
    assert state["health"]["malformed"] == 1 and state["health"]["rejects"] == {"field": 1}
    assert state["last"]["estimated"] == 0.4


# --- who may ask: Host and Origin (DNS rebinding, cross-site websocket hijacking) -------------


def get(port: int, path: str, headers: dict[str, str]) -> tuple[int, bytes]:
    """One GET through a real socket to the display, with exactly these Host/Origin headers."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", path, headers=headers)
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def port_of(url: str) -> int:
    return int(url.rstrip("/").rsplit(":", 1)[1])


def test_state_is_refused_to_a_host_name_that_is_not_the_display(live):
    server, url, session, _ = live
    port = port_of(url)
    # a page on evil.example whose name was rebound to 127.0.0.1 sends its own name as Host
    for host in ("evil.example:8050", f"evil.example:{port}", f"127.0.0.1:{port + 1}", "127.0.0.1"):
        status, body = get(port, "/state.json", {"Host": host})
        assert status == 403, (host, status)
        assert b"counts" not in body
    assert server.refused == 4
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", f"LOCALHOST:{port}"):
        status, body = get(port, "/state.json", {"Host": host})
        assert status == 200, (host, status)
        assert json.loads(body)["health"]["refused"] == 4  # counted, and shown


def test_a_request_from_another_site_is_refused_even_with_the_right_host(live):
    server, url, _, _ = live
    port = port_of(url)
    host = {"Host": f"127.0.0.1:{port}"}
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null",
                   f"https://127.0.0.1:{port}", f"http://127.0.0.1:{port + 1}"):  # fmt: skip
        assert get(port, "/state.json", {**host, "Origin": origin})[0] == 403, origin
        assert get(port, "/", {**host, "Origin": origin})[0] == 403, origin
    assert server.refused == 10
    assert get(port, "/state.json", {**host, "Origin": f"http://127.0.0.1:{port}"})[0] == 200
    assert get(port, "/state.json", {**host, "Origin": f"http://localhost:{port}"})[0] == 200


def test_a_websocket_from_another_origin_is_refused_and_from_the_page_works(live):
    server, url, session, _ = live
    port = port_of(url)
    ws_url = url.replace("http", "ws") + "ws"
    for origin in ("http://evil.example", "null"):
        with pytest.raises(InvalidStatus) as e:
            ws_connect(ws_url, origin=origin, open_timeout=5)
        assert e.value.response.status_code == 403
    assert server.refused == 2
    with ws_connect(ws_url, origin=f"http://127.0.0.1:{port}", open_timeout=5) as ws:
        first = json.loads(ws.recv(timeout=5))
        assert first["type"] == "snapshot" and first["health"]["refused"] == 2
        session.publish("wrench", bus.wrench_header(time.monotonic_ns(), 1, 0, [0, 0, 0.3]))
        for _ in range(50):
            update = json.loads(ws.recv(timeout=5))
            if update["m"]:
                break
        assert update["m"][-1][1] == 0.3  # the page's own origin gets the live feed


def handshake(port: int, host: str) -> int:
    """The status of a raw websocket upgrade on /ws with this Host (and no Origin)."""
    key = base64.b64encode(os.urandom(16)).decode()
    request = (
        f"GET /ws HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(request.encode())
        status_line = sock.makefile("rb").readline().decode()
    return int(status_line.split()[1])


def test_a_websocket_with_a_rebound_host_name_is_refused(live):
    server, url, _, _ = live
    port = port_of(url)
    assert handshake(port, "evil.example:8050") == 403
    assert handshake(port, f"evil.example:{port}") == 403
    assert server.refused == 2
    assert handshake(port, f"127.0.0.1:{port}") == 101


# --- the page in headless Chromium -----------------------------------------------------------


class DevTools:
    """A minimal Chrome DevTools protocol client for one page target."""

    def __init__(self, ws_url: str):
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(ws_connect(ws_url, open_timeout=10, max_size=None))
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv(timeout=30))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"DevTools {method}: {reply['error']}")
                return reply["result"]

    def js(self, expression: str, await_promise: bool = False):
        r = self.call(
            "Runtime.evaluate",
            expression=expression,
            returnByValue=True,
            awaitPromise=await_promise,
        )
        if "exceptionDetails" in r:
            raise RuntimeError(f"page error in {expression!r}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 15.0):
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.js(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"page: {expression!r} still {value!r} after {timeout_s} s")
            time.sleep(0.1)

    def close(self):
        self._stack.close()


@pytest.fixture(scope="module")
def browser():
    if not (os.path.exists(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(
            f"{CHROMIUM} not found: the display page is tested in headless Chromium; "
            "install it with `make chromium` (make test does this) or "
            "`apt-get install -y chromium`"
        )
    profile = Path(tempfile.mkdtemp(prefix="rig-chromium-"))
    proc = subprocess.Popen(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--window-size=1200,900",
            f"--user-data-dir={profile}",
            "--remote-debugging-port=0",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
            if proc.poll() is not None:
                pytest.fail(f"chromium exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("chromium wrote no DevToolsActivePort in 60 s")
            time.sleep(0.1)
        port = int(port_file.read_text().splitlines()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list").read())
        page = next(t for t in targets if t["type"] == "page")
        tools = DevTools(page["webSocketDebuggerUrl"])
        tools.call("Page.enable")
        yield tools
        tools.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stderr.close()
        shutil.rmtree(profile, ignore_errors=True)


def open_page(browser: DevTools, url: str) -> None:
    browser.call("Page.navigate", url=url)
    browser.wait_for("document.readyState === 'complete' && !!document.getElementById('plot')")
    browser.wait_for("document.body.dataset.connection === 'open'")


class WrenchFeed:
    """Publishes wrench messages at `rate_hz` from a thread, force rising 0.001 N per sample."""

    def __init__(self, pub: Publisher, rate_hz: float = 200.0):
        self.pub, self.rate_hz = pub, rate_hz
        self.sent: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-wrench-feed")

    def _run(self):
        t0 = time.monotonic()
        i = 0
        while not self._stop.is_set():
            f = round(0.001 * (i % 1000), 3)
            self.pub.publish("wrench", bus.wrench_header(time.monotonic_ns(), i, 0, [0, 0, f], f))
            self.sent.append(f)
            i += 1
            delay = t0 + i / self.rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def test_page_loads_and_its_plot_advances_while_wrench_messages_arrive(browser, live):
    server, url, session, estimator = live
    open_page(browser, url)
    assert browser.js("document.title").startswith("OCT force rig")
    assert browser.js("document.getElementById('banner').hidden") is True
    samples = "Number(document.getElementById('sample-count').textContent)"
    frames = "Number(document.getElementById('plot-frames').textContent)"
    image = "document.getElementById('plot').toDataURL()"
    with WrenchFeed(session) as feed:
        browser.wait_for(f"{samples} > 20")
        n1, f1, img1 = browser.js(samples), browser.js(frames), browser.js(image)
        estimator.publish(
            "estimate", bus.estimate_header(0, time.monotonic_ns(), 9, 0, 0.42, 6_000_000, "m")
        )
        browser.wait_for(f"{samples} > {n1 + 100}")
        n2, f2, img2 = browser.js(samples), browser.js(frames), browser.js(image)
    assert n2 > n1 and f2 > f1 and img2 != img1  # data arrived, redrawn, the picture moved
    # when the feed stops, the page holds every sample sent (all are inside its window)
    deadline = time.monotonic() + 10
    while (held := browser.js(samples)) != len(feed.sent):
        assert time.monotonic() < deadline, f"page holds {held} samples, {len(feed.sent)} sent"
        time.sleep(0.1)
    last = feed.sent[-1]
    assert browser.js("document.getElementById('last-measured').textContent") == f"{last:.3f}"
    assert browser.js("document.getElementById('last-estimated').textContent") == "0.420"
    assert browser.js("document.getElementById('limit-force').textContent") == "1.50"
    assert "wrench" in browser.js("document.getElementById('health-rates').textContent")
    assert "p99 6.0 ms" in browser.js("document.getElementById('health-latency').textContent")


def test_page_shows_the_stopped_banner_with_its_cause_and_clears_it(browser, live):
    server, url, session, _ = live
    open_page(browser, url)
    banner = "document.getElementById('banner')"
    assert browser.js(f"{banner}.hidden") is True
    limits = {"force_limit_n": 1.2, "estimate_limit_n": 1.1, "predict_limit_n": 1.3}
    session.publish("event", bus.event_header("limits", limits))
    browser.wait_for("document.getElementById('limit-force').textContent === '1.20'")
    session.publish("event", bus.event_header("stop", CAUSE))
    browser.wait_for(f"!{banner}.hidden")
    text = browser.js(f"{banner}.innerText")
    assert "STOPPED" in text and CAUSE in text
    assert browser.js(f"getComputedStyle({banner}).display") != "none"
    assert browser.js(f"{banner}.getBoundingClientRect().height") > 40
    assert browser.js("document.body.dataset.latch") == "stopped"
    session.publish("event", bus.event_header("clear", "operator"))
    browser.wait_for(f"{banner}.hidden")
    assert browser.js("document.body.dataset.latch") == "clear"


# --- the image panel, and STOP on the page against a mock session -----------------------------


def test_page_image_panel_shows_each_new_image_with_its_frame_index(browser, live):
    from mocks.oct.render import Renderer, Surface
    from rig.images import encode_image

    server, url, session, _ = live
    open_page(browser, url)
    renderer = Renderer()
    count = "Number(document.getElementById('image-count').textContent)"
    frame = "Number(document.getElementById('image-frame').textContent)"
    blank = browser.js("document.getElementById('bscan').toDataURL()")
    stop = threading.Event()

    def feed():  # a session's images: 10 Hz, the needle going in
        for i in range(600):
            vol = renderer.render(Surface(indentation_mm=0.05 * (i % 20), tip_y_mm=0.3))
            session.publish("image", *encode_image(100 + i, time.monotonic_ns(), vol))
            if stop.wait(0.1):
                return

    feeder = threading.Thread(target=feed, name="test-image-feed")
    feeder.start()
    try:
        browser.wait_for(f"{count} >= 2")
        f1 = browser.js(frame)
        browser.wait_for(f"{count} >= 5 && {frame} > {f1}")
    finally:
        stop.set()
        feeder.join()
    assert f1 >= 100 and browser.js(frame) > f1  # the newest frame, advancing
    assert browser.js("[$('bscan').width, $('bscan').height]") == [32, 430]  # x by depth
    assert browser.js("document.getElementById('bscan').toDataURL()") != blank  # drawn
    assert browser.js("document.getElementById('image-age').textContent").endswith(" ms")
    assert server.images_sent >= 5 and server.state.bad_images == 0
    # about 10 Hz on the page, never one image per 25 Hz update
    assert server.images_sent <= server.updates_sent


class SessionProcess:
    """`rig session --mock --display` with a terminal (a pty) as its stdin, so that its operator
    prompt is asked; its output lines are collected in a thread."""

    def __init__(self, tmp: Path, duration_s: float):
        import tomli_w

        from tests._session_helpers import FAST, NO_LIMIT, merged

        cfg, port0 = tmp / "rig.toml", "tcp://127.0.0.1:0"
        ephemeral = {"bus": {"endpoint": port0, "estimate_endpoint": port0}, "display": {"port": 0}}
        # a loaded 2-core machine can hold a stream back a few hundred ms: only the page stops
        lenient = {"safety": {"volume_stale_periods": 120, "wrench_stale_periods": 1000}}
        cfg.write_text(tomli_w.dumps(merged(FAST, NO_LIMIT, ephemeral, lenient)))
        self.out, self.truth = tmp / "runs", tmp / "truth.h5"
        cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--display", "--config",
               str(cfg), "--experiments", "1", "--duration", str(duration_s), "--out",
               str(self.out), "--truth", str(self.truth), "--session-id", "stop", "--seed", "3"]  # fmt: skip
        self._master, slave = pty.openpty()
        self.proc = subprocess.Popen(
            cmd, stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        os.close(slave)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, name="test-session-out", daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def line(self, prefix: str, timeout_s: float = 90.0) -> str:
        deadline = time.monotonic() + timeout_s
        while not (found := [x for x in list(self.lines) if x.startswith(prefix)]):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"no {prefix!r} line; output:\n{self.output()}")
            time.sleep(0.1)
        return found[0]

    def output(self) -> str:
        return "\n".join(self.lines)

    def close(self):
        self.proc.terminate()  # a no-op once it has exited
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(5)
        os.close(self._master)


def test_stop_on_the_page_stops_a_mock_session_and_a_confirmed_clear_answers_its_prompt(
    browser, tmp_path
):
    from mocks.truth import open_truth
    from recorder import open_experiment

    s = SessionProcess(tmp_path, duration_s=60)
    try:
        _stop_and_clear_on_the_page(browser, s)
        assert s.proc.wait(120) == 0, s.output()
    except AssertionError as e:
        raise AssertionError(f"{e}\nsession output:\n{s.output()}") from None
    finally:
        s.close()
    out = s.output()
    assert "cleared from the display page by" in out, out
    assert "control: requests refused" in out  # the refusals are reported, not only counted
    commands = list(open_truth(s.truth)["hexapod/command"])
    assert "#24" in commands  # the mock hexapod received the immediate stop
    with open_experiment(s.out / "stop" / "exp-000.h5") as e:
        assert e.status == "stopped: operator"
        stops = [d for _, kind, d in e.events if kind == "stop"]
    assert stops and stops[0].startswith("operator: who: display")


def _stop_and_clear_on_the_page(browser: DevTools, s: SessionProcess) -> None:
    page_url = s.line("display: http").split(" ", 1)[1]
    assert "#control=" in page_url and "&token=" in page_url
    control_port = int(page_url.split("#control=", 1)[1].split("&", 1)[0])
    token = page_url.split("&token=", 1)[1]
    page_origin = page_url.split("/#", 1)[0]
    open_page(browser, page_url)
    assert browser.js("document.getElementById('stop').disabled") is False
    # the image panel follows the session's volumes
    count = "Number(document.getElementById('image-count').textContent)"
    frame = "Number(document.getElementById('image-frame').textContent)"
    browser.wait_for(f"{count} >= 2", 60)
    f1 = browser.js(frame)
    browser.wait_for(f"{frame} > {f1}")
    s.line("experiment 0:")
    browser.wait_for("document.getElementById('events').textContent.includes('start')", 60)
    # refused: the page's own origin without the token, the token from another origin
    fetch = f"fetch('http://127.0.0.1:{control_port}/stop', {{method: 'POST'}})"
    assert browser.js(f"{fetch}.then(r => r.status)", await_promise=True) == 403
    for headers in ({"Origin": "http://evil.example", "X-Rig-Token": token},
                    {"Origin": page_origin}):  # fmt: skip
        conn = http.client.HTTPConnection("127.0.0.1", control_port, timeout=5)
        conn.request("POST", "/stop", body=b"{}", headers=headers)
        assert conn.getresponse().status == 403, headers
        conn.close()
    time.sleep(1.0)
    assert browser.js("document.body.dataset.latch") == "clear"  # nothing tripped
    # STOP on the page
    browser.js("document.getElementById('stop').click()")
    browser.wait_for("document.body.dataset.latch === 'stopped'")
    cause = browser.js("document.getElementById('banner-cause').textContent")
    assert cause.startswith("operator: who: display"), cause
    browser.wait_for("document.body.dataset.stop === 'sent'")
    assert "latch is set" in browser.js("document.getElementById('control-state').textContent")
    # clear on the page, behind a confirmation that names the cause, once the session asks
    browser.js("window.asked = []; window.confirm = (m) => { window.asked.push(m); return true; }")
    deadline = time.monotonic() + 60
    while browser.js("document.body.dataset.stop") != "cleared":
        assert time.monotonic() < deadline, s.output()
        browser.js("document.getElementById('clear').click()")
        time.sleep(0.5)
    asked = browser.js("window.asked")
    assert len(asked) == 1 and 'Clear the stop "operator: who: display' in asked[0]
    browser.wait_for("document.body.dataset.latch === 'clear'", 30)
