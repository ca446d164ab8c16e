"""Hands behind one protocol: the simulated hand here, the real Dynamixel hand later."""

from handplan.hardware.hand import Hand
from handplan.hardware.sim_hand import SimHand

__all__ = ["Hand", "SimHand"]
