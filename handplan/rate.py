"""The control rate of a run on the real hand (`--rate HZ` of `collect --real` and `track --real`,
`handplan.argtypes.add_rate_argument`).

10 Hz is the rate of the RUM data and of every model trained on it (one step
is one `CONTROL_PERIOD`); another rate runs the same pipeline with shorter or
longer steps, e.g. faster bench runs on the servo emulator where the rate
itself does not matter.
"""

from __future__ import annotations

import math

from handplan.errors import InputError
from handplan.layout import CONTROL_PERIOD

DEFAULT_RATE_HZ = 1.0 / CONTROL_PERIOD
RATE_LIMITS_HZ = (1.0, 50.0)  # one step a second to the servo bus's comfortable pace


def control_period(rate_hz: float) -> float:
    """Seconds per control step at `rate_hz`; a one-line error outside `RATE_LIMITS_HZ`."""
    lo, hi = RATE_LIMITS_HZ
    if not (math.isfinite(rate_hz) and lo <= rate_hz <= hi):
        raise InputError("rate", None, f"expected a control rate in [{lo:g}, {hi:g}] Hz, got {rate_hz:g}")
    return 1.0 / rate_hz
