"""The Dynamixel XM430 control table, as data.

Addresses, sizes, access and signedness from the XM430-W350 e-manual
(Protocol 2.0). Addresses below 64 are EEPROM: writable only while torque is
off. Units of the registers this project reads:

- Present Position: encoder ticks, 4096 per turn (0..4095 in position mode)
- Present Current ("load" of XM servos): signed, 2.69 mA per unit
- Present Temperature: °C
- Profile/Velocity Limit: 0.229 rev/min per unit
- Return Delay Time: 2 µs per unit
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Register:
    name: str
    address: int
    size: int  # bytes: 1, 2 or 4, little endian
    access: str  # "R" or "RW"
    default: int = 0
    signed: bool = False

    @property
    def eeprom(self) -> bool:
        return self.address < 64

    @property
    def writable(self) -> bool:
        return "W" in self.access

    def decode(self, raw: int) -> int:
        """A raw little-endian unsigned value as this register's integer."""
        bits = 8 * self.size
        raw &= (1 << bits) - 1
        if self.signed and raw >= 1 << (bits - 1):
            raw -= 1 << bits
        return raw

    def encode(self, value: int) -> int:
        """An integer as the raw unsigned value the servo stores."""
        return int(value) & ((1 << (8 * self.size)) - 1)


XM430_MODEL = 1020  # XM430-W350
MODEL_NAMES = {1020: "XM430-W350", 1030: "XM430-W210", 1120: "XM540-W150", 1130: "XM540-W270", 1190: "XL330-M077",
               1200: "XL330-M288", 1060: "XL430-W250"}
FIRMWARE = 46

_REGISTERS = (
    Register("model_number", 0, 2, "R", XM430_MODEL),
    Register("model_information", 2, 4, "R"),
    Register("firmware_version", 6, 1, "R", FIRMWARE),
    Register("id", 7, 1, "RW", 1),
    Register("baud_rate", 8, 1, "RW", 1),
    Register("return_delay_time", 9, 1, "RW", 250),
    Register("drive_mode", 10, 1, "RW"),
    Register("operating_mode", 11, 1, "RW", 3),
    Register("secondary_id", 12, 1, "RW", 255),
    Register("protocol_type", 13, 1, "RW", 2),
    Register("homing_offset", 20, 4, "RW", signed=True),
    Register("moving_threshold", 24, 4, "RW", 10),
    Register("temperature_limit", 31, 1, "RW", 80),
    Register("max_voltage_limit", 32, 2, "RW", 160),
    Register("min_voltage_limit", 34, 2, "RW", 95),
    Register("pwm_limit", 36, 2, "RW", 885),
    Register("current_limit", 38, 2, "RW", 1193),
    Register("velocity_limit", 44, 4, "RW", 200),
    Register("max_position_limit", 48, 4, "RW", 4095),
    Register("min_position_limit", 52, 4, "RW", 0),
    Register("shutdown", 63, 1, "RW", 0b110100),
    Register("torque_enable", 64, 1, "RW"),
    Register("led", 65, 1, "RW"),
    Register("status_return_level", 68, 1, "RW", 2),
    Register("registered_instruction", 69, 1, "R"),
    Register("hardware_error_status", 70, 1, "R"),
    Register("velocity_i_gain", 76, 2, "RW", 1920),
    Register("velocity_p_gain", 78, 2, "RW", 100),
    Register("position_d_gain", 80, 2, "RW"),
    Register("position_i_gain", 82, 2, "RW"),
    Register("position_p_gain", 84, 2, "RW", 800),
    Register("bus_watchdog", 98, 1, "RW"),
    Register("goal_pwm", 100, 2, "RW", 885, signed=True),
    Register("goal_current", 102, 2, "RW", 1193, signed=True),
    Register("goal_velocity", 104, 4, "RW", signed=True),
    Register("profile_acceleration", 108, 4, "RW"),
    Register("profile_velocity", 112, 4, "RW"),
    Register("goal_position", 116, 4, "RW", signed=True),
    Register("realtime_tick", 120, 2, "R"),
    Register("moving", 122, 1, "R"),
    Register("moving_status", 123, 1, "R"),
    Register("present_pwm", 124, 2, "R", signed=True),
    Register("present_current", 126, 2, "R", signed=True),
    Register("present_velocity", 128, 4, "R", signed=True),
    Register("present_position", 132, 4, "R", signed=True),
    Register("velocity_trajectory", 136, 4, "R", signed=True),
    Register("position_trajectory", 140, 4, "R", signed=True),
    Register("present_input_voltage", 144, 2, "R", 120),
    Register("present_temperature", 146, 1, "R", 30),
)

#: the XM430 control table by register name
XM430: dict[str, Register] = {r.name: r for r in _REGISTERS}
#: bytes of control table the emulator models (through present_temperature and backup_ready)
TABLE_SIZE = 148

#: Baud Rate register value -> bits per second
BAUD_CODES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000,
              7: 4_500_000}
BAUD_RATES = {bps: code for code, bps in BAUD_CODES.items()}

#: Operating Mode values
OPERATING_MODES = {0: "current", 1: "velocity", 3: "position", 4: "extended position",
                   5: "current-based position", 16: "PWM"}
POSITION_MODES = (3, 4, 5)

#: Hardware Error Status bits
HARDWARE_ERRORS = {0: "input voltage", 2: "overheating", 3: "motor encoder", 4: "electrical shock", 5: "overload"}

#: Bus Watchdog (98): period unit, the largest period, and the value it reads after expiring (-1)
BUS_WATCHDOG_UNIT_S = 0.02
BUS_WATCHDOG_MAX = 127
BUS_WATCHDOG_ERROR = 0xFF

TICKS_PER_TURN = 4096
VELOCITY_UNIT_RPM = 0.229
CURRENT_UNIT_MA = 2.69


def hardware_error_names(status: int) -> list[str]:
    """The names of the bits set in a Hardware Error Status value."""
    return [name for bit, name in HARDWARE_ERRORS.items() if status & (1 << bit)]


def block(first: str, last: str, table: dict[str, Register] = XM430) -> tuple[int, int]:
    """(address, length) of the contiguous span from register `first` through `last`."""
    a, b = table[first], table[last]
    return a.address, b.address + b.size - a.address


def unpack(data: bytes | list[int], start: int, names, table: dict[str, Register] = XM430) -> dict[str, int]:
    """Decode registers `names` out of `data` read from address `start`."""
    out = {}
    for name in names:
        r = table[name]
        off = r.address - start
        raw = int.from_bytes(bytes(data[off: off + r.size]), "little")
        out[name] = r.decode(raw)
    return out
