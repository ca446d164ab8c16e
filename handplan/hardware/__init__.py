"""Hands behind one protocol: the simulated hand here, the real Dynamixel hand later."""

import importlib

__all__ = ["Hand", "SimHand"]

# the sim hand pulls in the dynamics stack (about 1 s of imports): a process that needs only the servo
# bus (the release guardian, `handplan hand release`) must not wait for it
_LAZY = {"Hand": "handplan.hardware.hand", "SimHand": "handplan.hardware.sim_hand"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
