"""Dynamixel Protocol 2.0 packets: CRC, byte stuffing, framing.

The host side talks through dynamixel-sdk; this module is the servo side's
own implementation (the emulator) and lets tests build packets byte by byte.

A packet is ``FF FF FD 00 | id | length (2, LE) | instruction | params | CRC (2, LE)``;
`length` counts instruction, params and CRC. Inside instruction and params
every ``FF FF FD`` is followed by a stuffed ``FD`` so it cannot be taken for
a header. The CRC is CRC-16 (polynomial 0x8005, no reflection, initial value
0) over everything before it, stuffing included.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
#: byte offsets in a packet: id; the error byte of a status packet (after the instruction 0x55)
ID_INDEX, ERROR_INDEX = 4, 8
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
STATUS = 0x55
MAX_PACKET = 1024  # bytes of length field the SDK accepts

# instructions
PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, CLEAR = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x08, 0x10
SYNC_READ, SYNC_WRITE, FAST_SYNC_READ, BULK_READ, BULK_WRITE = 0x82, 0x83, 0x8A, 0x92, 0x93

# status error numbers (low 7 bits of the status packet's error byte); bit 7 is the hardware alert
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = range(1, 8)
ERR_ALERT = 0x80
ERROR_NAMES = {
    ERR_RESULT_FAIL: "instruction failed",
    ERR_INSTRUCTION: "undefined or malformed instruction",
    ERR_CRC: "CRC of the instruction did not match",
    ERR_DATA_RANGE: "value out of range",
    ERR_DATA_LENGTH: "wrong data length",
    ERR_DATA_LIMIT: "value beyond the servo's limit",
    ERR_ACCESS: "register not writable (read-only, or EEPROM while torque is on)",
}


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert an FD after every FF FF FD in instruction+params (the header's FF FF FD precedes them)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF \
                and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1  # skip the stuffed FD
        i += 1
    return bytes(out)


def build_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet (or, with instruction STATUS and the error byte first in params, a status packet)."""
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def build_status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    return build_packet(servo_id, STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    servo_id: int
    instruction: int
    params: bytes  # unstuffed; for a status packet the error byte comes first
    crc_ok: bool

    @property
    def error(self) -> int:
        return self.params[0] if self.instruction == STATUS and self.params else 0


class PacketReader:
    """Frames packets out of a byte stream, skipping noise before a header.

    `feed(data)` returns the packets completed by `data`. A packet whose CRC
    does not match is returned with `crc_ok=False` (a servo answers those with
    a CRC error); a length field too large to be real drops the header byte.
    """

    def __init__(self):
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        out = []
        while True:
            start = self._buf.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                del self._buf[: max(0, len(self._buf) - 3)]
                return out
            del self._buf[:start]
            if len(self._buf) < 7:
                return out
            length = self._buf[5] | (self._buf[6] << 8)
            if length < 3 or length > MAX_PACKET:
                del self._buf[:1]
                continue
            total = 7 + length
            if len(self._buf) < total:
                return out
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
            body = unstuff(raw[7:-2])
            out.append(Packet(raw[4], body[0], body[1:], crc_ok))

    def clear(self) -> None:
        self._buf.clear()
