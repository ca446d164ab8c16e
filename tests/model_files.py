"""Helpers for tests that damage saved files (model files, datasets, RUM pickles)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def damaged_copy(source: Path, path: Path, mutate) -> Path:
    """A copy of the model file `source` at `path`, its header and arrays changed by
    `mutate(header, arrays)` first."""
    with np.load(source) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(str(arrays.pop("__header__")))
    mutate(header, arrays)
    np.savez(path, __header__=np.array(json.dumps(header)), **arrays)
    return path


def damaged_copies(data: bytes, rng, trials: int, truncated, flips: int):
    """`trials` copies of a file's bytes `data`, each cut short at a random length where
    `truncated(trial)`, then with `flips` random single bits flipped (drawn from `rng` in that order,
    copy after copy)."""
    for trial in range(trials):
        damaged = bytearray(data[: int(rng.integers(1, len(data)))] if truncated(trial) else data)
        for pos in rng.integers(0, len(damaged), size=flips):
            damaged[pos] ^= 1 << int(rng.integers(0, 8))
        yield bytes(damaged)
