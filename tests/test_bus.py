"""The ZeroMQ bus: topic round trips, zero-copy volumes, gap counting, never blocking acquisition."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from rig import bus
from rig.bus import BusError, Publisher, Subscriber

_inproc = itertools.count()


@pytest.fixture
def tcp_pair():
    pub = Publisher("tcp://127.0.0.1:0", hwm=1000)
    sub = Subscriber(pub.endpoint, bus.TOPICS, hwm=1000)
    bus.connect(pub, sub)
    yield pub, sub
    sub.close()
    pub.close()


def test_publisher_binds_loopback_ephemeral_port_and_reports_it(tcp_pair):
    pub, _ = tcp_pair
    assert pub.endpoint.startswith("tcp://127.0.0.1:")
    assert int(pub.endpoint.rsplit(":", 1)[1]) > 0


def test_every_topic_round_trips_header_and_payload(tcp_pair):
    pub, sub = tcp_pair
    rng = np.random.default_rng(3)
    volume = rng.integers(0, 65535, size=(32, 32, 430), dtype=np.uint16)
    wrench = rng.normal(size=6)
    pose = np.array([0.1, -0.2, -12.0, 0.5, 0.0, -0.5])
    sent = [
        ("volume", bus.volume_header(frame_index=17, t_ns=123_456), volume),
        (
            "wrench",
            bus.wrench_header(t_ns=5, ft_sequence=99, status=0, tip=[0.3, 0.0, 0.4]),
            wrench,
        ),
        ("pose", bus.pose_header(t_ns=7), pose),
        ("event", bus.event_header("stop", "force_limit: 1.62 N > 1.5 N", t_ns=8), None),
        ("estimate", bus.estimate_header(0, 123_456, 17, 0, 0.81, 4_000_000, "resnet4d"), None),
    ]
    for topic, header, payload in sent:
        pub.publish(topic, header, payload)
    for topic, header, payload in sent:
        msg = sub.recv(2000)
        assert msg is not None, f"no {topic} message"
        assert msg.topic == topic
        for key, value in header.items():
            assert msg.header[key] == value, (topic, key)
        assert msg.header["seq"] == 0 and msg.header["src"] == pub.src
        assert msg.header["t_pub_ns"] >= header["t_ns"]
        if payload is None:
            assert msg.array is None
        else:
            assert msg.array.dtype == payload.dtype and msg.array.shape == payload.shape
            np.testing.assert_array_equal(msg.array, payload)
            assert not msg.array.flags.writeable
    wrench_msg_force = sent[1][1]["force_n"]
    assert wrench_msg_force == pytest.approx(0.5)
    assert sub.gaps == {} and sub.received == {t: 1 for t, _, _ in sent}


def test_volume_payload_is_handed_to_zeromq_without_a_copy_and_arrives_intact(tcp_pair):
    pub, sub = tcp_pair
    volume = np.arange(32 * 32 * 430, dtype=np.uint16).reshape(32, 32, 430)
    frames_seen = []
    real_send = pub._sock.send_multipart

    def spy(frames, **kw):
        frames_seen.append((frames, kw))
        return real_send(frames, **kw)

    pub._sock.send_multipart = spy
    pub.publish("volume", bus.volume_header(1, 10), volume)
    frames, kw = frames_seen[0]
    assert kw.get("copy") is False
    assert np.shares_memory(np.frombuffer(frames[2], dtype=np.uint16), volume)
    msg = sub.recv(2000)
    assert msg.header["dtype"] == "<u2" and msg.header["shape"] == [32, 32, 430]
    np.testing.assert_array_equal(msg.array, volume)


def test_gaps_are_counted_from_the_sequence_numbers():
    ep = f"inproc://bus-seq-{next(_inproc)}"
    with Publisher(ep) as pub, Subscriber(ep, ["pose"]) as sub:
        bus.connect(pub, sub)
        for seq in [0, 1, 2, 5, 6, 9]:
            pub.publish("pose", {"seq": seq, "t_ns": 1}, np.zeros(6))
        got = [sub.recv(1000).header["seq"] for _ in range(6)]
        assert got == [0, 1, 2, 5, 6, 9]
        assert sub.gaps == {"pose": 4}


def test_messages_dropped_at_the_high_water_mark_are_counted_as_gaps():
    ep = f"inproc://bus-drop-{next(_inproc)}"
    with Publisher(ep, hwm=10) as pub, Subscriber(ep, ["wrench"], hwm=10) as sub:
        bus.connect(pub, sub)
        n = 1000
        for i in range(n):  # the subscriber reads nothing meanwhile: ZeroMQ must drop
            pub.publish("wrench", bus.wrench_header(i, i, 0, [0, 0, 0]), np.zeros(6))
        got = sub.drain()
        # ZeroMQ reopens a full pipe only once the reader's progress has reached the writer
        # (asynchronously), so the next messages may be dropped too: publish until one arrives.
        seq, last = n, None
        while last is None and seq < n + 50:
            pub.publish("wrench", bus.wrench_header(seq, seq, 0, [0, 0, 0]), np.zeros(6))
            seq += 1
            last = sub.recv(200)
        assert last is not None and last.header["seq"] == seq - 1
        received = len(got) + 1
        assert received < n  # drops really happened
        assert sub.received["wrench"] == received
        assert received + sub.gaps["wrench"] == seq  # every message published is one or the other


def test_a_stuck_subscriber_costs_the_session_a_bounded_number_of_volumes():
    """With the default `[bus] hwm` the session's publisher holds at most that many volumes for
    a subscriber that stopped reading (each is the session's memory: 1000 were 880 MB); what
    the subscriber finds when it wakes is that, its own RCVHWM and the TCP buffers, no more."""
    from rig.config import load

    hwm = load().bus.hwm
    pub = Publisher.from_config({"endpoint": "tcp://127.0.0.1:0", "hwm": hwm})
    stuck = Subscriber(pub.endpoint, ["volume"], hwm=8)
    try:
        bus.connect(pub, stuck)
        volume = np.zeros((32, 32, 430), np.uint16)
        n = 400
        for i in range(n):
            pub.publish("volume", bus.volume_header(i, i), volume)
        time.sleep(0.5)
        held = 0
        while stuck.recv(200) is not None:
            held += 1
    finally:
        stuck.close()
        pub.close()
    tcp_buffered = 16  # loopback socket buffers (a few MB each way) hold ~10 volumes
    assert 0 < held <= hwm + 8 + tcp_buffered, held
    assert held + stuck.gaps.get("volume", 0) <= n


def test_a_subscriber_that_never_reads_does_not_block_the_publisher():
    pub = Publisher("tcp://127.0.0.1:0", hwm=4)
    stuck = Subscriber(pub.endpoint, ["volume", "wrench"], hwm=1)  # never read
    live = Subscriber(pub.endpoint, ["wrench"], hwm=100_000)
    try:
        bus.connect(pub, stuck, live)
        volume = np.zeros((32, 32, 430), np.uint16)
        n = 3000
        done = threading.Event()

        def produce():
            for i in range(n):
                if i % 10 == 0:
                    pub.publish("volume", bus.volume_header(i, i), volume)
                pub.publish("wrench", bus.wrench_header(i, i, 0, [0, 0, 1]), np.zeros(6))
            done.set()

        producer = threading.Thread(target=produce)
        producer.start()
        seqs = []
        while not (done.is_set() and not live.socket.poll(200)):
            msg = live.recv(50)
            if msg is not None:
                seqs.append(msg.header["seq"])
        producer.join(timeout=30)
        assert not producer.is_alive(), "publisher blocked on a subscriber that never reads"
        assert done.is_set()
        # the live subscriber accounts for every message: received or counted as a gap
        assert seqs == sorted(seqs)
        assert len(seqs) + live.gaps.get("wrench", 0) == seqs[-1] + 1 - seqs[0]
        assert pub.sent["wrench"] == n
    finally:
        stuck.close()
        live.close()
        pub.close()


def test_topic_filter_is_exact_not_a_prefix():
    ep = f"inproc://bus-prefix-{next(_inproc)}"
    with Publisher(ep) as pub, Subscriber(ep, ["pose"]) as sub:
        bus.connect(pub, sub)
        pub.publish("poses", {"t_ns": 1})
        pub.publish("pose", {"t_ns": 2}, np.zeros(6))
        msg = sub.recv(1000)
        assert msg.topic == "pose" and msg.header["t_ns"] == 2
        assert sub.recv(50) is None


def test_conflating_subscriber_returns_only_the_newest_message():
    ep = f"inproc://bus-conflate-{next(_inproc)}"
    with Publisher(ep) as pub, Subscriber(ep, ["estimate"], conflate=True) as sub:
        bus.connect(pub, sub)
        for i in range(5):
            pub.publish("estimate", bus.estimate_header(i, i, i, 0, 0.1 * i, 0, "m"))
        msg = sub.recv(1000)
        assert msg.header["seq"] == 4 and sub.conflated == 4 and sub.gaps == {}


def test_a_payload_that_disagrees_with_its_header_is_counted_as_malformed():
    ep = f"inproc://bus-bad-{next(_inproc)}"
    with Publisher(ep) as pub, Subscriber(ep, ["pose"]) as sub:
        bus.connect(pub, sub)
        pub._sock.send_multipart(
            [b"pose", b'{"seq":0,"t_ns":1,"dtype":"<f8","shape":[6]}', b"\0" * 8]
        )
        pub.publish("pose", {"t_ns": 1}, np.ones(6))
        msg = sub.recv(1000)
        assert msg.header["t_ns"] == 1
        assert sub.malformed == 1
        assert "needs 48" in sub.last_error and sub.rejects == {"payload_size": 1}


def test_helpers_refuse_bad_values_naming_the_field():
    with pytest.raises(BusError, match="tip"):
        bus.wrench_header(1, 1, 0, [1.0, 2.0])
    with pytest.raises(BusError, match="endpoint"):
        Publisher("127.0.0.1:5555")
    with pytest.raises(BusError, match="hwm"):
        Publisher("inproc://x", hwm=0)


def test_numpy_scalars_in_headers_are_sent_as_json_numbers():
    ep = f"inproc://bus-np-{next(_inproc)}"
    with Publisher(ep) as pub, Subscriber(ep, ["volume"]) as sub:
        bus.connect(pub, sub)
        pub.publish(
            "volume", {"frame_index": np.int64(5), "t_ns": np.int64(9)}, np.zeros(3, np.uint16)
        )
        assert sub.recv(1000).header["frame_index"] == 5


def test_a_volume_needs_exactly_its_three_parts():
    """[topic, header, payload]: a 5-part (or 2-part) message is no volume, however good its
    first three parts are."""
    ep = f"inproc://bus-parts-{next(_inproc)}"
    with Publisher(ep) as pub, Subscriber(ep, ["volume", "event"]) as sub:
        bus.connect(pub, sub)
        head = b'{"t_ns":1,"frame_index":3,"dtype":"<u2","shape":[2]}'
        pub._sock.send_multipart([b"volume", head, b"\0" * 4, b"extra", b"parts"])
        assert sub.recv(500) is None
        assert sub.rejects == {"parts": 1} and "5 parts, must be 3" in sub.last_error
        pub._sock.send_multipart([b"volume", b'{"t_ns":1,"frame_index":3}'])
        pub._sock.send_multipart([b"event", b'{"t_ns":1,"kind":"stop","detail":""}', b"x"])
        pub.publish("volume", bus.volume_header(4, 2), np.zeros(2, np.uint16))
        msg = sub.recv(1000)
        assert msg.header["frame_index"] == 4 and sub.recv(50) is None
        assert sub.rejects == {"parts": 3} and sub.received == {"volume": 1}
