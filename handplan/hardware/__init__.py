"""Hands behind one protocol (`hand`): the simulated hand (`sim_hand`) and the real Dynamixel hand
(`real_hand` over the servo bus `bus`, its safety layer, calibration and release guardian; the camera
and marker tracking in `camera` and `markers`), and the one episode loop (`loop`). The emulator of
the real hand is the package above, `handplan.emulator`."""

import importlib

__all__ = ["Hand", "SimHand"]

# the sim hand pulls in the dynamics stack (about 1 s of imports): a process that needs only the servo
# bus (the release guardian, `handplan hand release`) must not wait for it
_LAZY = {"Hand": "handplan.hardware.hand", "SimHand": "handplan.hardware.sim_hand"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
