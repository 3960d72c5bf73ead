"""The session's control endpoint: the display page's STOP, and its confirmed clear, on loopback.

    control = ControlEndpoint(lambda: session.latch).start()   # http://127.0.0.1:<port>/
    control.allow_display_port(8050)                            # the page's origin
    display_url + "#" + control.fragment                        # the link the session prints

A browser tab on any site can send requests to a loopback port, so a request is refused (403,
counted in `refused` by reason) unless it names this endpoint in its Host header (127.0.0.1,
localhost or [::1] with its port: a DNS-rebound name is not), comes from an allowed Origin (the
display page, http://127.0.0.1|localhost|[::1]:<display port>; a request without one is refused
too) and carries the per-session token (`secrets.token_urlsafe(32)`, compared in constant time)
in its `X-Rig-Token` header. The custom header makes every call a CORS preflighted one, so a page
of another origin cannot even send it. The token reaches the page in the URL's fragment, which a
browser never sends to a server.

    POST /stop    {}                      trips the session's one StopLatch, cause `operator`
    POST /status  {}                      the latch, and whether a clear is being asked for
    POST /clear   {"t_ns", "cause"}       answers the operator prompt, when one is open, for the
                                          trip /status named (t_ns as text)

Each request runs in its own thread (ThreadingHTTPServer): a STOP goes to `StopLatch.trip` at
once, which writes `#24` (hexapod.stop_now) before anything is recorded, and no receive thread
waits for it. A clear is never done here: it is only accepted while the session's procedure asks
its operator (`decide(trip)`, see `offer_clear`) for the very trip the page's confirmation named,
and the procedure then clears the latch and retracts as it does for a terminal answer.
"""

from __future__ import annotations

import contextlib
import getpass
import hmac
import json
import secrets
import threading
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from rig import safety

HOST = "127.0.0.1"
TOKEN_HEADER = "X-Rig-Token"
MAX_BODY_BYTES = 4096
REFUSALS = ("host", "origin", "token", "method", "path", "body")
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")


class ClearOffer:
    """An open operator prompt for one trip: the page's clear answers it (`wait`)."""

    def __init__(self, trip: safety.Trip):
        self.trip = trip
        self.operator: str | None = None
        self._answered = threading.Event()

    def answer(self, operator: str) -> None:
        self.operator = operator
        self._answered.set()

    def wait(self, timeout: float | None = None) -> str | None:
        """The operator who cleared from the page, or None (not yet)."""
        return self.operator if self._answered.wait(timeout) else None


class ControlEndpoint:
    """The loopback HTTP endpoint the display page sends STOP (and a confirmed clear) to."""

    def __init__(
        self,
        get_latch: Callable[[], safety.StopLatch | None] | None = None,
        port: int = 0,
        token: str | None = None,
        display_ports: tuple[int, ...] = (),
    ):
        self.get_latch = get_latch or (lambda: None)
        self.port = int(port)
        self.token = token or secrets.token_urlsafe(32)
        self._lock = threading.Lock()
        self._origins: set[str] = set()
        for p in display_ports:
            self.allow_display_port(p)
        self.refused: dict[str, int] = dict.fromkeys(REFUSALS, 0)
        self.last_refusal = ""
        self.stops = 0  # accepted STOP requests (the first one latches; later ones find it set)
        self.clears = 0  # accepted clears (answers to an open prompt)
        self.errors = 0  # requests that failed in their handler (a client gone mid-answer)
        self._offer: ClearOffer | None = None
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._hosts: frozenset[str] = frozenset()

    # ------------------------------------------------------------------ life
    def start(self) -> ControlEndpoint:
        handler = type("Handler", (_Handler,), {"control": self})
        self._server = _Server((HOST, self.port), handler)
        self.port = self._server.server_address[1]
        self._hosts = frozenset(f"{n}:{self.port}" for n in LOOPBACK_NAMES)
        self._thread = threading.Thread(
            target=self._server.serve_forever, args=(0.2,), name="control-http", daemon=True
        )
        self._thread.start()
        return self

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    @property
    def fragment(self) -> str:
        """What the display page's URL carries after `#`: this endpoint's port and the token."""
        return f"control={self.port}&token={self.token}"

    @property
    def link(self) -> str:
        """The endpoint and its token in one text (`rig display --control LINK`)."""
        return f"{self.url}#token={self.token}"

    def allow_display_port(self, port: int) -> None:
        """Accept requests from the display page served on this loopback port."""
        if int(port) <= 0:  # an ephemeral port that is not bound yet names no page
            return
        with self._lock:
            self._origins.update(f"http://{n}:{int(port)}" for n in LOOPBACK_NAMES)

    def close(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def __enter__(self) -> ControlEndpoint:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ checks
    def origin_allowed(self, origin: str | None) -> bool:
        with self._lock:
            return origin is not None and origin.strip().lower() in self._origins

    def token_ok(self, token: str | None) -> bool:
        return token is not None and hmac.compare_digest(
            token.strip().encode("utf-8", "replace"), self.token.encode()
        )

    def refusal(self, headers: Any, with_token: bool = True) -> tuple[str, str] | None:
        """(reason, why) for a request refused on its headers, or None."""
        host = headers.get_all("Host") or []
        if len(host) != 1 or host[0].strip().lower() not in self._hosts:
            return "host", f"Host {', '.join(host) or '(none)'} is not this endpoint"
        origin = headers.get_all("Origin") or []
        if len(origin) != 1 or not self.origin_allowed(origin[0]):
            return "origin", f"Origin {', '.join(origin) or '(none)'} is not the display page"
        if with_token:
            tokens = headers.get_all(TOKEN_HEADER) or []
            if len(tokens) != 1 or not self.token_ok(tokens[0]):
                return "token", f"no valid {TOKEN_HEADER} (the token in the session's link)"
        return None

    def count_refusal(self, reason: str, why: str) -> None:
        with self._lock:
            self.refused[reason] += 1
            self.last_refusal = why

    # ------------------------------------------------------------------ actions
    def stop(self, origin: str) -> tuple[int, dict]:
        latch = self.get_latch()
        if latch is None:
            return 409, {"error": "no stop latch yet: the session has not connected the hexapod"}
        with self._lock:
            self.stops += 1
        latched = latch.trip(safety.OPERATOR, f"who: display (STOP on the page at {origin})")
        trip = latch.tripped
        return 200, {"stopped": True, "latched": latched, "cause": getattr(trip, "cause", None)}

    def status(self) -> dict:
        latch = self.get_latch()
        trip = None if latch is None else latch.tripped
        with self._lock:
            offer = self._offer
        asking = offer is not None and trip is not None and offer.trip == trip
        return {
            "connected": latch is not None,
            "stopped": trip is not None,
            "cause": None if trip is None else trip.cause,
            "detail": None if trip is None else trip.detail,
            "t_ns": None if trip is None else str(trip.t_ns),  # text: beyond 2**53 in JS
            "clear_allowed": asking,
        }

    def clear(self, body: dict) -> tuple[int, dict]:
        latch = self.get_latch()
        trip = None if latch is None else latch.tripped
        with self._lock:
            offer = self._offer
        if trip is None:
            return 409, {"error": "the latch is not set: nothing to clear"}
        if offer is None or offer.trip != trip:
            return 409, {
                "error": "the session is not asking to clear this stop (answer at the terminal "
                "that runs it, or it ends stopped)"
            }
        if body.get("t_ns") != str(trip.t_ns) or body.get("cause") != trip.cause:
            return 409, {
                "error": f"the confirmation named stop {body.get('cause')!r} at "
                f"{body.get('t_ns')!r}; the latch holds {trip.cause!r} at {trip.t_ns}"
            }
        with self._lock:
            self.clears += 1
        offer.answer(f"{getpass.getuser()} (display)")
        return 200, {"cleared": True, "cause": trip.cause}

    @contextlib.contextmanager
    def offer_clear(self, trip: safety.Trip) -> Iterator[ClearOffer]:
        """While the procedure asks its operator about `trip`, the page may answer (`/clear`)."""
        offer = ClearOffer(trip)
        with self._lock:
            self._offer = offer
        try:
            yield offer
        finally:
            with self._lock:
                if self._offer is offer:
                    self._offer = None

    def counters(self) -> dict:
        with self._lock:
            return {"stops": self.stops, "clears": self.clears, "errors": self.errors,
                    "refused": dict(self.refused)}  # fmt: skip


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A request that failed (the client left mid-answer): counted, never a traceback."""
        self.RequestHandlerClass.control.errors += 1


class _Handler(BaseHTTPRequestHandler):
    control: ControlEndpoint  # set per endpoint by ControlEndpoint.start
    timeout = 5  # a client that sends nothing holds its thread at most this long
    server_version = "rig-control"
    sys_version = ""

    def log_message(self, format: str, *args: Any) -> None:  # the counters say what happened
        pass

    def _reply(self, status: int, body: dict, origin: str | None = None) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("Vary", "Origin")
        if origin is not None:  # only the display page's origin may read the answer
            self.send_header("Access-Control-Allow-Origin", origin)
        self.end_headers()
        self.wfile.write(data)

    def _refuse(self, reason: str, why: str, status: int = 403, origin: str | None = None):
        self.control.count_refusal(reason, why)
        self._reply(status, {"error": f"refused: {why}"}, origin)

    def _allowed_origin(self) -> str | None:
        origin = self.headers.get_all("Origin") or []
        return origin[0] if len(origin) == 1 and self.control.origin_allowed(origin[0]) else None

    def do_OPTIONS(self) -> None:  # the browser's CORS preflight (it carries no token)
        why = self.control.refusal(self.headers, with_token=False)
        if why is not None:
            return self._refuse(*why)
        if self.path not in ("/stop", "/status", "/clear"):
            return self._refuse("path", f"no such control {self.path[:60]!r}", 404)
        self.send_response(204)
        self.send_header("Access-Control-Allow-Origin", self.headers["Origin"])
        self.send_header("Access-Control-Allow-Methods", "POST")
        self.send_header("Access-Control-Allow-Headers", f"Content-Type, {TOKEN_HEADER}")
        self.send_header("Access-Control-Max-Age", "600")
        self.send_header("Vary", "Origin")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def do_POST(self) -> None:
        c = self.control
        why = c.refusal(self.headers)
        if why is not None:
            # the page may read why its token was refused; nobody else learns anything
            return self._refuse(*why, origin=self._allowed_origin() if why[0] == "token" else None)
        origin = self.headers["Origin"]
        if self.path not in ("/stop", "/status", "/clear"):
            return self._refuse("path", f"no such control {self.path[:60]!r}", 404, origin)
        if self.path == "/stop":  # trips before the body is read: the stop waits for nothing
            answer = c.stop(origin)
            self._body()  # read, so that closing never resets the connection before the answer
            return self._reply(*answer, origin)
        body = self._body()
        if body is None:
            return self._refuse("body", "the body must be a JSON object", 400, origin)
        if self.path == "/status":
            return self._reply(200, c.status(), origin)
        return self._reply(*c.clear(body), origin)

    def _body(self) -> dict | None:
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            return None
        if not 0 <= n <= MAX_BODY_BYTES:
            return None
        try:
            obj = json.loads(self.rfile.read(n) or b"{}")
        except (ValueError, OSError):
            return None
        return obj if isinstance(obj, dict) else None

    def do_GET(self) -> None:
        self._refuse("method", "GET: the control endpoint takes POST only", 405)

    do_PUT = do_DELETE = do_PATCH = do_HEAD = do_GET
