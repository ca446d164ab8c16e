"""Helpers shared by the servo, emulator and real-hand tests."""

from __future__ import annotations

import dataclasses
import time

from handplan.hardware.servos.ticks import load_calibration

FAST = 1_000_000
#: ms of reply wait beyond the wire time: room for a loaded machine (the in-process emulator shares the GIL)
LATENCY = 50.0
#: the default hand, grasping in fewer, larger steps closer together (about 0.3 s instead of 4, the same grasp
#: load reached and held): where the grasp is not under test
QUICK_GRASP = dataclasses.replace(load_calibration(), grasp_step=0.01, grasp_period=0.02)
#: s the emulated hand stands open before the object is offered again, where the reset's pace is not under
#: test (the emulator's own default is 0.5: a person putting the object back)
QUICK_REOFFER_S = 0.1


def wait_for(cond, timeout: float = 3.0) -> bool:
    """Poll `cond()` every 20 ms until it holds or `timeout` s pass; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def child_pids(pid: int) -> list[int]:
    """The direct children of process `pid` (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(t) for t in f.read().split()]
    except FileNotFoundError:
        return []
