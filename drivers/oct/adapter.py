"""The reference OCT adapter: serve the volume stream (docs/oct-stream.md) from a lab's own code.

The OMES OCT has no public SDK, so the one piece a lab writes is a callable that waits for the
next finished volume and returns it. Everything else a rig needs of the OCT computer is here:
the TCP listener, the framing and both CRCs, one client at a time with reconnects, and a bounded
queue between acquisition and the network, so a slow or absent client never holds up the
acquisition (the oldest queued volume is dropped, and counted, instead).

The contract of the callable (`source`): it takes no argument, blocks until the next volume has
been acquired, and returns `(volume, t_start_ns)` or `(volume, t_start_ns, frame_index)`:

- `volume`: a numpy array of exactly the configured shape and dtype (C order is not required);
- `t_start_ns`: the volume's acquisition start on the OCT computer's clock, integer nanoseconds
  (`time.monotonic_ns()` taken when the scan began, or the device's own time stamp);
- `frame_index`: the device's own frame counter, where it has one; otherwise the adapter counts
  the volumes it is given (0, 1, 2, ...). A volume the adapter refuses or drops still takes its
  index, so the grabber on the rig sees the gap.

This module needs the standard library, numpy and `drivers/oct/protocol.py` (itself numpy only):
it runs on the OCT computer's Python (3.9 or newer, Windows, Linux or macOS) without the rest of
the stack. `python -m drivers.oct.adapter --source MODULE:FUNCTION` and `rig oct-adapter` are
the same program.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any
from urllib.parse import urlparse

import numpy as np

from drivers.oct.protocol import ProtocolError, dtype_code, encode_parts

DEFAULT_LISTEN = "tcp://0.0.0.0:50100"
DEFAULT_QUEUE_FRAMES = 30  # 0.5 s at 60 Hz: a passing hitch loses nothing, a stall not seconds
SEND_TIMEOUT_S = 2.0  # a client that takes nothing for this long is dropped
MAX_SOURCE_ERRORS = 10  # consecutive failures of the callable that end the adapter

# acquired: volumes the source returned; sent: written whole to a client; refused: not what the
# contract says (named in the log); overrun: dropped, oldest first, for a client that fell behind;
# no_client: acquired while nobody was connected; discarded: queued for a client that went away
STATS = ("acquired", "sent", "refused", "overrun", "no_client", "discarded", "source_errors",
         "connections", "disconnects", "send_errors")  # fmt: skip


class AdapterError(RuntimeError):
    """A setting or a source the adapter cannot serve; the message names it and the limit."""


def parse_listen(url: str) -> tuple[str, int]:
    u = urlparse(url)
    if u.scheme != "tcp" or not u.hostname or u.port is None:
        raise AdapterError(f"--listen {url!r}: must be tcp://HOST:PORT (e.g. {DEFAULT_LISTEN})")
    return u.hostname, u.port


def load_source(spec: str) -> Callable[[], Any]:
    """MODULE:FUNCTION, where MODULE is an importable name or a path to a .py file."""
    module_name, sep, func_name = spec.rpartition(":")
    if not sep or not module_name or not func_name:
        raise AdapterError(
            f"--source {spec!r}: must be MODULE:FUNCTION or path/to/file.py:FUNCTION"
        )
    if module_name.endswith(".py"):
        if not os.path.isfile(module_name):
            raise AdapterError(f"--source {spec!r}: no file {module_name!r}")
        loader = importlib.util.spec_from_file_location("oct_source", module_name)
        if loader is None or loader.loader is None:
            raise AdapterError(f"--source {spec!r}: {module_name!r} cannot be loaded as Python")
        module = importlib.util.module_from_spec(loader)
        loader.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(module_name)
        except ImportError as e:
            raise AdapterError(f"--source {spec!r}: module {module_name!r} not found ({e})") from e
    fn = getattr(module, func_name, None)
    if not callable(fn):
        raise AdapterError(f"--source {spec!r}: {module_name} has no callable {func_name!r}")
    return fn


class OCTAdapter:
    """Serves the frames of `source()` to one TCP client at a time (the rig's StreamGrabber).

    Three threads: `acquire` calls the source in a loop, checks and encodes each volume and queues
    it (never blocking on the network); `accept` takes the newest client; `send` writes the
    queued frames to it, each one whole, so every connection starts at a frame boundary."""

    def __init__(
        self,
        source: Callable[[], Any],
        shape: tuple[int, ...] = (32, 32, 430),
        dtype: str = "uint16",
        host: str = "127.0.0.1",
        port: int = 50100,
        queue_frames: int = DEFAULT_QUEUE_FRAMES,
        log: Callable[[str], Any] = print,
    ):
        self.source = source
        self.shape = tuple(int(n) for n in shape)
        try:
            dtype_code(dtype)
        except ProtocolError as e:
            raise AdapterError(f"--dtype {dtype}: {e}") from None
        self.dtype = (
            np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
        )
        if not self.shape or min(self.shape) < 1 or len(self.shape) > 8:
            raise AdapterError(f"--shape {shape}: 1 to 8 sizes, each >= 1")
        if not 1 <= int(queue_frames) <= 10_000:
            raise AdapterError(f"--queue {queue_frames}: must be 1..10000 frames")
        self.host, self.port = host, int(port)
        self.log = log
        self.stats = dict.fromkeys(STATS, 0)
        self.error: str | None = None  # why the acquisition ended, if it failed
        self._queue: deque = deque(maxlen=int(queue_frames))
        self._ready = threading.Condition()
        self._client: socket.socket | None = None
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._next_index = 0
        self._last_refusal = ""

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Listen and start both threads; the URL a grabber connects to."""
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, self.port))
        except OSError as e:
            s.close()
            raise AdapterError(
                f"--listen tcp://{self.host}:{self.port}: cannot listen ({e})"
            ) from e
        s.listen(2)
        s.settimeout(0.1)
        self._listener = s
        self.port = s.getsockname()[1]
        for target, name in (
            (self._acquire, "oct-adapter-acquire"),
            (self._accept_loop, "oct-adapter-accept"),
            (self._send_loop, "oct-adapter-send"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self.url

    @property
    def url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    @property
    def running(self) -> bool:
        return not self._stop.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """True once the adapter has stopped (closed, or its source failed for good)."""
        return self._stop.wait(timeout)

    def stop(self) -> None:
        """Ends serving; only sets an event, so a signal handler may call it."""
        self._stop.set()

    def close(self) -> None:
        self._stop.set()
        with self._ready:
            self._ready.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=5)
        self._threads.clear()
        for sock in (self._listener, self._client):
            if sock is not None:
                sock.close()
        self._listener = self._client = None

    def __enter__(self) -> OCTAdapter:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ acquisition
    def _acquire(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                got = self.source()
            except Exception as e:  # the lab's code: counted and named, a few in a row allowed
                self.stats["source_errors"] += 1
                failures += 1
                self.log(f"oct-adapter: the source raised {type(e).__name__}: {e}")
                if failures >= MAX_SOURCE_ERRORS:
                    self.error = f"the source failed {failures} times in a row (last: {e})"
                    self.log(f"oct-adapter: stopping: {self.error}")
                    self._stop.set()
                    with self._ready:
                        self._ready.notify_all()
                    return
                continue
            failures = 0
            frame = self._frame(got)
            if frame is not None:
                self._offer(frame)

    def _frame(self, got: Any) -> tuple | None:
        """The encoded frame of what the source returned, or None (refused, counted, named)."""
        index = self._next_index  # every call is an acquisition: a refusal is a gap to the rig
        self._next_index += 1
        self.stats["acquired"] += 1
        if not isinstance(got, tuple) or len(got) not in (2, 3):
            return self._refuse(
                index, f"returned {type(got).__name__}, not (volume, t_start_ns[, frame_index])"
            )
        volume, t_start = got[0], got[1]
        if len(got) == 3:
            if not isinstance(got[2], (int, np.integer)) or isinstance(got[2], bool) or got[2] < 0:
                return self._refuse(index, f"frame_index = {got[2]!r}: must be an integer >= 0")
            index = int(got[2])
            self._next_index = index + 1
        if not isinstance(volume, np.ndarray):
            return self._refuse(index, f"volume is {type(volume).__name__}, not a numpy array")
        if volume.shape != self.shape:
            return self._refuse(index, f"volume shape {volume.shape}, configured {self.shape}")
        if volume.dtype.newbyteorder("<") != self.dtype.newbyteorder("<"):
            return self._refuse(index, f"volume dtype {volume.dtype}, configured {self.dtype}")
        if not isinstance(t_start, (int, np.integer)) or isinstance(t_start, bool):
            return self._refuse(index, f"t_start_ns = {t_start!r}: must be integer nanoseconds")
        try:
            return encode_parts(index, int(t_start), volume)
        except ProtocolError as e:
            return self._refuse(index, str(e))

    def _refuse(self, index: int, why: str) -> None:
        self.stats["refused"] += 1
        if why != self._last_refusal:  # once per kind of mistake, not 60 lines a second
            self.log(f"oct-adapter: volume {index} refused: {why} (counted in 'refused')")
            self._last_refusal = why
        return None

    def _offer(self, frame: tuple) -> None:
        with self._ready:
            if self._client is None:
                self.stats["no_client"] += 1  # acquired, indexed, not sent: the client sees the gap
                return
            if len(self._queue) == self._queue.maxlen:
                self.stats["overrun"] += 1  # the deque drops the oldest below
            self._queue.append(frame)
            self._ready.notify()

    # ------------------------------------------------------------------ network
    def _accept_loop(self) -> None:
        """A new client replaces the current one (the grabber reconnecting)."""
        while not self._stop.is_set():
            try:
                c, peer = self._listener.accept()
            except OSError:  # the 0.1 s timeout (socket.timeout on 3.9), or closed
                continue
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c.settimeout(SEND_TIMEOUT_S)
            with self._ready:
                old, self._client = self._client, c
                self._discard_queue()  # the new connection starts with the next volume acquired
            if old is not None:
                old.close()
            self.stats["connections"] += 1
            self.log(f"oct-adapter: client {peer[0]}:{peer[1]} connected")

    def _discard_queue(self) -> None:
        """Frames queued for a client that is gone: counted, never sent to the next one."""
        self.stats["discarded"] += len(self._queue)
        self._queue.clear()

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            with self._ready:
                if not self._queue:
                    self._ready.wait(0.1)
                    continue
                client, frame = self._client, self._queue.popleft()
            if client is not None:
                self._send(client, frame)

    def _send(self, client: socket.socket, frame: tuple) -> None:
        head, payload, crc = frame
        try:
            client.sendall(head)
            client.sendall(payload)
            client.sendall(crc)
        except OSError as e:
            self.stats["send_errors"] += 1
            self._drop(client, f"send failed ({type(e).__name__}: {e})")
            return
        self.stats["sent"] += 1

    def _drop(self, client: socket.socket, why: str) -> None:
        with self._ready:
            if self._client is client:
                self._client = None
                self._discard_queue()
        client.close()
        self.stats["disconnects"] += 1
        self.log(f"oct-adapter: client dropped: {why}")

    def stats_line(self) -> str:
        return "oct-adapter: " + ", ".join(f"{k} {v}" for k, v in self.stats.items())


# ---------------------------------------------------------------------- the program
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", required=True,
                        help="MODULE:FUNCTION or path/to/file.py:FUNCTION, the callable that returns "
                             "(volume, t_start_ns[, frame_index]) for each acquired volume")  # fmt: skip
    parser.add_argument("--listen", default=DEFAULT_LISTEN,
                        help=f"where the rig's grabber connects (default {DEFAULT_LISTEN})")  # fmt: skip
    parser.add_argument("--shape", default="32,32,430",
                        help="the volume's shape, slowest axis first (default 32,32,430)")  # fmt: skip
    parser.add_argument("--dtype", default="uint16", help="the volume's dtype (default uint16)")
    parser.add_argument("--queue", type=int, default=DEFAULT_QUEUE_FRAMES,
                        help=f"volumes held for a slow client (default {DEFAULT_QUEUE_FRAMES})")  # fmt: skip
    parser.add_argument("--stats-every", type=float, default=10.0,
                        help="seconds between stats lines; 0: only at the end (default 10)")  # fmt: skip


def parse_shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(n) for n in text.split(","))
    except ValueError:
        raise AdapterError(
            f"--shape {text!r}: must be comma-separated sizes, e.g. 32,32,430"
        ) from None
    if not 1 <= len(shape) <= 8 or min(shape) < 1:
        raise AdapterError(f"--shape {text!r}: 1 to 8 sizes, each >= 1")
    return shape


def run(args: argparse.Namespace, log: Callable[[str], Any] = print) -> int:
    """Serve until a signal (exit 128 + its number) or a source that keeps failing (exit 1);
    AdapterError (a bad option or source) is the caller's to report (exit 2)."""
    if not 0 <= args.stats_every <= 3600:
        raise AdapterError(f"--stats-every {args.stats_every:g}: must be 0..3600 s")
    host, port = parse_listen(args.listen)
    shape = parse_shape(args.shape)
    source = load_source(args.source)
    adapter = OCTAdapter(source, shape, args.dtype, host, port, args.queue, log=log)
    got: list[int] = []

    def on_signal(signum, frame):
        got.append(signum)
        adapter.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        url = adapter.start()
        log(f"oct-adapter: serving {'x'.join(map(str, shape))} {np.dtype(args.dtype)} volumes of "
            f"{args.source} on {url}")  # fmt: skip
        next_stats = time.monotonic() + args.stats_every
        while not adapter.wait(0.2):
            if args.stats_every and time.monotonic() >= next_stats:
                log(adapter.stats_line())
                next_stats += args.stats_every
    finally:
        adapter.close()
        for s, h in old.items():
            signal.signal(s, h)
    log(adapter.stats_line())
    if got:
        return 128 + got[0]
    return 1 if adapter.error else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drivers.oct.adapter", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args, log=lambda text: print(text, flush=True))
    except AdapterError as e:
        print(f"oct-adapter: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
