"""The real-hand collection tests' pieces that the stop-signal tests share: the emulated hand, the
collect command line, the torque check and the wait for an episode under way."""

from __future__ import annotations

import os
import sys

import pytest

from handplan.emulator.server import ServoEmulator
from handplan.hardware.servos.ticks import save_calibration
from hardware_fixtures import LATENCY, QUICK_GRASP, QUICK_REOFFER_S, wait_for  # noqa: E402  (tests/ is on sys.path)

ENV = dict(os.environ, OMP_NUM_THREADS="1")
QUICK_RATE = "40"


def _emulator(calibration=None, **options):
    # request: a dropped object stays dropped until the collector's reset asks for it
    return ServoEmulator(baud=1_000_000, sim="cyl35", reoffer="request", faults="lost=0.02,seed=3",
                         calibration=calibration, **options)


@pytest.fixture
def emulator(tmp_path):
    """The emulated hand grasping quickly and offering the object back soon, and its calibration file for
    the collector."""
    with _emulator(QUICK_GRASP, reoffer_open_s=QUICK_REOFFER_S) as e:
        e.calibration_file = save_calibration(QUICK_GRASP, tmp_path / "quick_grasp.yaml")
        yield e


def collect(emu, out, *extra, rate: str = QUICK_RATE) -> list[str]:
    """The collect command on `emu` at `rate` Hz, with the emulated hand's calibration file if it has one."""
    calibration = getattr(emu, "calibration_file", None)
    return [sys.executable, "-m", "handplan.cli", "collect", "--real", "--port", emu.path, "--baud", "1000000",
            "--camera", "synthetic", "--reset", "emulator", "--object", "cyl35", "--out", str(out),
            "--latency-ms", str(LATENCY), "--rate", rate,
            *(() if calibration is None else ("--calibration", str(calibration))), *extra]


def torque_off(emu) -> bool:
    return wait_for(lambda: not any(s.torque_enabled for s in emu.servos.values() if not s.dead), 5.0)


def wait_mid_episode(proc, err_file, emu, episode: int = 2) -> None:
    """Until the run's `episode`-th episode (of this process) is a few control steps in."""
    def grasped() -> int:
        return err_file.read_text().count("grasped, collecting")

    assert wait_for(lambda: grasped() >= episode or proc.poll() is not None, 150.0)
    assert proc.poll() is None, err_file.read_text()
    packets = emu.stats["packets"]
    assert wait_for(lambda: emu.stats["packets"] >= packets + 6 or proc.poll() is not None, 30.0)
    assert proc.poll() is None, err_file.read_text()
