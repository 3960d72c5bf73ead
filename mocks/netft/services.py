"""The mock Net F/T's configuration services: TCP port 49151 (READCALINFO, READFT) and the HTTP
pages a real box serves its calibration and settings on (/netftapi2.xml, /netftcalapi.xml). They
answer from the mock's state (mocks.netft.server.NetFTMock), including `served_calibration`, so
a broken calibration reaches the driver through the real wire."""

from __future__ import annotations

import http.server
import socketserver
from typing import Any

from drivers.ftsensor import codec

NetFTMock = Any  # mocks.netft.server.NetFTMock, which serves these (named, not imported: no cycle)


def netftapi2_xml(mock: NetFTMock) -> str:
    mr = ";".join(f"{r:g}" for r in mock._range)
    served = mock.served_calibration
    cpf = served.get("cfgcpf", f"{mock.cpf:.0f}")
    cpt = served.get("cfgcpt", f"{mock.cpt:.0f}")
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n<netft>'
        "<setcfgsel>0</setcfgsel>"
        f"<cfgcpf>{cpf}</cfgcpf><cfgcpt>{cpt}</cfgcpt>"
        "<cfgfu>2</cfgfu><cfgtu>3</cfgtu><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu>"
        f"<cfgmr>{mr}</cfgmr>"
        f"<comrdte>1</comrdte><comrdtrate>{mock.rate_hz:g}</comrdtrate>"
        f"<comrdtbsiz>{mock.buffer_size}</comrdtbsiz><comrdtmsyn>0</comrdtmsyn>"
        f"<runrate>{mock.rate_hz:g}</runrate><runstat>0</runstat>"
        "<setuserfilter>0</setuserfilter><setmce>0</setmce>"
        "</netft>\n"
    )


def netftcalapi_xml(mock: NetFTMock) -> str:
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n<netftCalibration>'
        "<calsn>FT-MOCK-0001</calsn><calpn>SI-36-0.5</calpn>"
        f"<calcpf>{mock.cpf:.0f}</calcpf><calcpt>{mock.cpt:.0f}</calcpt>"
        "<calfu>2</calfu><caltu>3</caltu>"
        "</netftCalibration>\n"
    )


class TCPServer(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False


class TCPHandler(socketserver.BaseRequestHandler):
    """TCP 49151: 20-byte commands; READCALINFO and READFT are answered."""

    def handle(self) -> None:
        mock: NetFTMock = self.server.mock
        sock = self.request
        sock.settimeout(5.0)
        buf = b""
        while not mock._closing.is_set():
            try:
                chunk = sock.recv(64)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while len(buf) >= codec.TCP_COMMAND_SIZE:
                cmd, buf = buf[: codec.TCP_COMMAND_SIZE], buf[codec.TCP_COMMAND_SIZE :]
                mock.stats["tcp_requests"] += 1
                code = cmd[0]
                if code == codec.TCP_READCALINFO:
                    sock.sendall(codec.pack_calinfo(mock.calinfo()))
                elif code == codec.TCP_READFT:
                    sys_cmd = int.from_bytes(cmd[18:20], "big")
                    if sys_cmd & 1:
                        mock.bias_now()
                    if sys_cmd & 2:
                        mock.clear_latch()
                    _, status, counts, _ = mock.reading(mock.current_k())
                    c16 = [
                        max(-32768, min(32767, round(c / s)))
                        for c, s in zip(counts, mock.scale_factors, strict=True)
                    ]
                    sock.sendall(codec.READFT_ANSWER.pack(codec.HEADER, status >> 16, *c16))
                else:
                    mock.stats["malformed_requests"] += 1


class HTTPServer(http.server.ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False


class HTTPHandler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        mock: NetFTMock = self.server.mock
        mock.stats["http_requests"] += 1
        path = self.path.split("?", 1)[0]
        if path == "/netftapi2.xml":
            body = netftapi2_xml(mock).encode()
        elif path == "/netftcalapi.xml":
            body = netftcalapi_xml(mock).encode()
        else:
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Type", "text/xml")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args) -> None:
        pass
