"""The Net F/T's basic CAN protocol on a python-can bus (the virtual bus in tests).

A request on ID = base (DLC 1) is answered at once from the mock's current internal sample:
0x01 long data (base+1..+4, `<ii`), 0x02 short data (base+5..+6, `<hhhh`, counts divided by the
16-bit scale factors, status upper half, 16-bit sample number); 0x04 biases, 0x08 clears the latch.
"""

from __future__ import annotations

import threading

import can

from drivers.ftsensor import codec


class CanResponder:
    def __init__(self, bus: can.BusABC, mock, base_id: int = 1):
        self.bus = bus
        self.mock = mock
        self.base_id = int(base_id)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="netft-mock-can", daemon=True)
        self.stats = {"requests": 0, "ignored": 0, "malformed": 0}

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _run(self) -> None:
        while not self._closing.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                continue
            if msg is None:
                continue
            if msg.is_extended_id or msg.arbitration_id != self.base_id:
                self.stats["ignored"] += 1
                continue
            if msg.dlc < 1 or msg.data[0] not in codec.CAN_REQUESTS:
                self.stats["malformed"] += 1
                continue
            self.stats["requests"] += 1
            self.mock.stats["can_requests"] += 1
            self._answer(msg.data[0])

    def _answer(self, code: int) -> None:
        mock = self.mock
        if code == codec.CAN_BIAS:
            mock.bias_now()
            return
        if code == codec.CAN_CLEAR_LATCH:
            mock.clear_latch()
            return
        k = mock.current_k()
        ft_seq, status, counts, true = mock.reading(k)
        if code == codec.CAN_LONG:
            frames = codec.pack_can_long(counts, status, ft_seq)
        else:
            c16 = [
                max(-32768, min(32767, round(c / s)))
                for c, s in zip(counts, mock.scale_factors, strict=True)
            ]
            frames = codec.pack_can_short(c16, status >> 16, ft_seq & 0xFFFF)
        if mock.truth is not None:
            mock.truth.netft_sent(mock.tick_ns(k), 0, ft_seq, counts, true)
        for off, data in frames:
            try:
                self.bus.send(
                    can.Message(arbitration_id=self.base_id + off, data=data, is_extended_id=False)
                )
            except can.CanError:
                self.stats["malformed"] += 1
                return
