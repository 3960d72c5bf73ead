"""OCTMock: the OCT computer's stream adapter, simulated (docs/oct-stream.md on TCP).

Timing follows a free-running device: frame k is acquired over [start_k, start_k + period] with
start_k = start_0 + k * period on the DEVICE clock (mocks.clock.DeviceClock: offset and drift), so
the host sees the device's drift. The surface is the world's state at the true host time of the
middle of the window, taken just after that time has passed (never a guess of the future) and
rendered before the window ends; t_device_ns is the device clock at acquisition start; the frame
is sent when the acquisition ends plus one transport delay (clock.delay_ns()), and the truth
records the time it really went out (t_send) next to the scheduled t_mid.

Latency (`latency_ns` >= 0, `[mock] oct_latency_ns`): the volume stamped for the window around
t_mid shows the tissue as it was at t_mid - latency_ns (the device stamps its frames late), so
the stack stamps every volume latency_ns too late until `[oct] latency_offset_ns = -latency_ns`
(added to each volume's time by drivers.oct) corrects it; `rig calibrate latency` measures it.
The truth's oct/t_mid_ns stays the stamped mid time (what the clock fit must recover); the time
a volume really shows is t_mid_ns - the file's `oct_latency_ns` attribute. Frames are acquired whether or not
a client is connected, as on the real device: a client that connects late or reconnects sees the
gap in frame_index. One client at a time; a new connection replaces the old one. A sender that
falls BACKLOG_FRAMES behind (the host too loaded to render in time, a client that stopped
reading) loses the older frames (stat `overrun`, a gap in frame_index), as a real adapter's ring
buffer does: the frames that go out are at most a few periods late, never seconds.

Rendering: in this thread, or with `render_process=True` (the mock rig's choice) in a process of
its own (mocks.oct.render_process: the rig's other mocks hold the GIL a third of the time, which
made a render late by a frame on a loaded host); a failed render process is given up for this
thread's renderer (stat `render_fallbacks`, `render_error`).

Faults (constructor `faults=` or thread-safe `set_faults(...)`, each consumed as it acts):
drop_next=n (skip sending the next n frames), drop_indices={...} (skip those frame indices),
stall_s=x (the sender freezes for x seconds once; frames queue up and go out late in a burst),
disconnect=True (send half of the next frame, then close the connection), corrupt_header=n and
corrupt_payload=n (flip one byte in the header / payload of the next n frames), freeze=n (the
next n frames acquired carry the payload of the frame before them under their own fresh headers:
a frozen picture that every header and CRC check passes; stat `frozen`).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

from drivers.oct.protocol import encode_parts
from mocks.clock import DeviceClock
from mocks.oct.render import Renderer, Surface
from mocks.oct.render_process import RenderError, RenderProcess

SurfaceProvider = Callable[[int], Surface]

# how long after t_mid the surface is taken: the world has integrated past t_mid on its 1 kHz grid
# by then (it advances to now on each query), and the rest of the window is left for rendering
STATE_SETTLED_NS = 1_000_000
# frames the adapter holds for a sender that has fallen behind (a starved host rendering too
# slowly, a client that stopped reading): older frames are lost, as a real adapter's ring buffer
# overwrites them, so the send lag stays bounded and every frame sent keeps a real time
BACKLOG_FRAMES = 30  # 0.5 s at 60 Hz: the hitches of a shared host lose nothing

_FAULT_KEYS = (
    "drop_next",
    "drop_indices",
    "stall_s",
    "disconnect",
    "corrupt_header",
    "corrupt_payload",
    "freeze",
)


class OCTMock:
    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 60.0,
        shape: tuple[int, int, int] = (32, 32, 430),
        surface_provider: SurfaceProvider | None = None,
        clock: DeviceClock | None = None,
        truth=None,
        seed: int = 0,
        material: str = "phantom",
        fov_mm: tuple[float, float, float] = (3.0, 3.0, 3.5),
        faults: dict | None = None,
        latency_ns: int = 0,
        render_process: bool = False,
    ):
        if rate_hz <= 0:
            raise ValueError(f"rate_hz = {rate_hz}: must be > 0")
        self.host, self.port = host, int(port)
        self.rate_hz = float(rate_hz)
        if latency_ns < 0:
            raise ValueError(f"latency_ns = {latency_ns}: must be >= 0 (the tissue seen is past)")
        self.latency_ns = int(latency_ns)
        self.shape = tuple(shape)
        self.material = material
        self.surface_provider = surface_provider or self._resting_surface
        self.clock = clock or DeviceClock()
        self.truth = truth
        self.fov_mm, self.seed = tuple(fov_mm), int(seed)
        self.render_process = bool(render_process)  # started with the sender (start())
        self._render_process: RenderProcess | None = None
        self.renderer: Renderer | None = None
        self.render_error: str | None = None  # why the render process was given up, if it was
        if not self.render_process:
            self._local_renderer()
        self._faults: dict = {"drop_indices": set()}
        self._lock = threading.Lock()
        if faults:
            self.set_faults(**faults)
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self.stats = {
            "frames": 0,  # acquired
            "sent": 0,
            "dropped": 0,
            "corrupted_header": 0,
            "corrupted_payload": 0,
            "frozen": 0,  # frames acquired with the payload of the frame before them (freeze=n)
            "disconnects": 0,
            "stalls": 0,
            "late": 0,  # frames sent more than one period after their acquisition ended
            "overrun": 0,  # acquired while the sender was BACKLOG_FRAMES behind: never sent
            "no_client": 0,  # acquired while nobody was connected
            "connections": 0,
            "send_errors": 0,
            "render_fallbacks": 0,  # the render process failed: rendered in this process since
        }

    def _local_renderer(self) -> Renderer:
        if self.renderer is None:
            self.renderer = Renderer(self.shape, self.fov_mm, self.seed)
            self.renderer.render(
                Surface(material=self.material)
            )  # the material now, not in frame 0
        return self.renderer

    def _render(self, surface: Surface):
        rp = self._render_process
        if rp is not None:
            try:
                return rp.render(surface)
            except RenderError as e:
                self._render_process = None
                self.stats["render_fallbacks"] += 1
                self.render_error = str(e)
                rp.close()
        return self._local_renderer().render(surface)

    def _resting_surface(self, t_ns: int) -> Surface:
        return Surface(material=self.material)

    # -- faults ------------------------------------------------------------------------------
    def set_faults(self, **faults) -> None:
        for k in faults:
            if k not in _FAULT_KEYS:
                raise ValueError(f"fault {k!r}: must be one of {', '.join(_FAULT_KEYS)}")
        with self._lock:
            for k, v in faults.items():
                if k == "drop_indices":
                    self._faults["drop_indices"] |= {int(i) for i in v}
                else:
                    self._faults[k] = v

    def _take_fault(self, key: str, frame_index: int = -1) -> bool | float:
        with self._lock:
            f = self._faults
            if key == "drop_indices":
                if frame_index in f["drop_indices"]:
                    f["drop_indices"].discard(frame_index)
                    return True
                return False
            v = f.get(key)
            if not v:
                return False
            if key in ("stall_s", "disconnect"):
                f[key] = 0
                return v
            f[key] = int(v) - 1
            return True

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> dict:
        if self.render_process and self._render_process is None and self.render_error is None:
            try:
                self._render_process = RenderProcess(
                    self.shape, self.fov_mm, self.seed, self.material
                )
            except RenderError as e:
                self.stats["render_fallbacks"] += 1
                self.render_error = str(e)
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(2)
        s.settimeout(0.1)
        self._listener = s
        self.port = s.getsockname()[1]
        for target, name in ((self._accept_loop, "oct-mock-accept"), (self._send_loop, "oct-mock")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return {"tcp": f"{self.host}:{self.port}"}

    @property
    def url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
        self._threads.clear()
        rp, self._render_process = self._render_process, None
        if rp is not None:
            rp.close()
        for s in (self._listener, self._client):
            if s is not None:
                s.close()
        self._listener = self._client = None

    def __enter__(self) -> OCTMock:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def drop_client(self) -> None:
        """Close the current connection (the listener stays open for a reconnect)."""
        with self._lock:
            c, self._client = self._client, None
        if c is not None:
            self.stats["disconnects"] += 1
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    # -- threads -----------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                c, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            c.settimeout(2.0)
            with self._lock:
                old, self._client = self._client, c
            self.stats["connections"] += 1
            if old is not None:
                old.close()

    def _sleep_until(self, t_host_ns: int) -> bool:
        """Sleep until a host time; False when stopped meanwhile."""
        while True:
            left = t_host_ns - time.monotonic_ns()
            if left <= 0:
                return not self._stop.is_set()
            if self._stop.wait(min(left, 50_000_000) / 1e9):
                return False

    def _send_loop(self) -> None:
        clock = self.clock
        period_dev = 1e9 / self.rate_hz  # the device's own nominal period, device ns
        dev0 = clock.device_ns(time.monotonic_ns())

        def newest_acquired() -> int:
            return int((clock.device_ns(time.monotonic_ns()) - dev0) // period_dev) - 1

        k = 0
        last = None  # the previous frame's volume: what a freeze fault sends again
        burst_through = -1  # the frames a stall fault queued go out late, in a burst
        while not self._stop.is_set():
            oldest_held = newest_acquired() - BACKLOG_FRAMES + 1
            if k > burst_through and k < oldest_held:
                self.stats["overrun"] += oldest_held - k
                k = oldest_held
            dev_start = dev0 + int(round(k * period_dev))
            t_mid = clock.host_ns(dev_start + int(round(period_dev / 2)))
            t_end = clock.host_ns(dev_start + int(round(period_dev)))
            # the state at t_mid is asked for once it is history (the world never guesses the
            # future), and rendered while the rest of the window is acquired, so the send is
            # not held up by the rendering
            if not self._sleep_until(t_mid + STATE_SETTLED_NS):
                return
            surface = self.surface_provider(t_mid - self.latency_ns)
            # rendered and encoded (the payload CRC of ~1 MB takes a while) before the send is due
            volume = self._render(surface)
            if last is not None and self._take_fault("freeze"):
                volume = last  # the picture froze: the same payload under a fresh header
                self.stats["frozen"] += 1
            last = volume
            parts = encode_parts(k, dev_start, volume)
            self.stats["frames"] += 1
            due = t_end + clock.delay_ns()
            if not self._sleep_until(due):
                return
            stall = self._take_fault("stall_s")
            if stall:
                self.stats["stalls"] += 1
                if self._stop.wait(float(stall)):
                    return
                burst_through = newest_acquired()
            if time.monotonic_ns() - t_end > period_dev:
                self.stats["late"] += 1
            self._emit(k, t_mid, parts)
            k += 1

    def _emit(self, k: int, t_mid: int, parts: tuple) -> None:
        with self._lock:
            c = self._client
        if c is None:
            self.stats["no_client"] += 1
            return
        if self._take_fault("drop_next") or self._take_fault("drop_indices", k):
            self.stats["dropped"] += 1
            return
        head, payload, crc = parts
        if self._take_fault("corrupt_header"):
            head = bytearray(head)
            head[9] ^= 0xFF  # inside frame_index: only the header CRC can tell
            self.stats["corrupted_header"] += 1
        if self._take_fault("corrupt_payload"):
            payload = bytearray(payload)
            payload[len(payload) // 2] ^= 0x5A
            self.stats["corrupted_payload"] += 1
        if self._take_fault("disconnect"):
            try:
                c.sendall(head + bytes(payload[: len(payload) // 2]))
            except OSError:
                pass
            self.drop_client()
            return
        t_send = time.monotonic_ns()
        try:
            c.sendall(head)
            c.sendall(payload)
            c.sendall(crc)
        except OSError:
            self.stats["send_errors"] += 1
            with self._lock:
                if self._client is c:
                    self._client = None
            c.close()
            return
        self.stats["sent"] += 1
        if self.truth is not None:
            self.truth.oct_sent(t_send, k, t_mid)
