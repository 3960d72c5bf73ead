"""The render process's child (mocks.oct.render_process starts it): renders on request into the
parent's shared memory; one JSON Surface per line in, "ok" (or why not) per line out."""

from __future__ import annotations

import json
import os
import signal
import sys
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from mocks.oct.render import Renderer, Surface


def _serve(shm_name: str, shape, fov_mm, seed: int, material: str) -> int:
    shm = shared_memory.SharedMemory(name=shm_name)
    # the parent owns the segment and unlinks it: this process's tracker must not as well
    resource_tracker.unregister(shm._name, "shared_memory")
    out = np.ndarray(shape, dtype=np.uint16, buffer=shm.buf)
    reply = os.fdopen(sys.stdout.fileno(), "w", buffering=1, closefd=False)
    try:
        renderer = Renderer(shape, fov_mm, seed)
        renderer.render(Surface(material=material))  # the material block, before the first frame
        reply.write("ready\n")
        for line in sys.stdin.buffer:
            try:
                fields = json.loads(line)
                fields[3] = tuple(fields[3])  # roi_offset_mm
                fields[6] = tuple(fields[6])  # tilt_deg
                out[...] = renderer.render(Surface(*fields))
            except Exception as e:  # the caller raises it, naming it
                reply.write(f"render failed: {type(e).__name__}: {e}\n")
                continue
            reply.write("ok\n")
    except BrokenPipeError:
        pass
    finally:
        del out
        shm.close()
    return 0


if __name__ == "__main__":
    # a Ctrl-C to the terminal's process group is the parent's to handle; this child ends when
    # its stdin closes (the parent closed it, or died)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    name, shape_s, fov_s, seed_s, material_s = sys.argv[1:6]
    sys.exit(
        _serve(
            name,
            tuple(int(x) for x in shape_s.split(",")),
            tuple(float(x) for x in fov_s.split(",")),
            int(seed_s),
            material_s,
        )
    )
