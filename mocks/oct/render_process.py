"""RenderProcess: the OCT mock's renderer in a process of its own (the same face as Renderer).

Why: the mock rig is one Python process, and its Net F/T thread (the world's 1 kHz integration,
the 500 Hz readings) holds the GIL about a third of the time. A volume is some twenty numpy
passes, and the render thread waits for the GIL again after each of them, so on a loaded host
a 6 ms render took a whole frame period or more and every frame went out late. In a process of
its own the render needs none of the rig's GIL: the send thread waits on a pipe (no GIL held)
and copies the volume out of shared memory.

    RenderProcess(shape, fov_mm, seed, material)  .render(surface) -> uint16 volume;  .close()

The child is `python -m mocks.oct.render_worker SHM SHAPE FOV SEED MATERIAL` (a plain
subprocess, so nothing of the parent's main module is re-imported), one JSON line per request on
its stdin, one line per answer on its stdout. It builds the same Renderer(shape, fov_mm, seed),
so its volumes are the ones an in-thread Renderer gives, frame for frame. A child that dies,
fails or does not answer raises RenderError from render(); OCTMock then renders in its own
thread from there on (stat `render_fallbacks`).
"""

from __future__ import annotations

import json
import select
import subprocess
import sys
import tempfile
from multiprocessing import shared_memory

import numpy as np

from mocks.oct.render import Surface

START_TIMEOUT_S = 60.0  # a cold start imports numpy and scipy and builds the material block
RENDER_TIMEOUT_S = 5.0


class RenderError(RuntimeError):
    pass


class RenderProcess:
    """Renders in a child process; one request at a time (the OCT mock's send loop)."""

    def __init__(
        self,
        shape: tuple[int, int, int],
        fov_mm: tuple[float, float, float],
        seed: int,
        material: str = "phantom",
    ):
        self.shape = tuple(int(n) for n in shape)
        self._proc: subprocess.Popen | None = None
        self._shm: shared_memory.SharedMemory | None = None
        size = int(np.prod(self.shape)) * 2
        try:  # read when the child dies: a file, so the child can never fill a pipe
            self._stderr = tempfile.TemporaryFile()
            self._shm = shared_memory.SharedMemory(create=True, size=size)
        except OSError as e:  # a full /tmp or /dev/shm: the caller renders in its own thread
            self.close()
            raise RenderError(f"render process: no room for its {size} byte buffer ({e})") from None
        self._view = np.ndarray(self.shape, dtype=np.uint16, buffer=self._shm.buf)
        args = [
            self._shm.name,
            ",".join(map(str, self.shape)),
            ",".join(repr(float(f)) for f in fov_mm),
            str(int(seed)),
            material,
        ]
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "mocks.oct.render_worker", *args],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
                bufsize=0,
            )
            self._expect("ready", START_TIMEOUT_S, "start")
        except OSError as e:
            self.close()
            raise RenderError(f"render process: cannot start ({e})") from None
        except BaseException:
            self.close()
            raise

    def _expect(self, want: str, timeout_s: float, what: str) -> None:
        out = self._proc.stdout
        ready, _, _ = select.select([out], [], [], timeout_s)
        if not ready:
            raise RenderError(f"render process: no answer to {what} within {timeout_s:g} s")
        line = out.readline().decode("utf-8", "replace").strip()
        if line == want:
            return
        if not line:
            self._stderr.seek(0)
            err = self._stderr.read().decode("utf-8", "replace").strip().splitlines()
            tail = err[-1] if err else f"exit code {self._proc.poll()}"
            raise RenderError(f"render process died during {what}: {tail}")
        raise RenderError(f"render process: {line}")

    def render(self, surface: Surface) -> np.ndarray:
        try:
            self._proc.stdin.write((json.dumps(list(surface)) + "\n").encode())
        except (OSError, ValueError) as e:
            raise RenderError(f"render process is gone ({e!r})") from None
        self._expect("ok", RENDER_TIMEOUT_S, "a render")
        return self._view.copy()

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                proc.stdin.close()  # EOF: the child returns
            except OSError:
                pass
            try:
                proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=2)
            proc.stdout.close()
        stderr = getattr(self, "_stderr", None)
        if stderr is not None:
            stderr.close()
        shm, self._shm = self._shm, None
        if shm is not None:
            self._view = None
            shm.close()
            shm.unlink()
