"""Fault injection for the servo emulator: what goes wrong, and when.

Syntax (comma-separated, for `handplan hand emulate --faults`):

    lost=P          each status packet is not sent with probability P (0..1)
    crc=P           each status packet's CRC is corrupted with probability P
    dead=ID[@T]     servo ID stops answering (and obeying) T seconds after start (default 0)
    overheat=ID[@T] servo ID heats by 3 °C/s from T seconds on, up to its temperature limit
    seed=N          seed of the lost/crc dice

e.g. ``lost=0.1,crc=0.05,dead=2@5s,overheat=1``. `dead` and `overheat` may
repeat for several servos.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from handplan.errors import InputError, short_repr

OVERHEAT_RATE = 3.0  # °C/s


@dataclass
class FaultPlan:
    lost: float = 0.0
    crc: float = 0.0
    dead: dict[int, float] = field(default_factory=dict)  # servo id -> seconds after start
    overheat: dict[int, float] = field(default_factory=dict)
    seed: int | None = None

    @property
    def any(self) -> bool:
        return bool(self.lost or self.crc or self.dead or self.overheat)


def parse_faults(text: str | None, source: str = "faults") -> FaultPlan:
    plan = FaultPlan()
    if not text:
        return plan
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not value:
            raise InputError(source, item, "expected key=value (lost=P, crc=P, dead=ID[@T], overheat=ID[@T], seed=N)")
        if key in ("lost", "crc"):
            p = _float(value, source, item)
            if not 0.0 <= p <= 1.0:
                raise InputError(source, item, f"a probability must be in 0..1, got {p}")
            setattr(plan, key, p)
        elif key in ("dead", "overheat"):
            ident, _, when = value.partition("@")
            servo = _int(ident, source, item)
            t = _float(when.rstrip("s"), source, item) if when else 0.0
            if t < 0:
                raise InputError(source, item, "the time must be >= 0 s")
            getattr(plan, key)[servo] = t
        elif key == "seed":
            plan.seed = _int(value, source, item)
            if not 0 <= plan.seed < 2**32:
                raise InputError(source, item, f"a seed must be in 0..{2**32 - 1}")
        else:
            raise InputError(source, item, f"unknown fault {key!r}; expected lost, crc, dead, overheat, seed")
    return plan


def _float(text: str, source: str, item: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise InputError(source, item, f"expected a finite number, got {short_repr(text)}")
    return value


def _int(text: str, source: str, item: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(source, item, f"expected a whole number, got {short_repr(text)}") from None
