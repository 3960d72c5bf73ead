"""A client for an OCT mock that reads and discards what it sends (so the mock's sends never
block), for tests that look at the mock's side: its stats and its truth."""

from __future__ import annotations

import contextlib
import socket
import threading


@contextlib.contextmanager
def draining_client(port: int, host: str = "127.0.0.1"):
    c = socket.create_connection((host, port), timeout=2)
    c.settimeout(0.2)
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            try:
                if not c.recv(1 << 16):
                    return
            except TimeoutError:
                continue
            except OSError:
                return

    th = threading.Thread(target=drain, name="oct-test-drain", daemon=True)
    th.start()
    try:
        yield c
    finally:
        stop.set()
        th.join(timeout=2)
        c.close()
