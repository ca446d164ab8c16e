"""Autonomous data collection: on the simulated hand (`sim`) and on the real one (`real`).

Both run their episodes in the one episode loop (`handplan.hardware.loop`) and keep what finished in
the same chunk folder (`sim.ChunkWriter`), so an interrupted run resumes with nothing lost or repeated.
"""
