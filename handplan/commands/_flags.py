"""Flags several commands share, and what they turn into: online adaptation (track, compare), the
sim's drift (track, compare), the executor (collect, compare, evaluate, plan, calibrate), the real
hand's camera and reset (track --real, collect --real: `synthetic` and `emulator` are the
emulator's, which the library below never imports)."""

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


def real_camera(camera, port: str, fingers: int = 2):
    """What --camera names, for `hardware.real.open_for_tracking`: a device, video or image folder as
    given, or for `synthetic` the emulator's synthetic camera on `port`, opened now (each call a new
    one), rendering the markers of a hand of `fingers` fingers; an emulator simulating a hand of
    another finger count is a one-line error."""
    if isinstance(camera, str) and camera.strip().lower() == "synthetic":
        # the hardware stack (OpenCV through the camera) only when a real hand is opened
        from handplan.emulator.camera import synthetic_pose_source
        from handplan.emulator.state import emulator_state_provider
        from handplan.layout import hand_layout

        provider = emulator_state_provider(port)
        expected = hand_layout(fingers).state_dim
        if provider.width != expected:
            other = 2 if provider.width == hand_layout(2).state_dim else (provider.width - 3) // 6
            raise InputError("--port", None, f"the emulator on {port} simulates a hand of {other} fingers; this run "
                                             f"drives one of {fingers} (start it with the same --hand, or give a "
                                             "--calibration of its servos)")
        return synthetic_pose_source(provider, fingers=fingers)
    return camera


def real_reset(spec: str | None, port: str, timeout_s: float):
    """What --reset names (operator, command:CMD, or the emulator's on `port`)."""
    from handplan.emulator.reset import emulator_resets
    from handplan.hardware.resets import parse_reset

    return parse_reset(spec, timeout_s, named=emulator_resets(port))
