"""The live force display: bus -> DisplayState -> a local web page (websocket) or a terminal (rich).

The display is a viewer, never part of the safety path: it subscribes to the bus (wrench, event
and, when asked, volume headers; estimate from the estimator's endpoint), keeps a bounded window of
what it saw, and pushes compact JSON updates at ~25 Hz to every connected browser. A browser that
cannot keep up misses updates (counted) rather than growing a queue.

Shown: measured tip force (wrench header `force_n`, else |`tip`|), estimated force (estimate with
horizon 0) and predicted force (horizon f > 0, plotted at t + f OCT periods), the limit lines
(CLI flags first; an `event` of kind "limits" whose detail is JSON {force_limit_n,
estimate_limit_n, predict_limit_n} replaces them), the latch (an `event` "stop" latches with its
detail as the cause, "clear" clears it), and stream health (rates, gaps, estimate latency, skips).

Every message comes through rig.bus.Subscriber, so rig.bus.decode_message has checked its part
count, header and the fields every reader uses; the display then checks the optional fields only
it reads (an estimate's `latency_ns`, `skipped`, `model`; a wrench's `tip` when it has no
`force_n`). A message that fails either check is rejected and counted (health `malformed`, and
`rejects` by reason, `last_error`), never applied: one bad header must not end the bus thread,
which would leave the page served but frozen.

Who may ask: a browser tab on any site can reach a loopback port. Every request (page, assets,
`/state.json`, the `/ws` handshake) must carry a Host header naming this display, the bind host,
127.0.0.1, localhost or [::1] with its port (a DNS-rebound name is refused), and an Origin, when it
has one, of http://<such a host> (another site's websocket or fetch is refused; a client that is not
a browser sends none). Anything else gets 403 and is counted (health `refused`).

Page protocol (websocket `/ws`): first a {"type": "snapshot", ...} with the whole window, then
{"type": "update", ...} with the samples since the previous update. Times are seconds since the
server started (host monotonic clock); `now` is the server's time at sending. Samples are
[t, force] pairs; `m0`, `e0`, `p0` give the running index of each list's first sample, so the page
drops a sample it already holds (one may repeat across a snapshot and the next update).
Then {"type": "image", ...} (rig.images.page_image) whenever a newer `image` arrived, at most
`image_hz`: the B-scan through the needle and the depth map, their frame index and age.

The page's STOP and clear do not go through this server: they go to the session's control
endpoint (rig.control), whose port and token the page's URL carries after `#` (`control_fragment`).
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from importlib import resources
from typing import Any

import numpy as np
import zmq

from rig.bus import Message, Subscriber
from rig.images import IMAGE_HZ, NeedleImage, decode_image, page_image
from rig.messages import MalformedMessage, check_display_fields
from rig.web_origin import allowed_hosts, refusal

LIMIT_KEYS = ("force_limit_n", "estimate_limit_n", "predict_limit_n")
STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}


class _Series:
    """A bounded time series, plus the points not yet sent in an update."""

    def __init__(self, maxlen: int):
        self.points: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self.new: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self.count = 0

    def add(self, t: float, v: float) -> None:
        p = (round(t, 4), round(v, 4))
        self.points.append(p)
        self.new.append(p)
        self.count += 1

    def take(self) -> list:
        out = list(self.new)
        self.new.clear()
        return out

    def trim(self, t_min: float) -> None:
        while self.points and self.points[0][0] < t_min:
            self.points.popleft()

    def last(self) -> float | None:
        return self.points[-1][1] if self.points else None


def _parse_detail(detail: str) -> dict | None:
    try:
        obj = json.loads(detail)
    except (TypeError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


class DisplayState:
    """What the display knows; thread-safe (the bus thread applies, the UI takes)."""

    def __init__(
        self,
        window_s: float = 10.0,
        limits: Mapping[str, float | None] | None = None,
        oct_rate_hz: float = 60.0,
        max_points: int = 50_000,
    ):
        self.window_s = float(window_s)
        self.oct_rate_hz = float(oct_rate_hz)
        self.epoch_ns = time.monotonic_ns()
        self._lock = threading.Lock()
        self.measured = _Series(max_points)
        self.estimated = _Series(max_points)
        self.predicted = _Series(max_points)
        self.limits: dict[str, float | None] = {k: None for k in LIMIT_KEYS}
        for k, v in (limits or {}).items():
            if k not in self.limits:
                raise ValueError(f"display limit {k!r}: must be one of {', '.join(LIMIT_KEYS)}")
            self.limits[k] = None if v is None else float(v)
        self.latch: dict[str, Any] = {"stopped": False, "cause": "", "t": None}
        self.events: deque[dict] = deque(maxlen=8)
        self._arrivals: dict[str, deque[int]] = {}
        self._last_arrival: dict[str, int] = {}
        self.latency_ns: deque[int] = deque(maxlen=600)
        self.skipped = 0
        self.model = ""
        self.last_frame_index: int | None = None
        self.horizon: int | None = None
        self.no_force = 0  # wrench headers without force_n or tip
        self.bus: dict[str, Any] = {"gaps": {}, "malformed": 0, "rejects": {}, "last_error": None}
        self.rejects: dict[str, int] = {}  # messages the display itself refused, by reason
        self.last_error: str | None = None
        self.client_drops = 0
        self.clients = 0
        self.refused = 0  # requests refused for their Host or Origin (DisplayServer)
        self.image: NeedleImage | None = None  # the newest `image` (B-scan, depth map)
        self.images = 0
        self.bad_images = 0

    def set_image(self, msg: Message) -> None:
        """Take an `image` message (the bus thread); one that breaks the format is counted."""
        try:
            img = decode_image(msg)
        except (MalformedMessage, KeyError, TypeError, ValueError):
            with self._lock:
                self.bad_images += 1
            return
        with self._lock:
            self.image = img
            self.images += 1

    def image_message(self, now_ns: int | None = None) -> tuple[int, dict | None]:
        """(how many images so far, the newest as the page's message or None)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            img, n = self.image, self.images
        return n, None if img is None else page_image(img, self.epoch_ns, now)

    def _t(self, t_ns: int) -> float:
        return (int(t_ns) - self.epoch_ns) / 1e9

    def apply(self, msg: Message, t_recv_ns: int | None = None) -> None:
        """Take one bus message into the state."""
        now = time.monotonic_ns() if t_recv_ns is None else t_recv_ns
        h = msg.header
        try:
            check_display_fields(msg.topic, h)
        except MalformedMessage as e:
            with self._lock:
                self.rejects[e.reason] = self.rejects.get(e.reason, 0) + 1
                self.last_error = f"topic {msg.topic!r}: {e}"
            return
        with self._lock:
            arr = self._arrivals.setdefault(msg.topic, deque(maxlen=20_000))
            arr.append(now)
            self._last_arrival[msg.topic] = now
            t = self._t(h.get("t_ns", now))
            if msg.topic == "wrench":
                f = h.get("force_n")
                if f is None and isinstance(h.get("tip"), list) and len(h["tip"]) == 3:
                    f = math.sqrt(sum(float(x) ** 2 for x in h["tip"]))
                if f is None:
                    self.no_force += 1
                else:
                    self.measured.add(t, float(f))
            elif msg.topic == "estimate":
                horizon = int(h.get("horizon", 0))
                self.horizon = horizon
                if horizon > 0:
                    self.predicted.add(t + horizon / self.oct_rate_hz, float(h["force"]))
                else:
                    self.estimated.add(t, float(h["force"]))
                if "latency_ns" in h:
                    self.latency_ns.append(int(h["latency_ns"]))
                self.skipped += int(h.get("skipped", 0))
                self.model = str(h.get("model", ""))
                self.last_frame_index = h.get("frame_index")
            elif msg.topic == "volume":
                self.last_frame_index = h.get("frame_index", self.last_frame_index)
            elif msg.topic == "event":
                self._event(str(h.get("kind", "")), str(h.get("detail", "")), t)

    def _event(self, kind: str, detail: str, t: float) -> None:
        self.events.append({"t": round(t, 3), "kind": kind, "detail": detail[:300]})
        if kind == "limits":
            obj = _parse_detail(detail) or {}
            for k in LIMIT_KEYS:
                v = obj.get(k, obj.get(k.removesuffix("_limit_n")))
                if isinstance(v, int | float) and math.isfinite(v):
                    self.limits[k] = float(v)
        elif kind == "stop":
            obj = _parse_detail(detail)
            cause = detail
            if obj is not None:
                cause = str(obj.get("cause", obj.get("reason", detail)))
                extra = {k: v for k, v in obj.items() if k not in ("cause", "reason")}
                if extra:
                    cause += " (" + ", ".join(f"{k} {v}" for k, v in extra.items()) + ")"
            self.latch = {"stopped": True, "cause": cause or "(no cause given)", "t": round(t, 3)}
        elif kind == "clear":
            self.latch = {"stopped": False, "cause": "", "t": round(t, 3)}

    def set_bus_counters(
        self,
        gaps: Mapping[str, int],
        malformed: int,
        rejects: Mapping[str, int] | None = None,
        last_error: str | None = None,
    ) -> None:
        """The subscribers' counters (rig.bus.Subscriber): gaps, rejects and the newest reason."""
        with self._lock:
            self.bus = {
                "gaps": dict(gaps),
                "malformed": int(malformed),
                "rejects": dict(rejects or {}),
                "last_error": last_error,
            }

    def _rejects(self) -> tuple[int, dict[str, int]]:
        """Every rejected message: the subscribers' and the display's own, by reason."""
        by = dict(self.bus.get("rejects") or {})
        for k, v in self.rejects.items():
            by[k] = by.get(k, 0) + v
        return int(self.bus["malformed"]) + sum(self.rejects.values()), by

    def _rate(self, topic: str, now: int) -> float:
        arr = self._arrivals.get(topic)
        if not arr:
            return 0.0
        while arr and arr[0] < now - 2_000_000_000:
            arr.popleft()
        return len(arr) / 2.0

    def _status(self, now: int) -> dict:
        lat = np.asarray(self.latency_ns, dtype=np.float64)
        latency = None
        if lat.size:
            p50, p99 = np.percentile(lat, [50, 99]) / 1e6
            latency = {"last": round(lat[-1] / 1e6, 2), "p50": round(p50, 2), "p99": round(p99, 2)}
        topics = ("wrench", "estimate", "event", "volume", "image")
        malformed, rejects = self._rejects()
        return {
            "now": round(self._t(now), 4),
            "window_s": self.window_s,
            "latch": dict(self.latch),
            "limits": dict(self.limits),
            "health": {
                "rate_hz": {k: self._rate(k, now) for k in topics if k in self._arrivals},
                "age_s": {k: round((now - v) / 1e9, 2) for k, v in self._last_arrival.items()},
                "gaps": self.bus["gaps"],
                "malformed": malformed,
                "rejects": rejects,
                "last_error": self.last_error or self.bus.get("last_error"),
                "latency_ms": latency,
                "skipped": self.skipped,
                "model": self.model,
                "horizon": self.horizon,
                "frame_index": self.last_frame_index,
                "no_force": self.no_force,
                "client_drops": self.client_drops,
                "clients": self.clients,
                "refused": self.refused,
                "image": {
                    "count": self.images,
                    "bad": self.bad_images,
                    "frame_index": None if self.image is None else self.image.frame_index,
                    "age_s": None
                    if self.image is None
                    else round((now - self.image.t_ns) / 1e9, 3),
                },
            },
            "last": {
                "measured": self.measured.last(),
                "estimated": self.estimated.last(),
                "predicted": self.predicted.last(),
            },
            "counts": {
                "measured": self.measured.count,
                "estimated": self.estimated.count,
                "predicted": self.predicted.count,
            },
            "events": list(self.events),
        }

    def snapshot(self, now_ns: int | None = None) -> dict:
        """The whole window (for a new page and for the terminal)."""
        return self._message("snapshot", now_ns, lambda series: list(series.points))

    def take_update(self, now_ns: int | None = None) -> dict:
        """The samples since the previous update, with the current status."""
        return self._message("update", now_ns, lambda series: series.take())

    def _message(self, kind: str, now_ns: int | None, points) -> dict:
        """Status plus, per series, `points(series)` and how many samples came before them."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            t_min = self._t(now) - self.window_s - 1.0
            for s in (self.measured, self.estimated, self.predicted):
                s.trim(t_min)
            out = self._status(now)
            out.update(type=kind)
            for key, series in (("m", self.measured), ("e", self.estimated), ("p", self.predicted)):
                out[key] = points(series)
                out[key + "0"] = series.count - len(out[key])
        return out


class BusFeed:
    """A thread that applies bus messages to a DisplayState (closed with close())."""

    def __init__(
        self,
        state: DisplayState,
        bus: str,
        estimates: str | None,
        volumes: bool = False,
        images: bool = True,
    ):
        self.state = state
        topics = ["wrench", "event"] + (["volume"] if volumes else [])
        # decode=False: the display reads headers only, so payloads are never turned into arrays
        self.subs = [Subscriber(bus, topics, hwm=5000, decode=False)]
        if estimates:
            self.subs.append(Subscriber(estimates, ["estimate"], hwm=2000, decode=False))
        # the images (~27 KB, 10 Hz) on their own socket, decoded: only the newest is kept
        self.images = Subscriber(bus, ["image"], hwm=8) if images else None
        if self.images is not None:
            self.subs.append(self.images)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="display-bus", daemon=True)

    def start(self) -> BusFeed:
        self._thread.start()
        return self

    def _run(self) -> None:
        poller = zmq.Poller()
        for s in self.subs:
            poller.register(s.socket, zmq.POLLIN)
        while not self._stop.is_set():
            ready = dict(poller.poll(50))
            for s in self.subs:
                if s.socket in ready:
                    msgs = s.drain(limit=5000)
                    if s is self.images:
                        if msgs:
                            self.state.set_image(msgs[-1])
                        for msg in msgs:
                            self.state.apply(msg)  # counted in the rates, not drawn
                        continue
                    for msg in msgs:
                        self.state.apply(msg)
            gaps: dict[str, int] = {}
            for s in self.subs:
                for k, v in s.gaps.items():
                    gaps[k] = gaps.get(k, 0) + v
            rejects: dict[str, int] = {}
            for s in self.subs:
                for k, v in s.rejects.items():
                    rejects[k] = rejects.get(k, 0) + v
            errors = [s.last_error for s in self.subs if s.last_error]
            self.state.set_bus_counters(
                gaps, sum(s.malformed for s in self.subs), rejects, errors[-1] if errors else None
            )

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for s in self.subs:
            s.close()


def _static(name: str) -> bytes:
    return resources.files("rig").joinpath("display_static", name).read_bytes()


class DisplayServer:
    """The web display: static page + websocket `/ws` on one loopback HTTP port.

    `start()` returns the page's URL; `close()` stops the server, the bus thread and the sockets.
    Limits given here are the starting values (a "limits" event replaces them).
    """

    def __init__(
        self,
        bus: str = "tcp://127.0.0.1:5555",
        estimates: str | None = "tcp://127.0.0.1:5556",
        host: str = "127.0.0.1",
        port: int = 8050,
        force_limit: float | None = None,
        estimate_limit: float | None = None,
        predict_limit: float | None = None,
        window_s: float = 10.0,
        update_hz: float = 25.0,
        volumes: bool = False,
        oct_rate_hz: float = 60.0,
        max_client_buffer: int = 1 << 20,
        images: bool = True,
        image_hz: float = IMAGE_HZ,
    ):
        limits = dict(zip(LIMIT_KEYS, (force_limit, estimate_limit, predict_limit), strict=True))
        self.state = DisplayState(window_s, limits, oct_rate_hz)
        self.bus, self.estimates, self.volumes = bus, estimates, volumes
        self.host, self.port = host, int(port)
        self.update_hz = float(update_hz)
        self.images, self.image_hz = bool(images), float(image_hz)
        self.images_sent = 0
        self.bound_port: int | None = None  # the real port once started
        self.max_client_buffer = int(max_client_buffer)
        self.updates_sent = 0
        self.refused = 0  # requests refused for their Host or Origin
        self._hosts: frozenset[str] = frozenset()
        self._feed: BusFeed | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._closing: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.url: str | None = None

    def start(self) -> str:
        self._feed = BusFeed(
            self.state, self.bus, self.estimates, self.volumes, images=self.images
        ).start()
        self._thread = threading.Thread(target=self._serve_thread, name="display-http", daemon=True)
        self._thread.start()
        if not self._ready.wait(10) or self._error is not None:
            self.close()
            raise RuntimeError(f"display: cannot serve on {self.host}:{self.port}: {self._error}")
        return self.url

    def _serve_thread(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as e:
            self._error = e
            self._ready.set()
        finally:
            self._loop.close()

    def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        why = refusal(request.headers, self._hosts)
        if why is not None:
            self.refused += 1
            self.state.refused = self.refused
            return connection.respond(403, f"forbidden: {why}\n")
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            return None
        if path == "/state.json":
            body = json.dumps(self.state.snapshot()).encode()
            ctype = "application/json"
        elif path in STATIC:
            name, ctype = STATIC[path]
            body = _static(name)
        else:
            return connection.respond(404, f"not found: {path}\n")
        headers = Headers(
            [
                ("Content-Type", ctype),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("Connection", "close"),
            ]
        )
        return Response(200, "OK", headers, body)

    async def _handler(self, connection) -> None:
        await connection.send(json.dumps(self.state.snapshot()))
        _, image = self.state.image_message()
        if image is not None:
            await connection.send(json.dumps(image, separators=(",", ":")))
        async for _ in connection:  # the page sends nothing we need; wait for it to leave
            pass

    async def _main(self) -> None:
        from websockets.asyncio.server import broadcast, serve

        self._closing = asyncio.Event()
        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            compression=None,
            max_size=1 << 16,
        ) as server:
            port = server.sockets[0].getsockname()[1]
            self._hosts = allowed_hosts(self.host, port)
            self.bound_port = port
            shown = f"[{self.host}]" if ":" in self.host else self.host
            self.url = f"http://{shown}:{port}/"
            self._ready.set()
            period = 1.0 / self.update_hz
            # at most image_hz (0.8 of the period: an image that comes a little early still goes)
            image_period_ns = int(0.8e9 / self.image_hz) if self.image_hz > 0 else None
            images_seen, next_image_ns = 0, 0
            while not self._closing.is_set():
                try:
                    await asyncio.wait_for(self._closing.wait(), timeout=period)
                except TimeoutError:
                    pass
                conns = list(server.connections)
                self.state.clients = len(conns)
                update = self.state.take_update()
                if not conns:
                    continue
                ok = []
                for c in conns:
                    if c.transport.get_write_buffer_size() > self.max_client_buffer:
                        self.state.client_drops += 1  # a stalled page misses updates
                    else:
                        ok.append(c)
                broadcast(ok, json.dumps(update, separators=(",", ":")))
                self.updates_sent += 1
                now = time.monotonic_ns()
                if image_period_ns is not None and now >= next_image_ns:
                    n, image = self.state.image_message(now)
                    if image is not None and n != images_seen:
                        images_seen, next_image_ns = n, now + image_period_ns
                        broadcast(ok, json.dumps(image, separators=(",", ":")))
                        self.images_sent += 1

    def wait_connected(self, publisher, timeout_s: float = 5.0) -> None:
        """Block until the bus thread receives from `publisher` (tests, embedding sessions)."""
        from rig.bus import connect

        subs = [s for s in self._feed.subs if s.endpoint == publisher.endpoint]
        if not subs:
            raise ValueError(f"display: not subscribed to {publisher.endpoint}")
        connect(publisher, *subs, timeout_s=timeout_s, read=False)

    def close(self) -> None:
        if self._loop is not None and self._closing is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._closing.set)
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        if self._feed is not None:
            self._feed.close()
            self._feed = None

    def __enter__(self) -> DisplayServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# The terminal display (rich)
