"""ATI Net F/T wire formats: RDT over UDP, the TCP 49151 interface, and the box's CAN frames.

Pure bytes <-> values, no I/O. RDT and TCP are big-endian; the CAN frames are little-endian
(ATI manual 9620-05-NET FT §10 and §15; summarised in docs/protocols.md). The mock reuses this
module, so every packer has its unpacker and both are tested byte for byte.
"""

from __future__ import annotations

import ipaddress
import struct
from typing import NamedTuple

RDT_PORT = 49152
TCP_PORT = 49151
HEADER = 0x1234

CMD_STOP = 0x0000
CMD_REALTIME = 0x0002
CMD_BUFFERED = 0x0003
CMD_MULTI_UNIT = 0x0004
CMD_CLEAR_LATCH = 0x0041
CMD_BIAS = 0x0042
COMMANDS = {
    CMD_STOP: "stop",
    CMD_REALTIME: "realtime",
    CMD_BUFFERED: "buffered",
    CMD_MULTI_UNIT: "multi-unit",
    CMD_CLEAR_LATCH: "clear latch",
    CMD_BIAS: "bias",
}
EXTENDED_FLAG = 0x8000  # set on the command of the 14-byte form (stream to another address)

REQUEST = struct.Struct(">HHI")
EXTENDED_REQUEST = struct.Struct(">HHI4sH")
RECORD = struct.Struct(">III6i")
RECORD_SIZE = RECORD.size  # 36
MAX_BUFFERED_RECORDS = 40  # "RDT Buffer Size (1 to 40)"

U32 = 1 << 32


class CodecError(ValueError):
    """Bytes that are not a valid message; the text names the field, the value and the rule."""


class Request(NamedTuple):
    command: int
    sample_count: int
    address: tuple[str, int] | None = None  # the extended form's destination


class Record(NamedTuple):
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


# --- RDT requests -------------------------------------------------------------------------


def _check_u32(name: str, value: int) -> None:
    if not 0 <= value < U32:
        raise CodecError(f"{name} = {value}: must be 0 <= value < 2**32")


def pack_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte RDT request; sample_count 0 streams until a stop."""
    if command not in COMMANDS:
        raise CodecError(f"command = 0x{command:04x}: not one of {sorted(COMMANDS)}")
    _check_u32("sample_count", sample_count)
    return REQUEST.pack(HEADER, command, sample_count)


def pack_extended_request(command: int, sample_count: int, ip: str, port: int) -> bytes:
    """The 14-byte form that streams to another address (e.g. a multicast group)."""
    if command not in COMMANDS:
        raise CodecError(f"command = 0x{command:04x}: not one of {sorted(COMMANDS)}")
    _check_u32("sample_count", sample_count)
    if not 0 <= port <= 0xFFFF:
        raise CodecError(f"port = {port}: must be 0..65535")
    addr = ipaddress.IPv4Address(ip).packed
    return EXTENDED_REQUEST.pack(HEADER, command | EXTENDED_FLAG, sample_count, addr, port)


def unpack_request(data: bytes) -> Request:
    """Parse an 8- or 14-byte request; anything else raises CodecError naming what is wrong."""
    if len(data) == REQUEST.size:
        header, command, count = REQUEST.unpack(data)
        address = None
    elif len(data) == EXTENDED_REQUEST.size:
        header, command, count, addr, port = EXTENDED_REQUEST.unpack(data)
        if not command & EXTENDED_FLAG:
            raise CodecError(f"command = 0x{command:04x}: a 14-byte request needs bit 15 set")
        command &= ~EXTENDED_FLAG
        address = (str(ipaddress.IPv4Address(addr)), port)
    else:
        raise CodecError(f"request length = {len(data)}: must be 8 or 14 bytes")
    if header != HEADER:
        raise CodecError(f"command_header = 0x{header:04x}: must be 0x{HEADER:04x}")
    if command not in COMMANDS:
        raise CodecError(f"command = 0x{command:04x}: not one of {sorted(COMMANDS)}")
    return Request(command, count, address)


# --- RDT records --------------------------------------------------------------------------


def pack_record(rdt_sequence: int, ft_sequence: int, status: int, counts) -> bytes:
    return RECORD.pack(
        rdt_sequence % U32, ft_sequence % U32, status % U32, *(int(c) for c in counts)
    )


def pack_records(records) -> bytes:
    """One buffered-mode datagram: N consecutive 36-byte records."""
    return b"".join(pack_record(*r) for r in records)


def unpack_record(data: bytes) -> Record:
    if len(data) != RECORD_SIZE:
        raise CodecError(f"record length = {len(data)}: must be {RECORD_SIZE} bytes")
    v = RECORD.unpack(data)
    return Record(v[0], v[1], v[2], v[3:9])


def unpack_records(data: bytes) -> list[Record]:
    """Every record of a real-time (1 record) or buffered (N records) datagram."""
    n, rest = divmod(len(data), RECORD_SIZE)
    if rest or n == 0 or n > MAX_BUFFERED_RECORDS:
        raise CodecError(
            f"datagram length = {len(data)}: must be k*{RECORD_SIZE} bytes, "
            f"1 <= k <= {MAX_BUFFERED_RECORDS}"
        )
    return [Record(v[0], v[1], v[2], v[3:9]) for v in RECORD.iter_unpack(data)]


# --- status word --------------------------------------------------------------------------

STATUS_BITS = {
    31: "error",
    30: "cpu/ram",
    29: "digital board",
    28: "analog board",
    27: "serial link",
    26: "program memory",
    25: "halted (configuration errors)",
    24: "settings validation",
    23: "configuration incompatible with calibration",
    22: "network",
    21: "can",
    20: "rdt",
    19: "ethernet/ip",
    18: "devicenet",
    17: "saturation",
    16: "threshold latched",
    14: "watchdog timeout",
    13: "stack check",
    12: "eeprom",
    11: "flash",
    10: "analog watchdog",
    9: "excitation current high",
    8: "excitation current low",
    7: "artificial ground",
    6: "analog supply high",
    5: "analog supply low",
    4: "serial data unavailable",
    3: "reference voltage",
    2: "temperature",
    1: "http",
}
STATUS_ERROR = 1 << 31
STATUS_SATURATION = 1 << 17
STATUS_LATCHED = 1 << 16


class Status(NamedTuple):
    word: int
    saturated: bool
    latched: bool
    error: bool  # anything but the latch (and the summary bit that goes with it) is an error
    flags: tuple[str, ...]


def decode_status(word: int) -> Status:
    """Named flags of a status word (bit map of netft-cpp; 0x80010000 alone = latch warning)."""
    word &= 0xFFFFFFFF
    flags = tuple(name for bit, name in STATUS_BITS.items() if word >> bit & 1)
    error = bool(word & ~(STATUS_ERROR | STATUS_LATCHED) & 0xFFFFFFFF)
    return Status(word, bool(word & STATUS_SATURATION), bool(word & STATUS_LATCHED), error, flags)


# --- TCP 49151 ----------------------------------------------------------------------------

TCP_READFT = 0
TCP_READCALINFO = 1
TCP_COMMAND_SIZE = 20
CALINFO = struct.Struct(">HBBII6H")  # 24 bytes
READFT_ANSWER = struct.Struct(">HH6h")  # 16 bytes

FORCE_UNITS = {1: "lbf", 2: "N", 3: "klbf", 4: "kN", 5: "kg", 6: "g"}
TORQUE_UNITS = {1: "lbf-in", 2: "lbf-ft", 3: "N-m", 4: "N-mm", 5: "kg-cm", 6: "kN-m"}
FORCE_TO_SI = {
    "lbf": 4.4482216152605,
    "N": 1.0,
    "klbf": 4448.2216152605,
    "kN": 1000.0,
    "kg": 9.80665,
    "g": 0.00980665,
}
TORQUE_TO_SI = {
    "lbf-in": 0.1129848290276167,
    "lbf-ft": 1.3558179483314004,
    "N-m": 1.0,
    "N-mm": 0.001,
    "kg-cm": 0.0980665,
    "kN-m": 1000.0,
}


class CalInfo(NamedTuple):
    force_units: int
    torque_units: int
    counts_per_force: int
    counts_per_torque: int
    scale_factors: tuple[int, int, int, int, int, int]


def pack_read_calinfo() -> bytes:
    return bytes([TCP_READCALINFO]) + bytes(TCP_COMMAND_SIZE - 1)


def pack_readft(bias: bool = False, clear_latch: bool = False, mc_enable: int = 0) -> bytes:
    return bytes([TCP_READFT]) + bytes(15) + struct.pack(">HH", mc_enable, bias | clear_latch << 1)


def unpack_tcp_command(data: bytes) -> int:
    """The command code of a 20-byte TCP command."""
    if len(data) != TCP_COMMAND_SIZE:
        raise CodecError(f"TCP command length = {len(data)}: must be {TCP_COMMAND_SIZE} bytes")
    return data[0]


def pack_calinfo(info: CalInfo) -> bytes:
    return CALINFO.pack(
        HEADER,
        info.force_units,
        info.torque_units,
        info.counts_per_force,
        info.counts_per_torque,
        *info.scale_factors,
    )


def unpack_calinfo(data: bytes) -> CalInfo:
    if len(data) != CALINFO.size:
        raise CodecError(f"READCALINFO answer length = {len(data)}: must be {CALINFO.size}")
    v = CALINFO.unpack(data)
    if v[0] != HEADER:
        raise CodecError(f"READCALINFO header = 0x{v[0]:04x}: must be 0x{HEADER:04x}")
    if v[1] not in FORCE_UNITS:
        raise CodecError(f"forceUnits = {v[1]}: not one of {sorted(FORCE_UNITS)}")
    if v[2] not in TORQUE_UNITS:
        raise CodecError(f"torqueUnits = {v[2]}: not one of {sorted(TORQUE_UNITS)}")
    return CalInfo(v[1], v[2], v[3], v[4], v[5:11])


# --- CAN ----------------------------------------------------------------------------------

CAN_LONG = 0x01
CAN_SHORT = 0x02
CAN_BIAS = 0x04
CAN_CLEAR_LATCH = 0x08
CAN_REQUESTS = {CAN_LONG: "long", CAN_SHORT: "short", CAN_BIAS: "bias", CAN_CLEAR_LATCH: "latch"}
CAN_LONG_FRAME = struct.Struct("<ii")
CAN_SHORT_FRAME = struct.Struct("<hhhh")
CAN_LONG_OFFSETS = (1, 2, 3, 4)
CAN_SHORT_OFFSETS = (5, 6)


def can_request(code: int) -> bytes:
    """Data of the 1-byte request frame sent to ID = base."""
    if code not in CAN_REQUESTS:
        raise CodecError(f"CAN request = 0x{code:02x}: not one of {sorted(CAN_REQUESTS)}")
    return bytes([code])


def _i32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - U32 if v >= 1 << 31 else v


def _i16(v: int) -> int:
    v &= 0xFFFF
    return v - 0x10000 if v >= 0x8000 else v


def pack_can_long(counts, status: int, sample: int) -> list[tuple[int, bytes]]:
    """Four (ID offset, 8 bytes) frames: (Fx,Tx) (Fy,Ty) (Fz,Tz) (status, sample number)."""
    c = [int(x) for x in counts]
    return [
        (1, CAN_LONG_FRAME.pack(c[0], c[3])),
        (2, CAN_LONG_FRAME.pack(c[1], c[4])),
        (3, CAN_LONG_FRAME.pack(c[2], c[5])),
        (4, CAN_LONG_FRAME.pack(_i32(status), _i32(sample))),
    ]


def unpack_can_long(frames: dict[int, bytes]) -> tuple[tuple[int, ...], int, int]:
    """(counts Fx..Tz, status uint32, sample number uint32) from frames keyed by ID offset."""
    v = [_can_frame(frames, k, CAN_LONG_FRAME) for k in CAN_LONG_OFFSETS]
    counts = (v[0][0], v[1][0], v[2][0], v[0][1], v[1][1], v[2][1])
    return counts, v[3][0] & 0xFFFFFFFF, v[3][1] & 0xFFFFFFFF


def pack_can_short(counts16, status16: int, sample16: int) -> list[tuple[int, bytes]]:
    """Two frames: (Fx,Tx,Fy,Ty) (Fz,Tz,status,sample); status16 = upper half of the word."""
    c = [int(x) for x in counts16]
    for i, x in enumerate(c):
        if not -0x8000 <= x <= 0x7FFF:
            raise CodecError(f"short count[{i}] = {x}: must fit int16")
    return [
        (5, CAN_SHORT_FRAME.pack(c[0], c[3], c[1], c[4])),
        (6, CAN_SHORT_FRAME.pack(c[2], c[5], _i16(status16), _i16(sample16))),
    ]


def unpack_can_short(frames: dict[int, bytes]) -> tuple[tuple[int, ...], int, int]:
    """(16-bit counts Fx..Tz, status uint32 (upper half restored), sample number uint16)."""
    a = _can_frame(frames, 5, CAN_SHORT_FRAME)
    b = _can_frame(frames, 6, CAN_SHORT_FRAME)
    counts = (a[0], a[2], b[0], a[1], a[3], b[1])
    return counts, (b[2] & 0xFFFF) << 16, b[3] & 0xFFFF


def _can_frame(frames: dict[int, bytes], offset: int, fmt: struct.Struct) -> tuple:
    data = frames.get(offset)
    if data is None:
        raise CodecError(f"CAN frame base+{offset}: missing")
    if len(data) != fmt.size:
        raise CodecError(f"CAN frame base+{offset} length = {len(data)}: must be {fmt.size}")
    return fmt.unpack(bytes(data))
