"""Flags several commands share, and what they turn into: online adaptation (track, compare), the
sim's drift (track, compare), the executor (collect, compare, evaluate, plan, calibrate)."""

from __future__ import annotations

from handplan.argtypes import MAX_STEPS, count, number
from handplan.control.adaptation import AdaptSettings
from handplan.errors import InputError
from handplan.executor import DEFAULT_RETRIES, Executor, get_executor

_ADAPT_FLAGS = (("window", "N", "steps the residual is fitted on"),
                ("forgetting", "F", "weight of a step relative to the next, in (0, 1]"),
                ("threshold", "X", "re-identify when the recent one-step error exceeds X times its usual level"),
                ("terms", "bias|linear",
                 "what the residual is: a constant per feature, or affine in features and action"))


def add_adapt_arguments(p, flag: bool = True) -> None:
    """--adapt (when `flag`) and the flags tuning it."""
    d = AdaptSettings()
    g = p.add_argument_group("online adaptation")
    if flag:
        g.add_argument("--adapt", action="store_true",
                       help="correct the controller's model online from the observed steps (a residual on its "
                            "one-step predictions, re-identified when its error jumps)")
    for name, metavar, text in _ADAPT_FLAGS:
        kind = {"window": count(1, MAX_STEPS), "terms": str}.get(name, number())
        g.add_argument(f"--adapt-{name}", type=kind, metavar=metavar, help=f"{text} (default {getattr(d, name)})")


def adapt_options(args, enabled: bool, what: str = "--adapt") -> dict | None:
    """The adaptation settings the flags give (a mapping for `controller.options.adapt`), None when
    not `enabled`; a tuning flag without adaptation is an error."""
    given = {name: getattr(args, f"adapt_{name}") for name, _, _ in _ADAPT_FLAGS
             if getattr(args, f"adapt_{name}", None) is not None}
    if given and not enabled:
        raise InputError(f"--adapt-{next(iter(given))}", None, f"only applies with {what}")
    if not enabled:
        return None
    return AdaptSettings.from_options(given, "--adapt").to_dict()


def add_drift_argument(p, whose: str = "the simulated hand's") -> None:
    """--drift STEP:FRACTION[:PARAM,...] (track, compare)."""
    p.add_argument("--drift", metavar="STEP:FRACTION[:PARAM,...]",
                   help=f"{whose} parameters change at applied step STEP by 1 + FRACTION, e.g. 60:-0.5 (tendon "
                        "gains halved) or 60:1:stiffness,damping; PARAM in tendon, stiffness, damping, friction, "
                        "optionally ending in 1 or 2 (that actuator's finger only); default tendon")


def add_executor_arguments(parser, default_workers: int | None = None) -> None:
    """`--executor` and `--workers`, the same on every command that fans out."""
    parser.add_argument("--executor", default="local", metavar="local|ray[=ADDRESS]",
                        help="where tasks run: a local process pool (default), a new local Ray instance (ray), "
                             "or a Ray cluster (ray=auto, ray=HOST:PORT, ray=ray://HOST:10001)")
    # bounded when the executor is made: by this machine's CPUs, or the cluster's
    parser.add_argument("--workers", type=count(1), default=default_workers, metavar="K",
                        help="parallel workers: local processes (default 1), or Ray tasks at once "
                             "(default: the cluster's CPUs)")


def executor_from_args(args, retries: int = DEFAULT_RETRIES) -> Executor:
    """The executor `--executor` and `--workers` ask for (one-line errors for bad values)."""
    return get_executor(getattr(args, "executor", "local") or "local", getattr(args, "workers", None), retries)
