"""The servo calibration procedure (`handplan hand calibrate`): each finger moved by hand to its
ends with torque off, the encoder ticks read there, and the hand's calibration made from them.

    opened, closed = read_ends_by_hand(bus, ids, ask)
    cal = calibration_from_ends(base, ids, opened, closed)

`ask(prompt)` returns once the person has moved the finger (the command waits for Enter); the
ticks can also be given directly (`--open-ticks`, `--closed-ticks`), skipping the reading.
"""

from __future__ import annotations

from typing import Callable, Sequence

from handplan.errors import InputError
from handplan.hardware.servos.bus import CommunicationError, ServoBus
from handplan.hardware.servos.ticks import MIN_SPAN, HandCalibration, calibration_from_dict
from handplan.hardware.real_hand import no_servo_error
from handplan.sim.hand_params import load_hand

#: the finger each of the T42's actuators drives, in the RUM order
FINGER_SIDES = ("+x", "-x")


def finger_names(hand: str = "blue") -> list[str]:
    """What each actuator's finger is called at the bench, in actuator order: its palm side (the T42's
    "+x", "-x"), numbered where a side has more than one (the Model-O's "+x", "-x 1", "-x 2")."""
    params = load_hand(hand)
    sides = [params.finger_sides[f] for f in params.actuator_fingers]
    names = []
    for k, side in enumerate(sides):
        label = "+x" if side > 0 else "-x"
        same = [j for j, o in enumerate(sides) if o == side]
        names.append(label if len(same) == 1 else f"{label} {same.index(k) + 1}")
    return names


def read_ends_by_hand(bus: ServoBus, ids: Sequence[int], ask: Callable[[str], None],
                      say: Callable[[str], None] = lambda line: None,
                      hand: str = "blue") -> tuple[list[int], list[int]]:
    """The encoder ticks of each actuator fully open (tendon slack) and fully closed, read after
    `ask` tells the person to move its finger there by hand (torque is released first). `hand`: the
    sim preset the hand resembles (names its fingers in the prompts)."""
    names = finger_names(hand)
    if len(names) != len(ids):
        raise InputError("ids", None, f"the hand {hand} has {len(names)} actuators, got {len(ids)} ids")
    for i in ids:
        try:
            bus.ping(i)
        except CommunicationError:
            raise no_servo_error(bus, ids) if i == ids[0] else InputError(
                "ids", None, f"servo {i} does not answer on {bus.port_name}") from None
    bus.torque_off(ids)  # so the fingers can be moved by hand
    opened, closed = [0] * len(ids), [0] * len(ids)
    for k, i in enumerate(ids):
        for label, store in (("OPEN (tendon slack)", opened), ("CLOSED (fully flexed)", closed)):
            ask(f"actuator {k + 1} (servo {i}, the {names[k]} finger): move it fully {label}, "
                "then press Enter ")
            store[k] = bus.read(i, "present_position", check_alert=False)
            say(f"  servo {i}: {store[k]} ticks")
    return opened, closed


def calibration_from_ends(base: HandCalibration, ids: Sequence[int], opened: Sequence[int],
                          closed: Sequence[int], source: str = "calibrate") -> HandCalibration:
    """`base` with its actuators set from each one's open and closed ticks (the direction is the
    way closing turns the servo)."""
    actuators = []
    for k, i in enumerate(ids):
        span = abs(closed[k] - opened[k])
        if span < MIN_SPAN:
            raise InputError(source, f"actuator {k + 1}", f"open ({opened[k]}) and closed ({closed[k]}) "
                             f"are only {span} ticks apart: did the finger move?")
        actuators.append({"id": i, "direction": 1 if closed[k] > opened[k] else -1,
                          "min_ticks": min(opened[k], closed[k]), "max_ticks": max(opened[k], closed[k])})
    data = base.to_dict()
    data["actuators"] = actuators
    return calibration_from_dict(data, source)
