"""The planar T42 and its collection give today the rows stored before the hand of d fingers,
bit for bit (`tests/golden/t42_golden.py` made them)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).with_name("golden")))
from t42_golden import GOLDEN, collection_digests, golden_arrays  # noqa: E402


def _stored() -> dict[str, np.ndarray]:
    with np.load(GOLDEN, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def test_t42_rows_are_the_golden_ones_bit_for_bit():
    stored = _stored()
    now = golden_arrays()
    assert sorted(now) == sorted(k for k in stored if not k.endswith("_sha256"))
    for name, value in now.items():
        assert value.dtype == stored[name].dtype and value.shape == stored[name].shape, name
        assert np.array_equal(value, stored[name], equal_nan=True), f"{name} moved"


def test_whole_t42_collections_hash_to_the_golden_digests(tmp_path):
    stored = _stored()
    for name, digest in collection_digests(tmp_path).items():
        assert str(digest) == str(stored[name]), f"{name} moved"
