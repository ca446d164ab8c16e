"""A bus of emulated Dynamixel XM servos on a pseudo-terminal, driving the pymunk hand.

The host side (dynamixel-sdk through pyserial, as with a USB2Dynamixel) opens
the pty's slave path like any serial port; this end reads Protocol 2.0
instruction packets from the master side and answers with status packets:
ping (also broadcast), read, write, reg write / action, reboot, sync read,
sync write, bulk read, bulk write; a bad instruction CRC gets a CRC-error
status, an unknown instruction an instruction-error status.

What is emulated of the wire:

- baud rate: the emulator reads the line speed the host set on the pty; a
  servo only hears packets sent at its own Baud Rate register's speed (a
  host at the wrong baud gets no answer, as with real servos)
- timing: each status packet leaves after the instruction's and its own
  bytes' time on the wire (10 bits per byte at the line's baud) plus the
  servo's Return Delay Time, servo after servo in a sync read
- the Bus Watchdog: each servo counts the instruction packets it hears (its
  id or broadcast; a dead servo hears none) against a real clock, and stops
  itself as an XM does (`emulated_servo`)
- a starved emulator (a loaded machine) still keeps the servos' motion and
  heat on wall-clock time; the sim steps at most 0.1 s at a time
- not emulated: the USB adapter's latency timer, bit errors on instructions

The hand: actuator k's servo (ids from the calibration) turns encoder ticks
into the sim's normalized actuator angle `phi[k]` through the calibration;
the sim's tendon load comes back as Present Current (load / load_per_unit,
signed by the servo's direction). A hand of d fingers has d servos (the
calibration's actuators: the Model-O's three, `--hand model_o`); its sim is
the calibration's hand, and both must have the same finger count. The object
is held in place (offered, as a person does at the bench) until every side
of the palm has a finger on it and every actuator pulls with half the grasp
load (on a hand whose sides pull unevenly, the Model-O, and once the grasp
has stopped closing: its pair would otherwise push the object across the
palm), then left to the physics (dropped once a side has had no finger on it
for 0.3 s); once dropped and the hand is open again it is
offered anew (`reoffer="auto"`), or only when a collector asks for it
(`reoffer="request"`, `emulator_state.request_reset`: the bench where the
object stays on the table until someone puts it back). `drops` lists the
time (time.monotonic) of every drop: the ground truth a collector's drop
detection is measured against. Without a sim, servos are free: load grows like a spring as
an actuator closes past the open angle.

    with ServoEmulator(ids=(1, 2), baud=57600, sim="cyl35") as emu:
        emu.path                  # "/dev/pts/5": give it to ServoBus / open_real_hand
        emu.servos[1].torque_enabled, emu.state_row()

The sim's RUM row is also published for other processes
(`handplan.emulator.state.emulator_state_provider(emu.path)`).
"""

from __future__ import annotations

import math
import os
import select
import termios
import threading
import time
import tty

import numpy as np

from handplan.sim.hand_params import load_hand
from handplan.sim.planar_hand import PlanarHand
from handplan.errors import InputError
from handplan.hardware.servos import protocol
from handplan.hardware.servos.bus import check_baud
from handplan.hardware.servos.ticks import HandCalibration, load_calibration
from handplan.emulator.servo import EmulatedServo
from handplan.emulator.faults import OVERHEAT_RATE, FaultPlan, parse_faults
from handplan.emulator.state import (
    StatePublisher, read_reset_request, reset_answer_path, reset_request_path, write_reset_answer,
)
from handplan.layout import hand_layout

FREE_STIFFNESS = 500.0  # load units per normalized angle past the open angle (free servos)
OFFER_RELEASE = 0.5  # the object is let go at this fraction of the hand's grasp load on every actuator
#: on a hand whose palm sides pull unevenly (the Model-O's pair against its thumb), the object is let go only
#: once the grasp has stopped closing too (no goal moved for this many grasp periods): let go while the grasp
#: closes on, the pair would push it across the palm; held to the end, it settles where the sim's own grasp
#: leaves it (which holds it until the grasp load is reached)
OFFER_STILL_PERIODS = 1.5
DROP_NO_CONTACT_S = 0.3
REOFFER_OPEN_S = 0.5
REOFFER_MODES = ("auto", "request")
OPEN_MARGIN = 0.02
FAR_MM = 250.0
PUBLISH_EVERY_S = 0.01
MAX_STEP_S = 0.1  # the longest step of the sim and of a servo's motion and heat
MAX_CATCH_UP_S = 10.0  # servos catch up at most this much time after the emulator stalled
RESET_POLL_S = 0.1  # how often the reset request file is read
_IDLE_WAKE_S = 0.005

_TERMIOS_BAUDS = {getattr(termios, f"B{b}"): b
                  for b in (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000)
                  if hasattr(termios, f"B{b}")}


class ServoEmulator:
    """Emulated servos on a fresh pty. `start()` serves in a thread; `serve()` in the caller's."""

    def __init__(self, ids=None, *, baud: int = 57600, sim: str | None = "cyl35", hand=None,
                 calibration: str | HandCalibration | None = None, faults: str | FaultPlan | None = None,
                 seed: int = 0, heating: float = 0.002, cooling: float = 0.02, ambient: float = 30.0,
                 publish_state: bool = True, link: str | None = None, reoffer: str = "auto",
                 reoffer_open_s: float = REOFFER_OPEN_S):
        if reoffer not in REOFFER_MODES:
            raise InputError("reoffer", None, f"expected one of {', '.join(REOFFER_MODES)}, got {reoffer!r}")
        if not 0.0 < reoffer_open_s <= 10.0:
            raise InputError("reoffer_open_s", None, f"expected seconds in (0, 10], got {reoffer_open_s}")
        self.reoffer = reoffer
        #: s the hand stands open before the object is offered again (shorter in tests of what comes after)
        self.reoffer_open_s = float(reoffer_open_s)
        #: time.monotonic() of every drop of the object, in order
        self.drops: list[float] = []
        self._reset_handled = self._reset_wanted = 0
        self._object_hidden_until = 0.0
        self._last_reset_poll = 0.0

        self.calibration = calibration if isinstance(calibration, HandCalibration) else load_calibration(calibration)
        ids = tuple(int(i) for i in (ids or self.calibration.ids))
        if len(set(ids)) != len(ids) or not all(0 <= i <= protocol.MAX_ID for i in ids):
            raise InputError("ids", None, f"expected distinct servo ids 0..252, got {ids}")
        self.baud = check_baud(baud)
        self.faults = faults if isinstance(faults, FaultPlan) else parse_faults(faults)
        self.heating, self.cooling = float(heating), float(cooling)
        self._rng = np.random.default_rng(self.faults.seed if self.faults.seed is not None else seed)
        self._sim_rng = np.random.default_rng(seed)

        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: the slave starts as a raw serial line
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)

        open_ticks = {a.id: a.to_ticks(self.calibration.open_angle) for a in self.calibration.actuators}
        self.servos = {i: EmulatedServo(i, self.baud, open_ticks.get(i, 2048), ambient) for i in ids}

        self.sim_object = sim
        self.params = load_hand(hand or self.calibration.hand)
        if self.params.n_fingers != self.calibration.fingers:
            raise InputError("hand", None, f"{self.params.name} has {self.params.n_fingers} fingers but the calibration "
                                           f"{self.calibration.source} has {self.calibration.fingers} actuators")
        #: the row's columns (the RUM layout on the T42)
        self.layout = hand_layout(self.params.n_fingers)
        # the fingers of each palm side: the object is held while each side has one on it
        self._sides = [np.array([s == side for s in self.params.finger_sides]) for side in (-1.0, 1.0)]
        self._uneven = len({int(side.sum()) for side in self._sides}) > 1
        self._goals, self._goals_moved = None, 0.0  # the servos' goals, and when one last changed
        self._sim = None
        self.phase = "free"
        if sim:
            self._new_sim()
        else:
            self.params = None

        self.lock = threading.RLock()
        self._reader = protocol.PacketReader()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.started = self._last = time.monotonic()
        self._last_publish = 0.0
        self._applied: set[tuple[str, int]] = set()
        self.stats = {"packets": 0, "replies": 0, "lost": 0, "corrupted": 0, "crc_errors": 0}
        self._publisher = StatePublisher(self.path, self.layout.state_dim) if publish_state else None
        self._reset_file = reset_request_path(self.path) if publish_state else None
        self._reset_answer = reset_answer_path(self.path) if publish_state else None
        for stale in (self._reset_file, self._reset_answer):  # from an earlier emulator on this pty
            if stale is not None:
                stale.unlink(missing_ok=True)
        self._link = None
        if link:
            self._make_link(link)
        self._closed = False

    # --- lifecycle --------------------------------------------------------------

    def start(self) -> "ServoEmulator":
        self._thread = threading.Thread(target=self.serve, name="handplan-servo-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    def close(self) -> None:
        if self._closed:
            return
        self.stop()
        self._closed = True
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self._publisher is not None:
            self._publisher.close()
        for path in (self._reset_file, self._reset_answer):
            if path is not None:
                path.unlink(missing_ok=True)
        if self._link is not None:
            try:
                os.unlink(self._link)
            except OSError:
                pass

    def __enter__(self) -> "ServoEmulator":
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _make_link(self, link: str) -> None:
        if os.path.islink(link):
            os.unlink(link)
        elif os.path.exists(link):
            raise InputError("link", None, f"{link} exists and is not a symlink")
        os.symlink(self.path, link)
        self._link = link

    # --- serving ------------------------------------------------------------------

    def serve(self, duration: float | None = None) -> None:
        """Answer packets until `stop()` (or for `duration` seconds)."""
        end = None if duration is None else time.monotonic() + duration
        while not self._stop.is_set() and (end is None or time.monotonic() < end):
            try:
                ready, _, _ = select.select([self._master], [], [], _IDLE_WAKE_S)
            except (OSError, ValueError):
                return  # closed under us
            outgoing = []
            with self.lock:
                now = time.monotonic()
                packets, baud = [], None
                if ready:
                    try:
                        data = os.read(self._master, 4096)
                    except (BlockingIOError, InterruptedError):
                        data = b""
                    except OSError:
                        return
                    if data:
                        baud = self.line_baud()
                        packets = self._reader.feed(data)
                        # heard before the world moves on: a starved emulator must not trip a watchdog
                        # that packets already waiting on the line would have fed
                        self._heard(packets, baud, now)
                self._advance(now)
                for pkt in packets:
                    self.stats["packets"] += 1
                    replies = self._handle(pkt, baud)
                    if replies and baud:
                        outgoing.append((now, baud, 10 + len(pkt.params), replies))
            for item in outgoing:
                self._send(*item)

    def line_baud(self) -> int | None:
        """The baud rate the host set on the pty (None if not a standard rate)."""
        try:
            return _TERMIOS_BAUDS.get(termios.tcgetattr(self._master)[4])
        except termios.error:
            return self.baud

    def _send(self, t_rx: float, baud: int, request_bytes: int, replies) -> None:
        byte_s = 10.0 / baud
        t = t_rx + request_bytes * byte_s
        for servo, packet in replies:
            t += servo.get("return_delay_time") * 2e-6 + len(packet) * byte_s
            delay = t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if self.faults.lost and self._rng.random() < self.faults.lost:
                self.stats["lost"] += 1
                continue
            if self.faults.crc and self._rng.random() < self.faults.crc:
                packet = packet[:-1] + bytes([packet[-1] ^ 0x5A])
                self.stats["corrupted"] += 1
            try:
                os.write(self._master, packet)
                self.stats["replies"] += 1
            except (BlockingIOError, OSError):
                pass  # nobody reads the line: the bytes are lost, as on a real bus

    def _heard(self, packets, baud: int | None, now: float) -> None:
        """Feed the Bus Watchdog of each servo an instruction packet is for (its id, or broadcast)."""
        for pkt in packets:
            if pkt.instruction == protocol.STATUS or not pkt.crc_ok:
                continue
            for s in self.servos.values():
                if not s.dead and s.baud == baud and pkt.servo_id in (s.id, protocol.BROADCAST_ID):
                    s.heard(now)

    # --- packets -----------------------------------------------------------------

    def _handle(self, pkt: protocol.Packet, baud: int | None) -> list[tuple[EmulatedServo, bytes]]:
        if pkt.instruction == protocol.STATUS:
            return []
        listening = {s.id: s for s in self.servos.values() if not s.dead and s.baud == baud}
        pid, ins, p = pkt.servo_id, pkt.instruction, pkt.params
        broadcast = pid == protocol.BROADCAST_ID
        if not pkt.crc_ok:
            self.stats["crc_errors"] += 1
            s = listening.get(pid)
            return [(s, protocol.build_status(pid, s.error_byte(protocol.ERR_CRC)))] if s else []
        targets = sorted(listening.values(), key=lambda s: s.id) if broadcast else (
            [listening[pid]] if pid in listening else [])
        out: list[tuple[EmulatedServo, bytes]] = []

        def status(s: EmulatedServo, error: int = 0, data: bytes = b"", kind: str = "write"):
            level = s.get("status_return_level")
            if kind == "ping" or (kind == "read" and level >= 1) or level >= 2:
                out.append((s, protocol.build_status(s.id, s.error_byte(error), data)))

        if ins == protocol.PING:
            for s in targets:
                status(s, 0, s.get("model_number").to_bytes(2, "little") + bytes([s.get("firmware_version")]), "ping")
        elif ins == protocol.READ:
            for s in ([] if broadcast else targets):
                if len(p) != 4:
                    status(s, protocol.ERR_DATA_LENGTH, kind="read")
                    continue
                err, data = s.read(_u16(p, 0), _u16(p, 2))
                status(s, err, data, "read")
        elif ins in (protocol.WRITE, protocol.REG_WRITE):
            for s in targets:
                if len(p) < 3:
                    err = protocol.ERR_DATA_LENGTH
                elif ins == protocol.WRITE:
                    err = s.write(_u16(p, 0), p[2:])
                else:
                    err = s.register_write(_u16(p, 0), p[2:])
                if not broadcast:
                    status(s, err)
        elif ins == protocol.ACTION:
            for s in targets:
                err = s.action()
                if not broadcast:
                    status(s, err)
        elif ins == protocol.REBOOT:
            for s in targets:
                if not broadcast:
                    status(s)
                s.reboot()
        elif ins == protocol.SYNC_READ and broadcast and len(p) >= 4:
            addr, n = _u16(p, 0), _u16(p, 2)
            for i in p[4:]:
                if (s := listening.get(i)) is not None:
                    err, data = s.read(addr, n)
                    status(s, err, data, "read")
        elif ins == protocol.SYNC_WRITE and broadcast and len(p) >= 4:
            addr, n = _u16(p, 0), _u16(p, 2)
            for j in range(4, len(p) - n, 1 + n):
                s = listening.get(p[j])
                if s is not None:
                    s.write(addr, p[j + 1: j + 1 + n])
        elif ins == protocol.BULK_READ and broadcast:
            for j in range(0, len(p) - 4, 5):
                if (s := listening.get(p[j])) is not None:
                    err, data = s.read(_u16(p, j + 1), _u16(p, j + 3))
                    status(s, err, data, "read")
        elif ins == protocol.BULK_WRITE and broadcast:
            j = 0
            while j + 5 <= len(p):
                n = _u16(p, j + 3)
                if (s := listening.get(p[j])) is not None:
                    s.write(_u16(p, j + 1), p[j + 5: j + 5 + n])
                j += 5 + n
        elif not broadcast:
            for s in targets:
                status(s, protocol.ERR_INSTRUCTION)
        return out

    # --- the world ---------------------------------------------------------------------

    def _advance(self, now: float) -> None:
        elapsed = min(now - self._last, MAX_CATCH_UP_S)
        if elapsed <= 0:
            return
        self._last = now
        self._timed_faults(now - self.started)
        for s in self.servos.values():
            s.check_bus_watchdog(now)  # a dead servo too: cut off from the host, it still counts
        self._mechanics(min(elapsed, MAX_STEP_S))
        # servos keep wall-clock time (motion, heat) even when this process was starved of the CPU
        steps = math.ceil(elapsed / MAX_STEP_S)
        for s in self.servos.values():
            for _ in range(steps):
                s.update(elapsed / steps, self.heating, self.cooling)
        if self._publisher is not None and now - self._last_publish >= PUBLISH_EVERY_S:
            row = self._row()
            if now < self._object_hidden_until:
                row[0:3] = np.nan  # the object out of the camera's view
            self._publisher.publish(row)
            self._last_publish = now
        if self._reset_file is not None and now - self._last_reset_poll >= RESET_POLL_S:
            self._last_reset_poll = now
            self._reset_wanted = max(self._reset_wanted, read_reset_request(self._reset_file))

    def _timed_faults(self, elapsed: float) -> None:
        for kind, plan in (("dead", self.faults.dead), ("overheat", self.faults.overheat)):
            for sid, at in plan.items():
                if elapsed >= at and (kind, sid) not in self._applied and sid in self.servos:
                    self._applied.add((kind, sid))
                    if kind == "dead":
                        self.servos[sid].dead = True
                    else:
                        self.servos[sid].extra_heating = OVERHEAT_RATE

    def _actuators(self):
        by_id = {s.id: s for s in self.servos.values()}
        return [(k, a, by_id.get(a.id)) for k, a in enumerate(self.calibration.actuators)]

    def _mechanics(self, dt: float) -> None:
        cal = self.calibration
        acts = self._actuators()
        if self._sim is None:
            for _, a, s in acts:
                if s is not None:
                    load = FREE_STIFFNESS * max(0.0, a.to_angle(s.position) - cal.open_angle)
                    s.current = a.direction * load / cal.load_per_unit
            return
        sim = self._sim
        for k, a, s in acts:
            if s is None:
                continue
            angle = a.to_angle(s.position)
            sim.phi[k] = angle
            # torque off: the finger springs pull a taut tendon (and the horn) back to the open angle
            s.backdrive_target = a.to_ticks(cal.open_angle) if angle > cal.open_angle else None
        sim.advance(dt)
        loads = sim.loads()
        for k, a, s in acts:
            if s is not None:
                s.current = a.direction * abs(loads[k]) / cal.load_per_unit
        self._object(dt, sim, loads, acts)

    def _new_sim(self) -> None:
        self._sim = PlanarHand(self.sim_object, self.params, seed=None)
        for k, a, s in self._actuators():
            if s is not None:
                self._sim.phi[k] = a.to_angle(s.position)
        self._sim.offer_object(self._sim_rng.uniform(-1.5, 1.5, size=2))
        self.phase = "offered"
        self._no_contact = 0.0
        self._open_for = 0.0

    def _held_on_every_side(self, touching: np.ndarray) -> bool:
        """A finger of each palm side on the object (the T42's: both fingers)."""
        return all(touching[side].any() for side in self._sides)

    def _object(self, dt: float, sim, loads: np.ndarray, acts) -> None:
        touching = sim.contacts()
        if self.phase == "offered":
            if self._reset_requested():
                self._answer_resets()  # the object is already there
            if self._held_on_every_side(touching) and np.all(np.abs(loads) >= OFFER_RELEASE * self.params.grasp_load) \
                    and self._grasp_closed(acts):
                sim.let_go()
                self.phase = "held"
                self._no_contact = 0.0
            return
        if self.phase == "held":
            self._no_contact = 0.0 if self._held_on_every_side(touching) else self._no_contact + dt
            cx, cy = self.params.palm_center
            pos = sim.body.position
            far = np.hypot(pos.x - cx, pos.y - cy) > FAR_MM
            if far or self._no_contact > DROP_NO_CONTACT_S:
                self.phase = "dropped"
                self.drops.append(time.monotonic())
            if not self._reset_requested():
                return
        # offer the object again once the hand has stood open for a moment (dropped, or asked to)
        is_open = all(a.to_angle(s.position) <= self.calibration.open_angle + OPEN_MARGIN
                      for _, a, s in acts if s is not None)
        self._open_for = self._open_for + dt if is_open else 0.0
        if self._open_for >= self.reoffer_open_s and (self.reoffer == "auto" or self._reset_requested()):
            self._new_sim()
            self._answer_resets()

    def _grasp_closed(self, acts) -> bool:
        """True unless the hand's sides pull unevenly and a servo's goal moved within the last
        `OFFER_STILL_PERIODS` grasp periods (the grasp still closing)."""
        if not self._uneven:
            return True
        now = time.monotonic()
        goals = tuple(s.get("goal_position") for _, _, s in acts if s is not None)
        if goals != self._goals:
            self._goals, self._goals_moved = goals, now
            return False
        return now - self._goals_moved >= OFFER_STILL_PERIODS * self.calibration.grasp_period

    def _answer_resets(self) -> None:
        self._reset_handled = self._reset_wanted
        if self._reset_answer is not None and self._reset_handled:
            write_reset_answer(self._reset_answer, self._reset_handled)

    def _reset_requested(self) -> bool:
        return self._reset_wanted > self._reset_handled

    def _row(self) -> np.ndarray:
        if self._sim is not None:
            return self._sim.observe()
        layout = self.layout
        row = np.full(layout.state_dim, np.nan)
        signs = self.calibration.load_signs
        for k, a, s in self._actuators():
            if s is not None:
                row[layout.loads.start + k] = signs[k] * a.direction * s.current * self.calibration.load_per_unit
                if layout.actuator_angles is not None:
                    row[layout.actuator_angles.start + k] = a.to_angle(s.position)
        return row

    # --- inspection and test hooks -------------------------------------------------------

    def state_row(self) -> np.ndarray:
        """The hand's row now ((13,) RUM on the T42; sim mode; loads (and angles) only for free servos)."""
        with self.lock:
            return self._row()

    @property
    def sim(self):
        return self._sim

    def servo(self, servo_id: int) -> EmulatedServo:
        for s in self.servos.values():
            if s.id == servo_id:
                return s
        raise KeyError(f"no emulated servo with id {servo_id}")

    def set_temperature(self, servo_id: int, celsius: float) -> None:
        with self.lock:
            self.servo(servo_id).temperature = float(celsius)
            self.servo(servo_id).update(0.0, 0.0, 0.0)

    def set_load(self, servo_id: int, current: float | None) -> None:
        """Force a servo's Present Current (None: back to the mechanics)."""
        with self.lock:
            self.servo(servo_id).load_override = current
            self.servo(servo_id).update(0.0, 0.0, 0.0)

    def hide_object(self, seconds: float) -> None:
        """The published row shows no object for `seconds`: a synthetic camera loses its marker."""
        with self.lock:
            self._object_hidden_until = time.monotonic() + float(seconds)

    def kill(self, servo_id: int) -> None:
        """The servo stops answering and obeying (a cut cable)."""
        with self.lock:
            self.servo(servo_id).dead = True

    def revive(self, servo_id: int) -> None:
        with self.lock:
            self.servo(servo_id).dead = False


def _u16(p: bytes, i: int) -> int:
    return p[i] | (p[i + 1] << 8)
