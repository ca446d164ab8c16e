"""Bounded flag values and the bounds of every count: argparse types that refuse what this machine cannot do, in one line.

    p.add_argument("--trials", type=count(1, 1000), default=10, metavar="N", help="... (1-1000)")
    p.add_argument("--duration", type=number(above=0), metavar="S")
    p.add_argument("--seed", type=seed, default=0, metavar="N")

A refused value is argparse's usage error (one line, exit 2) naming the flag:
`handplan compare: error: argument --trials: expected a whole number from 1 to 1000, got '1000000000'`.
Numbers are finite (nan and inf are refused); every count has an upper bound, stated in the flag's help.
"""

from __future__ import annotations

import argparse
import math

from handplan.errors import short_repr
from handplan.rate import DEFAULT_RATE_HZ, RATE_LIMITS_HZ

#: the largest seed (numpy, torch and the emulator's dice all take 32-bit seeds)
MAX_SEED = 2**32 - 1

# The bounds of the commands' counts: each refuses what this machine (2 cores, 23 GB) cannot finish or hold.
#: transitions one collection holds (about 240 bytes each in memory: 2.4 GB)
MAX_TRANSITIONS = 10_000_000
#: validation paths one collection replays
MAX_VALIDATION_PATHS = 10_000
#: sim transitions of a --prior sim model (30,000 take about 11 s per worker: 1,000,000 about 6 min)
MIN_SIM_TRANSITIONS, MAX_SIM_TRANSITIONS = 100, 1_000_000
#: trials per path and paths per scenario of `compare` (each trial a closed-loop run of seconds)
MAX_TRIALS = 1000
#: runs per planner of `plan --benchmark`
MAX_RUNS = 1000
#: steps of one tracking run (10 Hz: almost 3 hours; a scenario's controller.max_steps has the same bound)
MAX_STEPS = 100_000
#: cost evaluations of `calibrate` (each a simulated replay of the paths: seconds)
MAX_BUDGET = 10_000
#: CMA-ES candidates per generation
MAX_POPSIZE = 1000
#: start points per path and horizon of an evaluation
MAX_STARTS = 10_000
#: training epochs of an nn
MAX_EPOCHS = 100_000
#: members of an nn ensemble
MAX_ENSEMBLE = 100
#: the widest hidden layer of an nn, and the most hidden layers
MAX_LAYER, MAX_LAYERS = 4096, 16
#: weights of an nn over its ensemble (16 bytes each while training, with the optimiser's state: 0.8 GB)
MAX_NN_PARAMETERS = 50_000_000
#: steps of a smoothing window (21 is the reference's 2 s) and of a multi-step horizon
MAX_SMOOTH = 1000
MAX_HORIZON = 1000
#: neighbours of a GP's manifold or neighbourhood
MAX_NEIGHBOURS = 100_000
#: parallel workers of a command
MAX_WORKERS = 256
#: the fastest baud rate of the hand's Dynamixel XM servos
MAX_BAUD = 4_500_000


def _range_text(lo, hi) -> str:
    if hi is None:
        return f" of at least {lo}" if lo is not None else ""
    return f" from {lo} to {hi}"


def count(lo: int = 1, hi: int | None = None, what: str = "a whole number"):
    """An argparse type: an integer in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {what}{_range_text(lo, hi)}, got {short_repr(text)}")
        return value
    parse.__name__ = "count"
    return parse


def number(lo: float | None = None, hi: float | None = None, *, above: float | None = None,
           what: str = "a number"):
    """An argparse type: a finite float in [lo, hi], or greater than `above`."""
    if above is not None:
        expected = f"{what} > {above:g}" + ("" if hi is None else f" and at most {hi:g}")
    elif lo is not None or hi is not None:
        expected = f"{what}" + ("" if lo is None else f" >= {lo:g}") + ("" if hi is None else f" and <= {hi:g}")
    else:
        expected = f"a finite {what.removeprefix('a ')}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if (not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi)
                or (above is not None and not value > above)):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {short_repr(text)}")
        return value
    parse.__name__ = "number"
    return parse


seed = count(0, MAX_SEED, "a seed (a whole number)")
seed.__name__ = "seed"


def add_rate_argument(group) -> None:
    """`--rate HZ` of the real-hand runs (`handplan.rate`), bounded as the hand takes it."""
    group.add_argument("--rate", type=number(*RATE_LIMITS_HZ, what="a control rate in Hz"), default=DEFAULT_RATE_HZ,
                       metavar="HZ",
                       help=f"control rate (default {DEFAULT_RATE_HZ:g}, the rate of the RUM data and the models; "
                            f"{RATE_LIMITS_HZ[0]:g} to {RATE_LIMITS_HZ[1]:g})")
