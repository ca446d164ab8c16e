"""`RealHand`: a physical hand of d Dynamixel XM servos (the Model T42's two, the Model-O's three)
behind the `Hand` protocol.

    from handplan.hardware.real_hand import open_real_hand
    with open_real_hand("/dev/ttyUSB0", 57600, "my_t42.yaml", camera=pose_source) as hand:
        hand.reset()                 # torque on, fingers to the open angle
        if hand.grasp():             # close until each |load| reaches the grasp load
            row = hand.observe()     # (13,) RUM row (a hand of d fingers: `hand.layout`): pose from the
                                     # camera, loads (and the actuator angles) from the servos
            sent = hand.apply((1, -1))  # each actuator moves by λ·γ; sent.ok False once it stopped
    # leaving the block (any way, Ctrl-C and SIGTERM included) releases torque

The number of servos is the calibration's (one actuator per finger; its
`hand` names the sim preset the hand resembles). Every control tick costs one
sync read (present current .. present temperature of every servo) in `observe()` and one sync write (goal
positions) in `apply()`; `apply()` reuses the reading `observe()` just made.

Safety (`handplan.hardware.safety`) cannot be turned off: commanded angles are
clipped to [0.02, 0.9] (reaching a limit ends the episode, as in the sim), a
move is refused above |load| 280 (and torque released), the hand holds still above 52 °C until the
servos cool below 49 °C, a watchdog releases torque when neither `observe()`
nor `apply()` is called for `watchdog_s` (default 1 s) while torque is on, a
bus that stops answering or a servo hardware error releases torque at once,
and closing the hand (with-exit, exception, Ctrl-C, SIGTERM, interpreter
exit) releases torque.

While it drives, each servo's own Bus Watchdog is armed with the same period
(`watchdog_s`, at most 2.54 s): a servo that hears nothing from the host for
that long stops by itself, whatever happened to the host. An XM servo's
watchdog stops the motion but keeps torque on (it holds where it stopped), so
a `ReleaseGuardian` process also watches the driving process and releases
torque if it dies without doing so (SIGKILL). After the bus was quiet for
half the watchdog period, the next reading also covers the watchdog register;
a servo found stopped by it (the host stalled) ends the episode ("watchdog:
...") and torque is released. `unreleased` lists the servos whose last
release was not confirmed.

Faults during a run never raise out of `observe()`/`apply()`: `apply()`
returns an `Applied` that is not `ok`, `dropped()` turns True, unreadable
columns of `observe()` are NaN, and `stop_reason` says why (a `StopReason`:
its kind and the detail). Problems found while opening (no port, a port another process
drives, wrong baud, a servo that does not answer, a bad calibration file, a
release guardian that does not start) raise a one-line `HandplanError`
before anything moves.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from handplan.errors import HandplanError, InputError
from handplan.hardware.servos.bus import CommunicationError, ServoBus, ServoFault
from handplan.hardware.servos.ticks import HandCalibration, load_calibration
from handplan.hardware.hand import Applied, HandStatus, StopReason, action_to_send
from handplan.hardware.servos.control_table import (
    BUS_WATCHDOG_ERROR, BUS_WATCHDOG_MAX, BUS_WATCHDOG_UNIT_S, OPERATING_MODES, POSITION_MODES,
)
from handplan.hardware.vision.pose import PoseSource
from handplan.hardware.servos.release_guardian import ReleaseGuardian
from handplan.hardware.safety import (
    ANGLE_LIMITS, DEFAULT_WATCHDOG_S, MAX_PAUSE_S, MAX_WATCHDOG_S, ExitGuard, TemperatureGuard, Watchdog,
    clip_angles, overload, uninterrupted,
)
from handplan.layout import ACTION_LIMIT, hand_layout

#: the T42's RUM load signs: load1 positive, load2 negative when pulling (as the sim reports them); a hand's
#: own are its calibration's `load_signs`
LOAD_SIGN = (1.0, -1.0)
#: the registers of a servo's state: present current through present temperature
TICK_BLOCK = ("present_current", "present_temperature")
#: the same from the Bus Watchdog on: read instead after the host was quiet long enough for a servo's
#: watchdog to expire (an expired watchdog refuses the goals of a sync write silently)
DRIVE_BLOCK = ("bus_watchdog", "present_temperature")
_STATUS_MAX_AGE = 0.1  # s: apply() reuses a reading this fresh
_OPEN_TOLERANCE = 0.01  # normalized: reset() waits until every actuator is this close to open
_RESET_TIMEOUT = 5.0
_SETTLE_TICKS = 3


@dataclass(frozen=True)
class ServoStatus(HandStatus):
    """One reading of every servo, in actuator order: the `HandStatus` (angles, loads signed like the
    RUM data, °C) and what only servos tell."""

    ticks: np.ndarray = None  # (d,) present position, encoder ticks
    stamp: float = 0.0  # time.monotonic() of the reading
    watchdog_expired: tuple[int, ...] = ()  # ids of servos whose Bus Watchdog stopped them


class RealHand:
    """A hand of d servos on a bus (d: the calibration's actuators). Build it with `open_real_hand`, which
    checks the servos first."""

    def __init__(self, bus: ServoBus, calibration: HandCalibration, pose_source: PoseSource | None = None,
                 object_name: str = "cyl35", *, watchdog_s: float = DEFAULT_WATCHDOG_S, lost_frames: int = 3,
                 guard_exit: bool = True):
        if not 0.0 < float(watchdog_s) <= MAX_WATCHDOG_S:
            raise InputError("watchdog_s", None, f"expected 0 < watchdog_s <= {MAX_WATCHDOG_S:g} s, got {watchdog_s}")
        self.bus = bus
        self.calibration = calibration
        self.pose_source = pose_source
        self.object_name = object_name
        self.lost_frames = int(lost_frames)
        #: why the episode ended (safety stop, bus fault, object lost); None while running
        self.stop_reason: StopReason | None = None
        self.last_status: ServoStatus | None = None
        self._ids = calibration.ids
        self.n_fingers = calibration.fingers
        #: the columns of `observe()`'s row: the RUM layout on the T42, `hand_layout(d)` on a hand of d fingers
        self.layout = hand_layout(self.n_fingers)
        self._load_signs = np.array(calibration.load_signs)
        self._command = np.full(self.n_fingers, calibration.open_angle)
        self._torque = False
        self._bus_dead = False
        self._camera_dead = False
        self._grasped = False
        self._lost = 0
        self._closed = False
        #: servos whose last release was not confirmed (no answer): they may still hold torque
        self.unreleased: list[int] = []
        self._temperature = TemperatureGuard()
        self._bus_watchdog = bus_watchdog_units(watchdog_s)
        self._adopt_present_state()
        self._watchdog = Watchdog(watchdog_s, self._on_watchdog)
        if self._torque:
            self._watchdog.arm()  # torque left on by an earlier session: released unless the loop starts
        self._guardian = None
        if guard_exit:
            try:
                self._guardian = ReleaseGuardian(bus.port_name, bus.baud, self._ids)
            except OSError as exc:
                self._watchdog.close()
                raise HandplanError(f"cannot start the release guardian process: {exc}") from None
            except BaseException:
                self._watchdog.close()
                raise
        self._exit_guard = ExitGuard(self.close) if guard_exit else None

    # --- Hand protocol ----------------------------------------------------------

    def reset(self, seed: int | None = None) -> None:
        """Torque on and open every finger to the calibration's open angle (seed: unused)."""
        self._require_open()
        self.stop_reason = None
        self._bus_dead = False
        self._grasped = False
        self._lost = 0
        try:
            target = np.full(self.n_fingers, self.calibration.open_angle)
            for i in self._ids:  # clears an expired watchdog, which would refuse the goals
                self.bus.write(i, "bus_watchdog", 0)
            # goal first: enabling torque drives a servo to whatever its goal register holds
            self._write_goals(target)
            self._command = target  # the grasp closes from here, not from the last episode's command
            for i in self._ids:
                self.bus.write(i, "torque_enable", 1)
            self._torque = True
            for i in self._ids:
                self.bus.write(i, "bus_watchdog", self._bus_watchdog)
            self._watchdog.arm()
            deadline = time.monotonic() + _RESET_TIMEOUT
            while time.monotonic() < deadline:
                self._watchdog.kick()
                status = self._read()
                if np.all(np.abs(status.angles - target) < _OPEN_TOLERANCE):
                    break
                time.sleep(0.02)
        except HandplanError as exc:
            self._stop("reset_failed", str(exc), release=True)
            raise

    def grasp(self) -> bool:
        """Close each actuator by `grasp_step` per `grasp_period` until its |load| reaches the grasp load."""
        self._require_open()
        if not self._torque or self.stop_reason is not None:
            try:
                self.reset()
            except HandplanError:
                return False
        cal = self.calibration
        hi = ANGLE_LIMITS[1]
        command = self._command.copy()
        max_steps = int(math.ceil((hi - command.min()) / cal.grasp_step)) + 2
        next_tick = time.monotonic()
        for _ in range(max_steps):
            self._watchdog.kick()
            status = self._try_read()
            if status is None:
                return False
            if (why := overload(status.loads)) is not None:
                self._stop("grasp_failed", f"overload: {why}", release=True)
                return False
            closing = np.abs(status.loads) < cal.grasp_load
            if not closing.any():
                break
            command = command + cal.grasp_step * closing
            if command.max() > hi:
                k = int(np.argmax(command))
                self._stop("grasp_failed", f"actuator {k + 1} reached the closing limit {hi} before the grasp load "
                           f"{cal.grasp_load:g} (no object?)", release=True)
                return False
            if not self._try_write(command):
                return False
            self._command = command
            next_tick += cal.grasp_period
            time.sleep(max(0.0, next_tick - time.monotonic()))
        else:
            self._stop("grasp_failed", f"the grasp load was not reached in {max_steps} steps", release=True)
            return False
        for _ in range(_SETTLE_TICKS):
            self._watchdog.kick()
            time.sleep(cal.grasp_period)
        # the grasp moved the fingers and the object by the hand's own doing (a Model-O's pair pushes it
        # across the palm): the camera's jump checks start again from what it sees now
        reset = getattr(self.pose_source, "reset", None)
        if reset is not None:
            reset()
        self._grasped = True
        self._lost = 0
        return self._try_read() is not None

    def observe(self) -> np.ndarray:
        """One row of `self.layout` ((13,) RUM on the T42): x, y, angle and the finger markers from the pose
        source (NaN without one), the loads (and on a hand of d != 2 fingers the actuator angles) from the
        servos."""
        self._watchdog.kick()
        layout = self.layout
        row = np.full(layout.state_dim, np.nan)
        reading = None
        if self.pose_source is not None and not self._camera_dead:
            try:
                reading = self.pose_source.read()
            except (HandplanError, OSError) as exc:
                self._camera_dead = True
                self._stop("camera", str(exc), release=True)
        if reading is not None:
            values = np.asarray(reading.values, dtype=float).ravel()[:layout.markers.stop]
            row[:len(values)] = values  # a source seeing fewer markers leaves the rest NaN
            if reading.valid:
                self._lost = 0
            else:
                self._lost += 1
                if self._grasped and self._lost >= self.lost_frames and self.stop_reason is None:
                    self.stop_reason = StopReason("object_lost", f"the camera lost it: {reading.reason or 'not seen'} "
                                                               f"({self._lost} frames)")
        if not self._bus_dead and not self._closed:
            status = self._try_read()
            if status is not None:
                row[layout.loads] = status.loads
                if layout.actuator_angles is not None:
                    row[layout.actuator_angles] = status.angles
        return row

    def apply(self, action) -> Applied:
        """Move each actuator by λ·γ (γ clipped to ±1.5, the angles to their limits) and say what was sent.

        Not `ok` when the hand stopped or refused (`stop_reason` says why); `held` while it holds still
        for the servos to cool (nothing moved).
        """
        self._watchdog.kick()
        d = self.n_fingers
        still = np.zeros(d)
        if self.stop_reason is not None or self._closed:
            return Applied(still, False, False)
        a = action_to_send(action, d, ACTION_LIMIT)
        if a is None:
            self.stop_reason = StopReason("invalid_action", f"{action!r}, expected {'two' if d == 2 else d} "
                                                            "finite numbers")
            return Applied(still, False, False)
        if not self._torque:
            self.stop_reason = StopReason("not_ready", "torque is off; reset() and grasp() before apply()")
            return Applied(still, False, False)
        status = self.last_status
        if status is None or time.monotonic() - status.stamp > _STATUS_MAX_AGE:
            status = self._try_read()
            if status is None:
                return Applied(still, False, False)
        if (why := overload(status.loads)) is not None:
            self._stop("overload", f"{why}: move refused, torque released", release=True)
            return Applied(still, False, False)
        if self._temperature.update(status.temperatures):
            if self._temperature.paused_for > MAX_PAUSE_S:
                self._stop("overheated", f"{self._temperature.reason} for {MAX_PAUSE_S:.0f} s", release=True)
                return Applied(still, False, False)
            return Applied(still, False, True)  # hold still while the servos cool
        unit = self.calibration.unit_angle
        goal, hit = clip_angles(self._command + unit * a)
        if not self._try_write(goal):
            return Applied(still, False, False)
        if hit:  # the angle limit cut the move short: what was sent is the move to the limit
            a = (goal - self._command) / unit
        self._command = goal
        if hit:
            k = hit[0]
            lo, hi = ANGLE_LIMITS
            self._stop("actuator_limit", f"actuator {k + 1} at {goal[k]:.3f} (limits {lo}..{hi})")
            return Applied(a, True, False)
        return Applied(a, True, True)

    def dropped(self) -> bool:
        return self.stop_reason is not None

    def release(self) -> None:
        """Release torque on every servo (never raises; the fingers' springs open the hand).

        Servos that did not confirm it are left in `unreleased`.
        """
        self._watchdog.disarm()
        self._torque = False
        if self.bus.is_open:
            confirmed = uninterrupted(lambda: self.bus.torque_off(self._ids)) or []
            self.unreleased = [i for i in self._ids if i not in confirmed]

    def close(self) -> None:
        """Release torque, stop the watchdog, close the bus and the pose source. Idempotent.

        Runs to its end whatever signals arrive meanwhile (they are handled after it): a close cut short
        would leave torque on, or a pose reader thread running into interpreter exit.
        """
        try:
            uninterrupted(self._close)
        finally:
            # out of the deferral, which holds its own handler in place of the one the guard restores
            if self._exit_guard is not None:
                self._exit_guard.uninstall()

    def _close(self) -> None:
        if self._closed:
            return
        try:
            self.release()
        finally:
            self._closed = True
            self._watchdog.close()
            if self._guardian is not None:
                self._guardian.dismiss()
            self.bus.close()
            if self.pose_source is not None:
                try:
                    self.pose_source.close()
                except Exception:
                    pass

    def __enter__(self) -> "RealHand":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- state ----------------------------------------------------------------

    @property
    def paused(self) -> bool:
        """True while the hand holds still for the servos to cool."""
        return self._temperature.paused

    @property
    def pause_reason(self) -> str | None:
        return self._temperature.reason

    @property
    def torque(self) -> bool:
        return self._torque

    @property
    def command(self) -> np.ndarray:
        """The normalized actuator angles last commanded."""
        return self._command.copy()

    def status(self) -> ServoStatus:
        """A fresh reading of every servo (raises the bus's errors)."""
        return self._read()

    # --- internals --------------------------------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise HandplanError("the hand is closed; open it again with open_real_hand()")

    def _read(self) -> ServoStatus:
        # the servos can only have stopped themselves if the bus was quiet that long: only then is the
        # longer block worth its bytes (28 more per servo, 10 ms a tick at 57,600 baud)
        check = self.bus.longest_silence() > 0.5 * self._bus_watchdog * BUS_WATCHDOG_UNIT_S
        rows = self.bus.sync_read(self._ids, *(DRIVE_BLOCK if check else TICK_BLOCK))
        if check:
            self.bus.longest_silence(reset=True)
        cal = self.calibration
        ticks = np.array([rows[i]["present_position"] for i in self._ids], dtype=float)
        current = np.array([rows[i]["present_current"] for i in self._ids], dtype=float)
        temps = np.array([rows[i]["present_temperature"] for i in self._ids], dtype=float)
        angles = np.array([a.to_angle(t) for a, t in zip(cal.actuators, ticks)])
        # positive current turns a servo its positive way; `direction` makes pulling positive
        loads = np.array([self._load_signs[k] * cal.actuators[k].direction * current[k] * cal.load_per_unit
                          for k in range(self.n_fingers)])
        expired = tuple(i for i in self._ids if rows[i].get("bus_watchdog") == BUS_WATCHDOG_ERROR)
        self.last_status = ServoStatus(angles, loads, temps, ticks=ticks, stamp=time.monotonic(),
                                       watchdog_expired=expired)
        return self.last_status

    def _write_goals(self, angles: np.ndarray) -> None:
        lo, hi = ANGLE_LIMITS
        goals = {a.id: a.to_ticks(min(max(float(v), lo), hi)) for a, v in zip(self.calibration.actuators, angles)}
        self.bus.sync_write("goal_position", goals)

    def _try_read(self) -> ServoStatus | None:
        """A reading, or None after stopping safely on a bus fault, a servo error or an expired watchdog."""
        try:
            status = self._read()
        except (CommunicationError, ServoFault) as exc:
            self._fault(exc)
            return None
        if status.watchdog_expired and self._torque:
            which = ", ".join(map(str, status.watchdog_expired))
            self._stop("watchdog", f"servo {which} stopped by its bus watchdog (nothing heard from the host for "
                       f"{self._bus_watchdog * BUS_WATCHDOG_UNIT_S:.2f} s), torque released", release=True)
            return None
        return status

    def _try_write(self, angles: np.ndarray) -> bool:
        try:
            self._write_goals(angles)
            return True
        except (CommunicationError, ServoFault) as exc:
            self._fault(exc)
            return False

    def _fault(self, exc: HandplanError) -> None:
        if isinstance(exc, CommunicationError):
            self._bus_dead = True
            who = f"servo {exc.servo_id} stopped answering: " if exc.servo_id is not None else ""
            self._stop("bus", f"{who}{exc}", release=True, say_released=True)
        else:
            self._stop("servo_fault", str(exc), release=True, say_released=True)

    def _stop(self, kind: str, detail: str, release: bool = False, say_released: bool = False) -> None:
        first = self.stop_reason is None
        if first:
            self.stop_reason = StopReason(kind, detail)  # before the release: whoever sees torque off finds it
        if not release:
            return
        self.release()
        released = [i for i in self._ids if i not in self.unreleased]
        if say_released and released:
            detail += f"; torque released on servo {', '.join(map(str, released))}"
        if self.unreleased:
            detail += (f"; release NOT confirmed on servo {', '.join(map(str, self.unreleased))}: its bus "
                       "watchdog stops it but it may still hold torque: power it off or run "
                       f"`handplan hand release --port {self.bus.port_name}`")
        if first:
            self.stop_reason = StopReason(kind, detail)

    def _on_watchdog(self, stalled: float) -> None:
        self._stop("watchdog", f"no observe()/apply() for {stalled:.1f} s, torque released", release=True)

    def _adopt_present_state(self) -> None:
        """Start from what the servos do now: their angles, and torque as it is (watched if on)."""
        status = self._read()
        self._command = np.clip(status.angles, *ANGLE_LIMITS)
        self._torque = any(self.bus.read(i, "torque_enable") == 1 for i in self._ids)


def bus_watchdog_units(watchdog_s: float) -> int:
    """The Bus Watchdog register value (20 ms units, 1..127) for a period of `watchdog_s`."""
    return max(1, min(BUS_WATCHDOG_MAX, math.ceil(float(watchdog_s) / BUS_WATCHDOG_UNIT_S - 1e-9)))


def no_servo_error(bus: ServoBus, ids) -> InputError:
    """The one-line error when none of `ids` answers: with the baud rate they answer at, if any."""
    other = bus.probe_baud(ids[0])
    if other is not None:
        return InputError("baud", None, f"no servo answers at {bus.baud} baud on {bus.port_name}, but servo "
                                          f"{ids[0]} answers at {other}: use --baud {other}")
    return InputError("port", None, f"{bus.port_name}: no servo answers (ids {', '.join(map(str, ids))} at "
                                      f"{bus.baud} baud): check power, cable, port and baud")


def check_servos(bus: ServoBus, calibration: HandCalibration) -> dict[int, int]:
    """Ping the calibration's servos and check they can run the hand; {id: model number}.

    One-line errors for: no servo answering (with the baud rate they do answer
    at, if any), one servo missing, a servo not in a position mode, a servo
    reporting a hardware error.
    """
    ids = calibration.ids
    found = {}
    for i in ids:
        try:
            found[i] = bus.ping(i)
        except CommunicationError:
            continue
    if not found:
        raise no_servo_error(bus, ids)
    missing = [i for i in ids if i not in found]
    if missing:
        k = ids.index(missing[0])
        raise InputError(calibration.source, f"actuators[{k}].id",
                         f"servo {missing[0]} does not answer on {bus.port_name} (servo {next(iter(found))} "
                         "does): check its id and cable")
    for i in ids:
        mode = bus.read(i, "operating_mode", check_alert=False)
        if mode not in POSITION_MODES:
            raise InputError(bus.port_name, f"servo {i}",
                             f"operating mode {mode} ({OPERATING_MODES.get(mode, 'unknown')}); the hand needs "
                             "position mode (3)")
        hw = bus.hardware_status(i)
        if hw:
            fault = ServoFault(i, "open", 0x80, hw)
            raise HandplanError(f"{fault}: power-cycle it or run `handplan hand release --reboot`")
    return found


def open_real_hand(port: str, baud: int = 57600, calibration: str | HandCalibration | None = None,
                   camera: PoseSource | None = None, object_name: str = "cyl35", *,
                   watchdog_s: float = DEFAULT_WATCHDOG_S, retries: int = 2, latency_ms: float = 16.0,
                   guard_exit: bool = True) -> RealHand:
    """Open the port, check every servo, and return a `RealHand` (torque as the servos had it).

    `calibration`: a file path, a loaded `HandCalibration`, or None for the
    default. `camera`: a ready `PoseSource` (the hand closes it), or None for
    servo-only use (columns 0..10 NaN). `guard_exit`: turn SIGTERM/SIGHUP and
    interpreter exit into a release, and start the `ReleaseGuardian` process
    for the exits that run no code (SIGKILL). Nothing moves here.
    """
    cal = calibration if isinstance(calibration, HandCalibration) else load_calibration(calibration)
    if camera is not None and not isinstance(camera, PoseSource):
        raise TypeError(f"camera must be a PoseSource (read(), close()), got {type(camera).__name__}")
    bus = ServoBus(port, baud, retries=retries, latency_ms=latency_ms).open()
    try:
        check_servos(bus, cal)
        return RealHand(bus, cal, camera, object_name, watchdog_s=watchdog_s, guard_exit=guard_exit)
    except BaseException:
        bus.close()
        raise
