"""Hostile messages on the ZeroMQ bus: wrong part counts, broken or lying headers, payloads whose
length matches but whose shape does not, oversized parts, a million parts, random bytes. Each is
rejected and counted by reason, never raised; the subscriber (and `rig serve` behind it) goes on
with the next good message, within bounded time and memory."""

from __future__ import annotations

import ast
import itertools
import json
import math
import re
import signal
import subprocess
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig import bus
from rig.bus import MalformedMessage, Publisher, Subscriber, decode_message

pytestmark = pytest.mark.timeout(180)

RIG = (32, 32, 430)
VOL_BYTES = 32 * 32 * 430 * 2
_inproc = itertools.count()


def H(**fields) -> bytes:
    return json.dumps(fields).encode()


def good_header(i: int = 0, shape=RIG, dtype="<u2", **extra) -> dict:
    return {"t_ns": 1000 + i, "frame_index": i, "seq": i, "dtype": dtype, "shape": list(shape),
            **extra}  # fmt: skip


def vol_bytes(shape=RIG, itemsize=2) -> bytes:
    return bytes(math.prod(shape) * itemsize)


# (name, parts, reason): each must be rejected with that reason by a volume subscriber that
# expects the configured (32, 32, 430) uint16
HOSTILE = [
    ("five parts", lambda: [b"volume", H(**good_header()), vol_bytes(), b"x", b"y"], "parts"),
    ("four parts", lambda: [b"volume", H(**good_header()), vol_bytes(), b""], "parts"),
    ("no payload", lambda: [b"volume", H(t_ns=1, frame_index=0)], "parts"),
    ("topic only", lambda: [b"volume"], "parts"),
    (
        "no frame_index",
        lambda: [b"volume", H(t_ns=1, dtype="<u2", shape=list(RIG)), vol_bytes()],
        "field",
    ),
    (
        "frame_index text",
        lambda: [b"volume", H(**good_header(frame_index="7")), vol_bytes()],
        "field",
    ),
    (
        "frame_index < 0",
        lambda: [b"volume", H(**good_header(frame_index=-1)), vol_bytes()],
        "field",
    ),
    (
        "frame_index 2**64",
        lambda: [b"volume", H(**good_header(frame_index=2**64)), vol_bytes()],
        "field",
    ),
    (
        "frame_index true",
        lambda: [b"volume", H(**good_header(frame_index=True)), vol_bytes()],
        "field",
    ),
    (
        "no t_ns",
        lambda: [b"volume", H(frame_index=1, dtype="<u2", shape=list(RIG)), vol_bytes()],
        "field",
    ),
    (
        "transposed [430, 32, 32]",
        lambda: [b"volume", H(**good_header(shape=(430, 32, 32))), vol_bytes()],
        "shape",
    ),
    ("[2, 2]", lambda: [b"volume", H(**good_header(shape=(2, 2))), vol_bytes((2, 2))], "shape"),
    (
        "half depth [32, 32, 215]",
        lambda: [b"volume", H(**good_header(shape=(32, 32, 215))), vol_bytes((32, 32, 215))],
        "shape",
    ),
    (
        "negative sizes",
        lambda: [b"volume", H(**good_header(shape=(-32, -32, 430))), vol_bytes()],
        "shape",
    ),
    (
        "nine dimensions",
        lambda: [b"volume", H(**good_header(shape=[1] * 9)), vol_bytes((1,))],
        "shape",
    ),
    ("shape text", lambda: [b"volume", H(**good_header(shape="32x32x430")), vol_bytes()], "shape"),
    ("big-endian", lambda: [b"volume", H(**good_header(dtype=">u2")), vol_bytes()], "dtype"),
    (
        "float32 same bytes",
        lambda: [b"volume", H(**good_header(shape=(32, 32, 215), dtype="<f4")), vol_bytes()],
        "shape",
    ),
    (
        "object dtype",
        lambda: [b"volume", H(**good_header(dtype="|O")), bytes(64)],
        "dtype",
    ),
    (
        "structured dtype",
        lambda: [b"volume", H(**good_header(dtype="u1,u1")), vol_bytes()],
        "dtype",
    ),
    (
        "no dtype",
        lambda: [b"volume", H(t_ns=1, frame_index=1, shape=list(RIG)), vol_bytes()],
        "dtype",
    ),
    ("short payload", lambda: [b"volume", H(**good_header()), vol_bytes()[:-2]], "payload_size"),
    ("header not JSON", lambda: [b"volume", b"\xff\xfe{", vol_bytes()], "header"),
    ("header a list", lambda: [b"volume", b"[1, 2]", vol_bytes()], "header"),
    (
        "header NaN",
        lambda: [
            b"volume",
            H(**good_header()).replace(b'"t_ns": 1000', b'"t_ns": NaN'),
            vol_bytes(),
        ],
        "header",
    ),
    ("header 1e999", lambda: [b"volume", b'{"t_ns": 1e999}', vol_bytes()], "header"),
    ("header nested", lambda: [b"volume", b"[" * 30_000 + b"]" * 30_000, vol_bytes()], "header"),
    (
        "header 100 kB",
        lambda: [b"volume", b'{"x": "' + b"a" * 100_000 + b'"}', vol_bytes()],
        "header",
    ),
]


@pytest.mark.parametrize(("name", "make", "reason"), HOSTILE, ids=[h[0] for h in HOSTILE])
def test_the_decoder_rejects_each_hostile_volume_message_with_its_reason(name, make, reason):
    parts = make()
    t0 = time.monotonic()
    with pytest.raises(MalformedMessage) as e:
        decode_message(parts, expect={"volume": (RIG, "<u2")})
    assert time.monotonic() - t0 < 0.5
    assert e.value.reason == reason, str(e.value)
    assert "\n" not in str(e.value) and len(str(e.value)) < 300


def test_the_decoder_reads_good_messages_without_copying_the_payload():
    payload = np.arange(math.prod(RIG), dtype=np.uint16).tobytes()
    msg = decode_message([b"volume", H(**good_header(5)), payload], expect={"volume": (RIG, "u2")})
    assert msg.header["frame_index"] == 5 and msg.array.shape == RIG
    assert np.shares_memory(msg.array, np.frombuffer(payload, np.uint8))
    assert not msg.array.flags.writeable
    est = decode_message([b"estimate", H(t_ns=1, frame_index=2, horizon=0, force=0.5, seq=0)])
    assert est.header["force"] == 0.5 and est.array is None
    for bad in (H(t_ns=1, frame_index=2, horizon=0, force="0.5"), H(t_ns=1, frame_index=2,
                horizon=-1, force=0.5), b'{"t_ns": 1, "frame_index": 2, "horizon": 0, '
                b'"force": Infinity}'):  # fmt: skip
        with pytest.raises(MalformedMessage):
            decode_message([b"estimate", bad])
    with pytest.raises(MalformedMessage, match="3 parts, must be 2"):
        decode_message([b"estimate", H(t_ns=1, frame_index=2, horizon=0, force=0.5), b"x"])


@pytest.fixture
def pair():
    """A publisher and a volume subscriber pinned to the rig's volume, on loopback TCP; the
    publisher's queue is deep enough for the tests' bursts (a session publishes at 60 Hz, these
    ~60 volumes at once), so what they count is the subscriber's checks, not high-water drops."""
    pub = Publisher("tcp://127.0.0.1:0", hwm=1000)
    sub = Subscriber(pub.endpoint, ["volume"], expect={"volume": (RIG, "<u2")},
                     max_msg_bytes=VOL_BYTES + 65536)  # fmt: skip
    bus.connect(pub, sub)
    yield pub, sub
    sub.close()
    pub.close()


def test_hostile_messages_interleaved_with_good_ones_are_each_counted_and_skipped(pair):
    pub, sub = pair
    good = np.zeros(RIG, np.uint16)
    expected: dict[str, int] = {}
    for i, (_, make, reason) in enumerate(HOSTILE):
        pub.publish("volume", bus.volume_header(i, 10 + i), good)
        pub._sock.send_multipart(make())
        expected[reason] = expected.get(reason, 0) + 1
    pub.publish("volume", bus.volume_header(len(HOSTILE), 99), good)
    got = []
    deadline = time.monotonic() + 10
    while len(got) < len(HOSTILE) + 1 and time.monotonic() < deadline:
        m = sub.recv(100)
        if m is not None:
            got.append(m.header["frame_index"])
    assert got == list(range(len(HOSTILE) + 1))  # every good one, in order
    assert sub.rejects == expected and sub.malformed == len(HOSTILE)
    assert sub.gaps == {}  # the hostile ones never touched the publisher's sequence
    assert sub.recv(50) is None  # nothing left over, nothing half-read


def test_a_message_of_a_million_parts_costs_no_memory_and_no_time(pair):
    pub, sub = pair
    tracemalloc.start()
    try:
        pub._sock.send_multipart([b"volume", *itertools.repeat(b"", 1_000_000)])
        pub.publish("volume", bus.volume_header(1, 1), np.zeros(RIG, np.uint16))
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        t0 = time.monotonic()
        m = sub.recv(20_000)
        elapsed = time.monotonic() - t0
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert m is not None and m.header["frame_index"] == 1
    assert sub.rejects == {"parts": 1}
    assert peak < 1 << 20, peak  # the parts are read and dropped, not kept
    assert elapsed < 15


def test_an_oversized_part_is_dropped_by_zeromq_and_the_subscriber_reconnects(pair):
    pub, sub = pair
    pub.publish("volume", bus.volume_header(0, 1), np.zeros(64 << 20, np.uint8))  # 64 MiB
    deadline = time.monotonic() + 10
    m, i = None, 1
    while m is None and time.monotonic() < deadline:
        pub.publish("volume", bus.volume_header(i, 1), np.zeros(RIG, np.uint16))
        i += 1
        m = sub.recv(50)
    assert m is not None, sub.counters()
    assert m.header["frame_index"] >= 1 and sub.reconnects == 1
    assert "over max_msg_bytes" in sub.last_error


def test_a_flood_of_rejected_messages_cannot_hold_recv_past_its_deadline(pair):
    pub, sub = pair
    stop = threading.Event()

    def flood():
        while not stop.is_set():
            pub._sock.send_multipart([b"volume", b"junk"])

    t = threading.Thread(target=flood)
    t.start()
    try:
        time.sleep(0.2)
        for timeout_ms in (0, 50):
            t0 = time.monotonic()
            assert sub.recv(timeout_ms) is None
            assert time.monotonic() - t0 < timeout_ms / 1000 + 0.5
    finally:
        stop.set()
        t.join()
    assert sub.rejects["parts"] > 0


# -- random multipart messages (hypothesis) ---------------------------------------------------

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
_headers = st.one_of(
    st.binary(max_size=64),
    _json_values.map(lambda v: json.dumps(v).encode()),
    st.fixed_dictionaries(
        {},
        optional={
            "t_ns": _json_values | st.integers(),
            "frame_index": _json_values | st.integers(-2, 2**64),
            "seq": st.integers(-1, 10),
            "dtype": st.sampled_from(
                [
                    "<u2",
                    ">u2",
                    "u1",
                    "<f8",
                    "|O",
                    "V8",
                    "S4",
                    "u2,u2",
                    "?",
                    "(2,)u2",
                    "M8[ns]",
                    "c16",
                    "",
                    "xx",
                ]
            )
            | st.text(max_size=6),
            "shape": st.lists(st.integers(-3, 2**33), max_size=10) | _json_values,
            "force": _json_values,
            "horizon": _json_values,
            "kind": _json_values,
            "force_n": _json_values,
        },  # fmt: skip
    ).map(lambda d: json.dumps(d).encode()),
)
_messages = st.builds(
    lambda topic, header, rest: [topic, header, *rest],
    st.sampled_from([b"volume", b"wrench", b"pose", b"event", b"estimate", b"other", b""]),
    _headers,
    st.lists(st.binary(max_size=256), max_size=4),
) | st.lists(st.binary(max_size=64), min_size=1, max_size=6)


@settings(max_examples=400, deadline=500, suppress_health_check=[HealthCheck.too_slow])
@given(parts=_messages, pinned=st.booleans())
def test_random_multipart_messages_are_decoded_or_rejected_never_raised(parts, pinned):
    expect = {"volume": ((2, 3), "<u2")} if pinned else None
    try:
        msg = decode_message(parts, expect=expect)
    except MalformedMessage as e:
        assert e.reason in bus.REJECT_REASONS
        return
    assert isinstance(msg.header, dict) and len(parts) in bus.PARTS.get(msg.topic, (2, 3))
    if msg.array is not None:
        assert msg.array.nbytes == len(parts[2]) and not msg.array.flags.writeable
        assert msg.array.dtype.kind in "biuf"
        if pinned and msg.topic == "volume":
            assert msg.array.shape == (2, 3) and msg.array.dtype == np.dtype("<u2")
    if msg.topic == "volume":
        assert isinstance(msg.header["frame_index"], int) and msg.header["frame_index"] >= 0


# -- the estimate service behind it ---------------------------------------------------------


def small_checkpoint(path):
    """A random-init resnet2d-s (single depth maps, p = 1: the cheapest estimate)."""
    from inference import checkpoint, models
    from inference.data import Preprocessing
    from inference.train import TrainConfig, build_checkpoint

    model = models.build("resnet2d-s", history=1)
    cfg = TrainConfig(data=["d"], model="resnet2d-s", out=str(path), p=1)
    ckpt = build_checkpoint(cfg, model.state_dict(), "depth1", Preprocessing(), [], [], {})
    return checkpoint.save(ckpt, path)


def rig_volume(i: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 65535, RIG, dtype=np.uint16)


SERVE_HOSTILE = [h for h in HOSTILE if h[0] in (
    "no frame_index", "transposed [430, 32, 32]", "[2, 2]", "five parts", "half depth [32, 32, 215]",
    "big-endian", "short payload", "header not JSON", "frame_index text", "header NaN")]  # fmt: skip


def test_the_estimate_service_keeps_estimating_through_hostile_volumes(tmp_path):
    from inference.runtime import StreamingEstimator
    from rig.serve import EstimateService

    est = StreamingEstimator.from_checkpoint(small_checkpoint(tmp_path / "c.pt"), bf16=False)
    lines: list[str] = []
    pub = Publisher("tcp://127.0.0.1:0")
    svc = EstimateService(est, pub.endpoint, "tcp://127.0.0.1:0", status_interval_s=0.3,
                          log=lines.append, volume_shape=RIG)  # fmt: skip
    est_sub = Subscriber(svc.pub.endpoint, ["estimate"])
    try:
        bus.connect(pub, svc.sub)
        bus.connect(svc.pub, est_sub)
        svc.start()
        t_start = time.monotonic()
        n = 3 * len(SERVE_HOSTILE)
        expected: dict[str, int] = {}
        estimates = []
        for i in range(n):
            pub.publish("volume", bus.volume_header(i, time.monotonic_ns()), rig_volume(i))
            _, make, reason = SERVE_HOSTILE[i % len(SERVE_HOSTILE)]
            pub._sock.send_multipart(make())
            expected[reason] = expected.get(reason, 0) + 1
            time.sleep(0.03)
            while (m := est_sub.recv(0)) is not None:
                estimates.append(m.header)
        deadline = time.monotonic() + 10
        while svc.volumes + svc.sub.gaps.get("volume", 0) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        while (m := est_sub.recv(300)) is not None:
            estimates.append(m.header)

        def told() -> list[int]:
            return [int(m.group(1)) for ln in list(lines)
                    if (m := re.match(r"serve: rejected (\d+)", ln))]  # fmt: skip

        deadline = time.monotonic() + 3
        while sum(told()) < n and time.monotonic() < deadline:  # the log catches up within 1 s
            time.sleep(0.05)
        time.sleep(0.4)  # and one more status line
        elapsed = time.monotonic() - t_start
        alive = svc._thread is not None and svc._thread.is_alive()
    finally:
        svc.close()
        est_sub.close()
        pub.close()
    assert alive and svc.error is None
    assert svc.rejects == expected  # each hostile message counted once, by its reason
    stats = svc.stats()
    assert stats["rejected"] == expected and svc.rejected == n
    # every good volume was estimated or counted (p = 1: no warm-up beyond the first)
    gaps = svc.sub.gaps.get("volume", 0)
    assert svc.warmup + svc.seq + svc.skipped + gaps == n
    assert estimates and estimates[-1]["frame_index"] == n - 1
    assert len(estimates) >= n // 2, (len(estimates), stats)
    assert all(math.isfinite(e["force"]) for e in estimates)
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(expected.items()))
    status = [ln for ln in lines if ln.startswith("serve [")]
    assert status and f"rejected {n} ({reasons})," in status[-1], status[-1]
    assert sum(told()) == n  # the log lines tell every reject ...
    assert 1 <= len(told()) <= elapsed + 2  # ... at most one line a second, not one per message


def test_rig_serve_survives_hostile_volumes_and_reports_the_rejects(tmp_path):
    """`rig serve` as the session runs it: a child process with a small checkpoint."""
    ckpt = small_checkpoint(tmp_path / "c.pt")
    pub = Publisher("tcp://127.0.0.1:0")
    cmd = [sys.executable, "-m", "rig.cli", "serve", "--checkpoint", str(ckpt), "--bus-in",
           pub.endpoint, "--bus-out", "tcp://127.0.0.1:0", "--status-interval", "0.5"]  # fmt: skip
    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)  # fmt: skip
    lines: list[str] = []
    started = threading.Event()

    def read():
        for line in p.stderr:
            lines.append(line.rstrip())
            if "estimates on" in line:
                started.set()

    reader = threading.Thread(target=read)
    reader.start()
    est_sub = None
    try:
        assert started.wait(60), lines
        endpoint = re.search(r"estimates on (\S+)\s*$", lines[-1]).group(1)
        est_sub = Subscriber(endpoint, ["estimate"])
        first, i = None, 0
        deadline = time.monotonic() + 30
        while first is None and time.monotonic() < deadline:  # until both ends are connected
            pub.publish("volume", bus.volume_header(i, time.monotonic_ns()), rig_volume(i))
            i += 1
            first = est_sub.recv(50)
        assert first is not None, lines
        estimates = []
        for k, (_, make, _reason) in enumerate(SERVE_HOSTILE * 2):
            pub._sock.send_multipart(make())
            pub.publish("volume", bus.volume_header(i + k, time.monotonic_ns()), rig_volume(k))
            time.sleep(0.03)
            estimates += [m.header["frame_index"] for m in est_sub.drain()]
        last = i + 2 * len(SERVE_HOSTILE) - 1
        deadline = time.monotonic() + 10
        while (not estimates or estimates[-1] != last) and time.monotonic() < deadline:
            m = est_sub.recv(100)
            if m is not None:
                estimates.append(m.header["frame_index"])
        time.sleep(0.6)  # a status line after the rejects
        assert p.poll() is None, lines  # still serving
        assert estimates and estimates[-1] == last
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        rc = p.wait(30)
        reader.join(10)
        if est_sub is not None:
            est_sub.close()
        pub.close()
    assert rc == 130, lines  # stopped by its SIGINT, as a Ctrl-C
    status = [ln for ln in lines if ln.startswith("serve [")]
    assert any("rejected 20 (" in ln for ln in status), status
    stats = [ln for ln in lines if ln.startswith("rig serve: {")]
    final = ast.literal_eval(stats[-1].removeprefix("rig serve: "))
    want: dict[str, int] = {}
    for _, _, reason in SERVE_HOSTILE * 2:
        want[reason] = want.get(reason, 0) + 1
    assert final["rejected"] == want, final
