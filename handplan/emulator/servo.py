"""One emulated XM430 servo: its control table in memory, its motor and its heat.

The register memory follows `control_table.XM430`: reads return its bytes,
writes are checked as the servo checks them (read-only registers and EEPROM
while torque is on: access error; torque enable not 0/1, an unknown baud
code: range error; a goal position beyond the position limits: limit error;
torque on during a hardware error: result fail).

Motion: with torque on, the position follows the goal at the Profile
Velocity (or the Velocity Limit when that is 0). With torque off, something
outside may backdrive the horn (`backdrive_target`, set by the emulator from
the tendon springs); otherwise it stays where it is.

Bus Watchdog (register 98, units of 20 ms, 0 = off), as the XM e-Manual
describes it: while torque is on, a servo that hears no instruction packet
(its own id or broadcast) for longer than the set time stops where it is
(the goal becomes the present position; torque stays on and holds it), and
the register reads 0xFF (-1, the watchdog error). Until 0 is written there,
writes to the goal registers are refused with a data range error (a sync
write's are dropped silently). This emulator also refuses a new nonzero
period while in the error state (clear it with 0 first), which may be
stricter than the firmware.

Heat: dT/dt = heating·|current| - cooling·(T - ambient) (+ `extra_heating`,
the overheat fault). At the Temperature Limit the overheating bit of Hardware
Error Status is set and, as the Shutdown register asks by default, torque
goes off until a reboot.
"""

from __future__ import annotations

import time

from handplan.hardware.servos import protocol
from handplan.hardware.servos.control_table import (
    BAUD_CODES, BUS_WATCHDOG_ERROR, BUS_WATCHDOG_MAX, BUS_WATCHDOG_UNIT_S, FIRMWARE, POSITION_MODES, TABLE_SIZE,
    TICKS_PER_TURN, VELOCITY_UNIT_RPM, XM430, Register,
)

_OVERHEAT_BIT = 1 << 2
GOAL_REGISTERS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")


class EmulatedServo:
    def __init__(self, servo_id: int, baud: int = 57600, position: float = 2048.0, ambient: float = 30.0):
        self.mem = bytearray(TABLE_SIZE)
        for r in XM430.values():
            self._store(r, r.default)
        self._store(XM430["id"], servo_id)
        self._store(XM430["baud_rate"], {b: c for c, b in BAUD_CODES.items()}[baud])
        self._store(XM430["firmware_version"], FIRMWARE)
        self.position = float(position)  # continuous; Present Position is its rounding
        self.current = 0.0  # Present Current, set by the emulator's mechanics
        self.temperature = float(ambient)
        self.ambient = float(ambient)
        self.extra_heating = 0.0  # °C/s added by the overheat fault
        self.backdrive_target: float | None = None
        self.load_override: float | None = None  # force Present Current (tests, benches)
        self.dead = False  # stops answering and obeying (cable cut)
        self._registered: tuple[int, bytes] | None = None
        #: time.monotonic() of the last instruction packet for this servo, and of its Bus Watchdog's trip
        self.last_heard = time.monotonic()
        self.bus_watchdog_tripped_at: float | None = None
        self._sync_registers()
        self.set("goal_position", round(self.position))

    # --- registers ---------------------------------------------------------------

    def _store(self, r: Register, value: int) -> None:
        self.mem[r.address: r.address + r.size] = r.encode(value).to_bytes(r.size, "little")

    def get(self, name: str) -> int:
        r = XM430[name]
        return r.decode(int.from_bytes(self.mem[r.address: r.address + r.size], "little"))

    def set(self, name: str, value: int) -> None:
        """Set a register without the servo's write checks (the servo's own state)."""
        self._store(XM430[name], value)

    @property
    def id(self) -> int:
        return self.get("id")

    @property
    def baud(self) -> int:
        return BAUD_CODES.get(self.get("baud_rate"), 0)

    @property
    def torque_enabled(self) -> bool:
        return self.get("torque_enable") == 1

    @property
    def hardware_error(self) -> int:
        return self.get("hardware_error_status")

    @property
    def bus_watchdog_tripped(self) -> bool:
        return self.get("bus_watchdog") == BUS_WATCHDOG_ERROR

    def error_byte(self, error: int = 0) -> int:
        return error | (protocol.ERR_ALERT if self.hardware_error else 0)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if address < 0 or length < 0 or address + length > TABLE_SIZE:
            return protocol.ERR_ACCESS, b""
        return 0, bytes(self.mem[address: address + length])

    def write(self, address: int, data: bytes) -> int:
        """Apply a write instruction; the status error number (0 when accepted)."""
        end = address + len(data)
        if address < 0 or end > TABLE_SIZE or not data:
            return protocol.ERR_ACCESS
        touched = [r for r in XM430.values() if r.address < end and address < r.address + r.size]
        if not touched:
            return protocol.ERR_ACCESS
        new = bytearray(self.mem)
        new[address:end] = data
        for r in touched:
            if not r.writable:
                return protocol.ERR_ACCESS
            if r.eeprom and self.torque_enabled:
                return protocol.ERR_ACCESS
            v = r.decode(int.from_bytes(new[r.address: r.address + r.size], "little"))
            if (err := self._check(r, v, new)) != 0:
                return err
        self.mem[:] = new
        return 0

    def _check(self, r: Register, v: int, new: bytearray) -> int:
        if r.name in GOAL_REGISTERS and self.bus_watchdog_tripped:
            return protocol.ERR_DATA_RANGE
        if r.name == "bus_watchdog":
            if v > BUS_WATCHDOG_MAX or (v and self.bus_watchdog_tripped):
                return protocol.ERR_DATA_RANGE
        elif r.name == "torque_enable":
            if v not in (0, 1):
                return protocol.ERR_DATA_RANGE
            if v == 1 and self.hardware_error:
                return protocol.ERR_RESULT_FAIL
        elif r.name == "id" and not 0 <= v <= protocol.MAX_ID:
            return protocol.ERR_DATA_RANGE
        elif r.name == "baud_rate" and v not in BAUD_CODES:
            return protocol.ERR_DATA_RANGE
        elif r.name == "goal_position" and self.get("operating_mode") == 3:
            lo = XM430["min_position_limit"]
            hi = XM430["max_position_limit"]
            lo_v = lo.decode(int.from_bytes(new[lo.address: lo.address + lo.size], "little"))
            hi_v = hi.decode(int.from_bytes(new[hi.address: hi.address + hi.size], "little"))
            if not lo_v <= v <= hi_v:
                return protocol.ERR_DATA_LIMIT
        return 0

    def register_write(self, address: int, data: bytes) -> int:
        self._registered = (address, bytes(data))
        self.set("registered_instruction", 1)
        return 0

    def action(self) -> int:
        if self._registered is None:
            return 0
        address, data = self._registered
        self._registered = None
        self.set("registered_instruction", 0)
        return self.write(address, data)

    def reboot(self) -> None:
        self.set("torque_enable", 0)
        self.set("bus_watchdog", 0)
        self.set("hardware_error_status", 0)
        self.set("goal_position", round(self.position))
        self._registered = None

    # --- bus watchdog ------------------------------------------------------------

    def heard(self, now: float) -> None:
        """An instruction packet for this servo (its id or broadcast) arrived at `now`."""
        self.last_heard = now

    def check_bus_watchdog(self, now: float) -> bool:
        """Trip the Bus Watchdog if it is due at `now` (a real timer); True when it tripped now."""
        period = self.get("bus_watchdog")
        if not self.torque_enabled or period == BUS_WATCHDOG_ERROR or period == 0:
            return False
        if now - self.last_heard <= period * BUS_WATCHDOG_UNIT_S:
            return False
        self.set("bus_watchdog", BUS_WATCHDOG_ERROR)
        self.bus_watchdog_tripped_at = now
        self.set("goal_position", round(self.position))  # stop where it is, holding (torque stays on)
        return True

    # --- physics -------------------------------------------------------------------

    def max_speed(self) -> float:
        """ticks/s the position follows the goal at."""
        v = self.get("profile_velocity") or self.get("velocity_limit")
        return max(1.0, v) * VELOCITY_UNIT_RPM * TICKS_PER_TURN / 60.0

    def update(self, dt: float, heating: float, cooling: float) -> None:
        """Advance motion and temperature by `dt` seconds (the current must be set already)."""
        if self.load_override is not None:
            self.current = float(self.load_override)
        speed = self.max_speed()
        target = None
        if self.torque_enabled and self.get("operating_mode") in POSITION_MODES:
            target = float(self.get("goal_position"))
        elif not self.torque_enabled and self.backdrive_target is not None:
            target = float(self.backdrive_target)
        before = self.position
        if target is not None:
            step = max(-speed * dt, min(speed * dt, target - self.position))
            self.position += step
        velocity = (self.position - before) / dt if dt > 0 else 0.0
        self.temperature += dt * (heating * abs(self.current) - cooling * (self.temperature - self.ambient)
                                  + self.extra_heating)
        if self.temperature >= self.get("temperature_limit"):
            self.set("hardware_error_status", self.hardware_error | _OVERHEAT_BIT)
            if self.get("shutdown") & _OVERHEAT_BIT:
                self.set("torque_enable", 0)
        self._sync_registers(velocity, target)

    def _sync_registers(self, velocity: float = 0.0, target: float | None = None) -> None:
        self.set("present_position", round(self.position))
        self.set("present_current", int(round(max(-32768, min(32767, self.current)))))
        rpm_units = velocity * 60.0 / TICKS_PER_TURN / VELOCITY_UNIT_RPM
        self.set("present_velocity", int(round(rpm_units)))
        self.set("present_temperature", int(round(max(0, min(255, self.temperature)))))
        moving = target is not None and abs(target - self.position) > self.get("moving_threshold")
        self.set("moving", int(moving))
