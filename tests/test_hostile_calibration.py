"""A calibration fetch from a box that is faulty, or not the box, is bounded in size and time.

Through real loopback servers: an HTTP server (http.server on 127.0.0.1) that declares a huge
document, streams one without end (close-delimited or chunked), or drips its answer a byte at a
time well within the read timeout; a TCP server that drips READCALINFO's 24 bytes. Each is
refused with one line naming the URL or box, what came and the limit, by the size limit or by the
deadline of the whole fetch, never held for as long as the server likes.
"""

from __future__ import annotations

import http.server
import socket
import threading
import tracemalloc

import pytest

from drivers.ftsensor import FTSensorError, codec
from drivers.ftsensor.calibration import MAX_CALIBRATION_DOCUMENT_BYTES, read_http, read_tcp
from mocks.netft import NetFTMock
from mocks.netft.services import netftapi2_xml

pytestmark = pytest.mark.timeout(60)


class HostileHTTP:
    """An HTTP server on 127.0.0.1 whose answer to any GET is behave(handler, self)."""

    def __init__(self, behave):
        self.stop = threading.Event()
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                try:
                    behave(self, outer)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client refused the rest: what these tests want
                self.close_connection = True

            def log_message(self, *args) -> None:
                pass

        self.srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.srv.daemon_threads = True
        self.port = self.srv.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/netftapi2.xml"
        self._thread = threading.Thread(target=self.srv.serve_forever, args=(0.05,), daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.stop.set()
        self.srv.shutdown()
        self.srv.server_close()


@pytest.fixture(name="http_box")
def http_box_fixture():
    """serve(behave) -> a started HostileHTTP; all closed after the test."""
    servers: list[HostileHTTP] = []

    def serve(behave) -> HostileHTTP:
        servers.append(HostileHTTP(behave))
        return servers[-1]

    yield serve
    for srv in servers:
        srv.close()


GOOD_XML = netftapi2_xml(NetFTMock()).encode()  # what the mock box serves: a real document


def _declared(length: int, body: bytes = b""):
    def behave(h, srv) -> None:
        h.send_response(200)
        h.send_header("Content-Length", str(length))
        h.end_headers()
        h.wfile.write(body)
        if len(body) < length:
            srv.stop.wait(30)  # the rest never comes: a client reading on waits here

    return behave


def _undeclared(body: bytes = b"", *, endless: bool = False, chunked: bool = False):
    """No Content-Length: the body ends when the connection does (or at a last chunk), or never."""
    block = b"<!--" + b"x" * ((1 << 16) - 7) + b"-->"

    def behave(h, srv) -> None:
        h.send_response(200)
        h.send_header(
            "Transfer-Encoding" if chunked else "Connection", "chunked" if chunked else "close"
        )
        h.end_headers()
        parts = iter(lambda: block, None) if endless else iter([body])
        for part in parts:
            if srv.stop.is_set():
                return
            h.wfile.write(b"%x\r\n%s\r\n" % (len(part), part) if chunked else part)
        if chunked:
            h.wfile.write(b"0\r\n\r\n")

    return behave


def _drip(answer: bytes, interval_s: float):
    def behave(h, srv) -> None:
        for byte in answer:
            if srv.stop.wait(interval_s):
                return
            h.wfile.write(bytes([byte]))

    return behave


def test_a_declared_512_mib_calibration_document_is_refused_before_its_body_is_read(http_box):
    srv = http_box(_declared(512 << 20))
    with pytest.raises(FTSensorError) as e:
        read_http("127.0.0.1", srv.port, deadline_s=30.0)
    assert str(e.value) == (
        f"calibration from {srv.url}: refused: Content-Length 536870912 bytes is over the "
        f"{MAX_CALIBRATION_DOCUMENT_BYTES} byte limit of the calibration document"
    )  # had the body been read, the client would still wait for it (the body never comes)
    assert MAX_CALIBRATION_DOCUMENT_BYTES == 1 << 20


@pytest.mark.parametrize("chunked", [False, True], ids=["close-delimited", "chunked"])
def test_an_endless_undeclared_calibration_body_is_refused_once_over_the_limit(http_box, chunked):
    srv = http_box(_undeclared(endless=True, chunked=chunked))
    tracemalloc.start()
    try:
        with pytest.raises(FTSensorError) as e:
            read_http("127.0.0.1", srv.port, deadline_s=30.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(e.value) == (
        f"calibration from {srv.url}: refused: more than {MAX_CALIBRATION_DOCUMENT_BYTES} bytes "
        f"of body arrived, over the {MAX_CALIBRATION_DOCUMENT_BYTES} byte limit of the "
        "calibration document"
    )
    assert peak < 8 << 20  # the body it held, never the stream


@pytest.mark.parametrize("how", ["declared", "close-delimited", "chunked"])
def test_a_calibration_document_of_exactly_the_limit_is_read_and_one_byte_more_is_not(
    http_box, how
):
    behave = (
        _declared(len(GOOD_XML), GOOD_XML)
        if how == "declared"
        else _undeclared(GOOD_XML, chunked=how == "chunked")
    )
    srv = http_box(behave)
    cal = read_http("127.0.0.1", srv.port, max_bytes=len(GOOD_XML))
    assert (cal.counts_per_force, cal.counts_per_torque, cal.source) == (1e6, 1e6, "http")
    with pytest.raises(FTSensorError, match=f"{len(GOOD_XML) - 1} byte limit"):
        read_http("127.0.0.1", srv.port, max_bytes=len(GOOD_XML) - 1)


def test_a_calibration_server_dripping_a_byte_at_a_time_is_refused_at_the_deadline(http_box):
    """Every byte comes well within the 2 s read timeout, so only a deadline across the whole
    fetch ends it (the full answer would take about 15 s)."""
    head = b"HTTP/1.1 200 OK\r\nContent-Length: %d\r\nConnection: close\r\n\r\n" % len(GOOD_XML)
    srv = http_box(_drip(head + GOOD_XML, 0.02))
    with pytest.raises(FTSensorError) as e:
        read_http("127.0.0.1", srv.port, timeout=2.0, deadline_s=0.3)
    text = str(e.value)
    assert text.startswith(
        f"calibration from {srv.url}: refused: no complete answer within the 0.3 s deadline of "
        "the fetch ("
    ), text
    received = int(text.rsplit("(", 1)[1].split()[0])
    assert 0 < received < len(head) + len(GOOD_XML)


def test_a_readcalinfo_answer_dripping_a_byte_at_a_time_is_refused_at_the_deadline():
    answer = codec.pack_calinfo(codec.CalInfo(2, 3, 1_000_000, 1_000_000, (1,) * 6))
    stop = threading.Event()
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]

    def drip() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.recv(codec.TCP_COMMAND_SIZE)
            for byte in answer:
                if stop.wait(0.05):
                    return
                try:
                    conn.sendall(bytes([byte]))
                except OSError:
                    return

    t = threading.Thread(target=drip, daemon=True)
    t.start()
    try:
        with pytest.raises(FTSensorError) as e:
            read_tcp("127.0.0.1", port, timeout=2.0, deadline_s=0.3)
    finally:
        stop.set()
        t.join(2.0)
        srv.close()
    text = str(e.value)
    assert text.startswith(
        f"calibration: READCALINFO from 127.0.0.1:{port}: refused: no complete answer within "
        "the 0.3 s deadline of the fetch ("
    ), text
    assert text.endswith(f" of {codec.CALINFO.size} bytes received)")
