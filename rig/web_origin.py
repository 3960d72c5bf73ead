"""Whose request a local web endpoint answers: its own Host, and its own page's Origin.

A page on another site can make the operator's browser send requests to 127.0.0.1; a DNS name
rebound to 127.0.0.1 can carry them past a same-origin check. So the display answers only a
`Host` that names its own address and port, and (when a browser sends one) an `Origin` that is
its own page; everything else is refused and counted by its caller.
"""

from __future__ import annotations


def allowed_hosts(bind_host: str, port: int) -> frozenset[str]:
    """The Host header values of this display (lower case): its names with the port."""
    names = {bind_host, "127.0.0.1", "localhost", "::1"}
    out = set()
    for name in names:
        h = f"[{name}]" if ":" in name else name
        out.add(f"{h}:{port}".lower())
        if port == 80:  # a browser leaves out the default port
            out.add(h.lower())
    return frozenset(out)


def refusal(headers, hosts: frozenset[str]) -> str | None:
    """Why a request with these headers is refused (None: it is this display's own)."""
    host = headers.get_all("Host")
    if len(host) != 1 or host[0].strip().lower() not in hosts:
        return f"Host {', '.join(host) or '(none)'} is not this display"
    origin = headers.get_all("Origin")
    if len(origin) > 1:
        return "more than one Origin"
    if origin:
        o = origin[0].strip().lower()
        if not (o.startswith("http://") and o[len("http://") :] in hosts):
            return f"Origin {origin[0]} is not this display"
    return None
