"""Hands behind one protocol (`hand`): the simulated hand (`sim_hand`) and the real Dynamixel hand
(`real_hand`, with its safety layer `safety`, episode ends `episodes` and resets `resets`), and the
one episode loop (`loop`). Below them: the servo side in `servos` (packets, bus, port lock, release
guardian, the ticks map) and the camera and marker tracking in `vision`; `safety` is below both.
The emulator of the real hand is the package above, `handplan.emulator`."""

import importlib

__all__ = ["Hand", "SimHand"]

# the sim hand pulls in the dynamics stack (about 1 s of imports): a process that needs only the servo
# bus (the release guardian, `handplan hand release`) must not wait for it
_LAZY = {"Hand": "handplan.hardware.hand", "SimHand": "handplan.hardware.sim_hand"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
