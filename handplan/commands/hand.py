"""Bench utilities for a real hand's servos (the Model T42's two, the Model-O's three: --hand model_o),
and a servo emulator to try them on.

subcommands:
  emulate    serve emulated XM servos (Protocol 2.0) on a new pseudo-terminal; its path is
             the first line on stdout; runs the pymunk hand behind them (--sim OBJ, or none)
  ping       which servos answer (model, firmware); suggests the baud rate if none does
  status     positions (ticks, normalized angle), loads, temperatures, torque, errors, bus watchdog
  calibrate  record each finger's open and closed encoder ticks into a calibration file
  release    torque off on every servo (--reboot also clears hardware errors)

fault injection (emulate --faults, comma-separated):
  lost=P          drop each status packet with probability P
  crc=P           corrupt each status packet's CRC with probability P
  dead=ID[@T]     servo ID stops answering T s after start (dead=2@5s)
  overheat=ID[@T] servo ID heats by 3 °C/s from T s on, up to its 80 °C limit
  seed=N          seed of the dice

examples:
  handplan hand emulate --ids 1,2 --sim cyl35 &          # prints e.g. /dev/pts/4
  handplan hand emulate --baud 1000000 --faults lost=0.05,dead=2@30s --link /tmp/ttyT42
  handplan hand emulate --reoffer request &              # the object waits for `collect --real --reset emulator`
  handplan hand emulate --hand model_o &                 # a Model-O: servos 1, 2, 3 (thumb, front, back finger)
  handplan hand ping --port /dev/ttyUSB0 --json
  handplan hand status --port /dev/pts/4 --watch 0.5
  handplan hand status --port /dev/pts/4 --hand model_o
  handplan hand calibrate --port /dev/ttyUSB0 --out my_t42.yaml
  handplan hand calibrate --open-ticks 400,3700 --closed-ticks 3700,400 --out my_t42.yaml
  handplan hand calibrate --hand model_o --port /dev/ttyUSB0 --out my_model_o.yaml
  handplan hand release --port /dev/ttyUSB0 --reboot
  handplan track scenarios/cyl35_pocket.yaml --real --port /dev/pts/4 --camera synthetic
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from handplan.argtypes import MAX_BAUD, count, number, seed
from handplan.errors import InputError
from handplan.objects import get_object
from handplan.outputs import check_link, check_output, quiet_stdout, save_or_keep

_FAULT_HELP = __doc__[__doc__.index("fault injection"):__doc__.index("examples:")].rstrip()

# the hardware stack (servo bus, emulator, real hand: about 45 ms) is imported by the functions that use it:
# `handplan --help` builds every command's parser (see handplan.commands)

NAME = "hand"
HELP = "real-hand bench utilities: emulate, ping, status, calibrate, release"


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="hand_command", metavar="SUBCOMMAND", required=True)

    e = sub.add_parser("emulate", help="emulated servos on a pseudo-terminal (path printed first)",
                       description="Serve emulated Dynamixel XM servos on a new pseudo-terminal until stopped "
                                   "(Ctrl-C, SIGTERM). The pty path is the first line on stdout.",
                       epilog=_FAULT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("--ids", help="servo ids (default: the calibration's, 1,2; a Model-O's 1,2,3)")
    e.add_argument("--baud", type=count(1, MAX_BAUD), default=57600, metavar="N", help="the servos' baud rate (default 57600)")
    e.add_argument("--sim", default="cyl35", help="object the simulated hand holds, or 'none' for free servos")
    e.add_argument("--hand", help="hand preset or YAML for the sim (default: the calibration's, blue; model_o: "
                                  "three servos, with the Model-O's calibration unless --calibration)")
    e.add_argument("--calibration", help="calibration file mapping ticks to the sim's angles (default: the "
                                         "preset of the hand's finger count)")
    e.add_argument("--faults", help="faults to inject, e.g. lost=0.1,crc=0.05,dead=2@5s,overheat=1")
    e.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the simulated hand (default 0)")
    e.add_argument("--link", help="also make this symlink to the pty (e.g. /tmp/ttyT42)")
    e.add_argument("--reoffer", choices=("auto", "request"), default="auto",
                   help="after a drop, offer the object again by itself once the hand is open (auto, default), "
                        "or only when `collect --real --reset emulator` asks (request)")
    e.add_argument("--duration", type=number(above=0), metavar="S", help="stop after S seconds")
    e.add_argument("--json", action="store_true", help="print a JSON summary when stopped")

    for name, help_, desc in (
        ("ping", "which servos answer", "Ping the hand's servos; report model and firmware."),
        ("status", "positions, loads, temperatures", "Read the servos' state once (or every --watch s)."),
        ("release", "torque off", "Release torque on the hand's servos (optionally reboot them first)."),
        ("calibrate", "write a calibration file", "Record each finger's open and closed encoder positions."),
    ):
        s = sub.add_parser(name, help=help_, description=desc)
        s.add_argument("--port", help="serial port, e.g. /dev/ttyUSB0 or the emulator's /dev/pts/N")
        s.add_argument("--baud", type=count(1, MAX_BAUD), default=57600, metavar="N", help="baud rate (default 57600)")
        s.add_argument("--ids", help="servo ids, comma-separated (default: the calibration's)")
        s.add_argument("--hand", help="the hand (a preset or YAML): its packaged calibration, when no calibration "
                                      "is given (model_o: three servos; default: the T42's two)")
        s.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
        if name == "calibrate":
            s.add_argument("--from", dest="base", metavar="FILE",
                           help="calibration to start from (λ, grasp settings, the servo count; default: the "
                                "--hand's preset)")
            s.add_argument("--out", required=True, help="calibration file to write")
            s.add_argument("--open-ticks", metavar="A1,A2[,A3]",
                           help="open positions, one per actuator (no prompts; with --closed-ticks)")
            s.add_argument("--closed-ticks", metavar="A1,A2[,A3]", help="closed positions (no prompts)")
        else:
            s.add_argument("--calibration", help="calibration file (servo ids and tick mapping; default preset)")
        if name == "status":
            s.add_argument("--watch", type=number(above=0), metavar="S", help="repeat every S seconds until Ctrl-C")
        if name == "release":
            s.add_argument("--reboot", action="store_true", help="reboot the servos (clears hardware errors)")


def run(args) -> int:
    return {"emulate": _emulate, "ping": _ping, "status": _status, "calibrate": _calibrate,
            "release": _release}[args.hand_command](args)


# --- shared ----------------------------------------------------------------------------


def _ids(text: str | None, flag: str = "--ids") -> tuple[int, ...] | None:
    if not text:
        return None
    try:
        ids = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise InputError(flag, None, f"expected comma-separated servo ids, got {text!r}") from None
    if not ids or len(set(ids)) != len(ids) or not all(0 <= i <= 252 for i in ids):
        raise InputError(flag, None, f"expected distinct servo ids 0..252, got {text!r}")
    return ids


def _calibration(path, hand=None, flag: str = "--calibration"):
    """The calibration file given, else the packaged one of `hand`'s finger count (the T42's without one)."""
    from handplan.hardware.servos.ticks import calibration_for

    return calibration_for(path, hand, flag)


def _open_bus(args):
    from handplan.hardware.servos.bus import ServoBus

    if not args.port:
        raise InputError("--port", None, "required (e.g. /dev/ttyUSB0, or the path `handplan hand emulate` printed)")
    return ServoBus(args.port, args.baud).open()


def _emit(args, summary: dict, lines: list[str]) -> None:
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    else:
        for line in lines:
            print(line)


# --- emulate ------------------------------------------------------------------------------


def _emulate(args) -> int:
    from handplan.emulator.server import ServoEmulator
    from handplan.emulator.faults import parse_faults

    sim = None if str(args.sim).lower() in ("none", "off", "") else args.sim
    if sim is not None:
        get_object(sim)  # an unknown object is a one-line error before the pty exists
    calibration = _calibration(args.calibration, args.hand)
    ids = _ids(args.ids) or calibration.ids
    faults = parse_faults(args.faults)
    for kind in ("dead", "overheat"):
        stray = sorted(set(getattr(faults, kind)) - set(ids))
        if stray:
            raise InputError("--faults", f"{kind}={stray[0]}", f"no servo {stray[0]} is emulated (servos "
                                                              f"{', '.join(map(str, ids))})")
    if args.link:
        check_link(args.link, "--link")
    emu = ServoEmulator(ids, baud=args.baud, sim=sim, hand=args.hand, calibration=calibration,
                        faults=faults, seed=args.seed, link=args.link, reoffer=args.reoffer)
    def on_signal(signum, frame):
        emu.stop()  # serve() returns at its next wake-up

    previous = signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    try:
        print(emu.path, flush=True)
        ids = ", ".join(str(s.id) for s in emu.servos.values())
        print(f"emulating servos {ids} at {args.baud} baud on {emu.path}"
              + (f" (sim: {sim})" if sim else " (free servos)") + "; Ctrl-C to stop", file=sys.stderr)
        try:
            emu.serve(args.duration)
        except KeyboardInterrupt:
            pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        emu.close()
    summary = {"port": emu.path, "seconds": round(time.monotonic() - t0, 3), **emu.stats}
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(f"stopped after {summary['seconds']:.1f} s: {emu.stats['packets']} packets, "
              f"{emu.stats['replies']} replies", file=sys.stderr)
    return 0


# --- ping ------------------------------------------------------------------------------------


def _ping(args) -> int:
    from handplan.hardware.servos.bus import CommunicationError
    from handplan.hardware.servos.control_table import MODEL_NAMES
    from handplan.hardware.real_hand import no_servo_error

    ids = _ids(args.ids) or _calibration(args.calibration, args.hand).ids
    with _open_bus(args) as bus:
        found = []
        for i in ids:
            try:
                model = bus.ping(i)
            except CommunicationError:
                continue
            found.append({"id": i, "model": model, "model_name": MODEL_NAMES.get(model, "unknown"),
                          "firmware": bus.read(i, "firmware_version", check_alert=False)})
        if not found:
            raise no_servo_error(bus, ids)
    missing = [i for i in ids if i not in {f["id"] for f in found}]
    summary = {"port": args.port, "baud": args.baud, "servos": found, "missing": missing}
    _emit(args, summary, [f"servo {f['id']}: {f['model_name']} (model {f['model']}), firmware {f['firmware']}"
                          for f in found])
    if missing:
        raise InputError("--ids", None, f"servo {', '.join(map(str, missing))} does not answer on {args.port} "
                                        f"at {args.baud} baud")
    return 0


# --- status ------------------------------------------------------------------------------------


def _read_status(bus, cal, ids) -> list[dict]:
    from handplan.hardware.servos.bus import CommunicationError
    from handplan.hardware.servos.control_table import BUS_WATCHDOG_ERROR, BUS_WATCHDOG_UNIT_S, hardware_error_names
    from handplan.hardware.real_hand import TICK_BLOCK

    acts = {a.id: (k, a) for k, a in enumerate(cal.actuators)}
    rows = []
    for i in ids:
        try:
            reg = bus.read_block(i, *TICK_BLOCK, check_alert=False)
            torque = bus.read(i, "torque_enable", check_alert=False)
            hw = bus.hardware_status(i)
            watchdog = bus.read(i, "bus_watchdog", check_alert=False)
        except CommunicationError:
            rows.append({"id": i, "answered": False})
            continue
        row = {"id": i, "answered": True, "torque": bool(torque), "ticks": reg["present_position"],
               "current": reg["present_current"], "temperature": reg["present_temperature"],
               "voltage": reg["present_input_voltage"] / 10.0, "hardware_errors": hardware_error_names(hw),
               # the servo's Bus Watchdog: seconds armed, 0 off, or expired (it stopped the servo)
               "bus_watchdog": "expired" if watchdog == BUS_WATCHDOG_ERROR else round(watchdog * BUS_WATCHDOG_UNIT_S, 2)}
        if i in acts:
            k, a = acts[i]
            row["actuator"] = k + 1
            row["angle"] = round(a.to_angle(reg["present_position"]), 4)
            row["load"] = round(cal.load_signs[k] * a.direction * reg["present_current"] * cal.load_per_unit, 1)
        rows.append(row)
    return rows


def _status_lines(rows) -> list[str]:
    lines = [f"{'servo':>5} {'act':>3} {'torque':>6} {'ticks':>6} {'angle':>6} {'load':>7} {'temp':>5}  errors"]
    for r in rows:
        if not r["answered"]:
            lines.append(f"{r['id']:>5}   no answer")
            continue
        angle = f"{r['angle']:.3f}" if "angle" in r else "-"
        load = f"{r['load']:.0f}" if "load" in r else f"({r['current']})"
        errors = r["hardware_errors"] + (["bus watchdog expired (stopped; write 0 or reset)"]
                                         if r["bus_watchdog"] == "expired" else [])
        lines.append(f"{r['id']:>5} {r.get('actuator', '-'):>3} {'on' if r['torque'] else 'off':>6} {r['ticks']:>6} "
                     f"{angle:>6} {load:>7} {r['temperature']:>4}C  {', '.join(errors) or '-'}")
    return lines


def _status(args) -> int:
    from handplan.hardware.real_hand import no_servo_error

    cal = _calibration(args.calibration, args.hand)
    ids = _ids(args.ids) or cal.ids
    with _open_bus(args) as bus:
        try:
            while True:
                rows = _read_status(bus, cal, ids)
                if not any(r["answered"] for r in rows):
                    raise no_servo_error(bus, ids)
                _emit(args, {"port": args.port, "baud": args.baud, "servos": rows}, _status_lines(rows))
                if args.watch is None:
                    break
                sys.stdout.flush()
                time.sleep(args.watch)
        except KeyboardInterrupt:
            return 0
        except BrokenPipeError:
            quiet_stdout()  # the reader left (`| head`): stop quietly; status never changes torque
            return 0
    missing = [r["id"] for r in rows if not r["answered"]]
    if missing:
        raise InputError("--ids", None, f"servo {', '.join(map(str, missing))} does not answer on {args.port}")
    return 0


# --- release -------------------------------------------------------------------------------------


def _release(args) -> int:
    from handplan.hardware.servos.bus import CommunicationError
    from handplan.hardware.real_hand import no_servo_error

    ids = _ids(args.ids) or _calibration(args.calibration, args.hand).ids
    with _open_bus(args) as bus:
        rebooted = []
        if args.reboot:
            for i in ids:
                try:
                    bus.reboot(i)
                    rebooted.append(i)
                except CommunicationError:
                    pass
            time.sleep(0.1)  # a rebooting servo answers again after a moment
        confirmed = bus.torque_off(ids)
        if not confirmed and not rebooted:
            raise no_servo_error(bus, ids)
    summary = {"port": args.port, "released": confirmed, "rebooted": rebooted,
               "unconfirmed": [i for i in ids if i not in confirmed]}
    _emit(args, summary, [f"servo {i}: torque off" for i in confirmed]
          + [f"servo {i}: rebooted" for i in rebooted])
    if summary["unconfirmed"]:
        raise InputError("--ids", None, f"servo {', '.join(map(str, summary['unconfirmed']))}: release not "
                                        "confirmed (no answer); a broadcast torque-off was sent")
    return 0


# --- calibrate ------------------------------------------------------------------------------------


def _ticks(text: str, flag: str, n: int = 2) -> tuple[int, ...]:
    """n encoder positions, one per actuator."""
    count = "two" if n == 2 else str(n)
    example = ",".join(["400", "3700", "3700"][:n] + ["400"] * max(0, n - 3))
    try:
        vals = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise InputError(flag, None, f"expected {count} encoder positions like {example}, got {text!r}") from None
    if len(vals) != n or not all(0 <= v <= 4095 for v in vals):
        raise InputError(flag, None, f"expected {count} encoder positions 0..4095, got {text!r}")
    return vals


def _ask(prompt: str) -> None:
    print(prompt, end="", file=sys.stderr, flush=True)
    if sys.stdin.readline() == "":
        raise InputError("stdin", None, "no answer (end of input): run calibrate at a terminal, or pass "
                                        "--open-ticks and --closed-ticks")


def _calibrate(args) -> int:
    from handplan.hardware.servos.ticks import save_calibration
    from handplan.hardware.find_ticks import calibration_from_ends, read_ends_by_hand

    check_output(args.out)  # before the fingers are moved by hand, not after
    base = _calibration(args.base, args.hand, "--from")
    ids = _ids(args.ids) or base.ids
    if len(ids) != base.fingers:
        count = "two" if base.fingers == 2 else str(base.fingers)
        raise InputError("--ids", None, f"the hand has {count} actuators: give {count} ids")
    if (args.open_ticks is None) != (args.closed_ticks is None):
        raise InputError("--open-ticks" if args.open_ticks is None else "--closed-ticks", None,
                         "give both --open-ticks and --closed-ticks, or neither (interactive)")
    if args.open_ticks is not None:
        opened = _ticks(args.open_ticks, "--open-ticks", base.fingers)
        closed = _ticks(args.closed_ticks, "--closed-ticks", base.fingers)
    else:
        with _open_bus(args) as bus:
            opened, closed = read_ends_by_hand(bus, ids, _ask, lambda line: print(line, file=sys.stderr),
                                               hand=base.hand)
    cal = calibration_from_ends(base, ids, opened, closed)
    path = save_or_keep(args.out, lambda p: save_calibration(cal, p))
    actuators = [cal.to_dict()["actuators"][k] for k in range(len(ids))]
    summary = {"out": str(path), "actuators": actuators}
    _emit(args, summary, [f"actuator {k + 1}: servo {a['id']}, direction {a['direction']:+d}, ticks "
                          f"{a['min_ticks']}..{a['max_ticks']}" for k, a in enumerate(actuators)]
          + [f"wrote {path}"])
    return 0
