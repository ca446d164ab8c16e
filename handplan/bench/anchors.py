"""Reference figures of the reference work, to print beside ours.

Median position RMSE (mm) of the reference local GP on real validation
paths, by horizon bucket (steps at 10 Hz); trained on ~300,000 real
transitions per object. `_red` rows: the blue-hand model on red-hand paths.
"""

from __future__ import annotations

HORIZON_BUCKETS = ((1, 49), (50, 99), (100, 199), (200, 399), (400, 799))

REFERENCE_GP_RMSE = {
    "cre55": (0.64, 1.80, 3.08, 4.38, 8.06),
    "cyl30": (0.48, 0.70, 1.46, 2.18, 4.10),
    "cyl35": (0.67, 0.84, 1.38, 2.32, 4.14),
    "cyl35_red": (2.58, 7.10, 11.52, 24.39, 28.39),
    "cyl45": (0.43, 0.55, 0.65, 1.19, 2.26),
    "egg50": (0.35, 0.86, 2.06, 6.01, 7.00),
    "elp40": (0.67, 1.14, 2.72, 5.92, 10.64),
    "poly10": (0.56, 1.30, 2.29, 3.78, 6.27),
    "poly6": (0.64, 1.43, 2.98, 7.08, 9.70),
    "rec10": (0.46, 1.34, 3.72, 6.80, 9.32),
    "rec60": (0.81, 1.65, 2.83, 6.95, 7.73),
    "sem60": (0.50, 1.20, 1.91, 3.10, 3.92),
    "sqr30": (0.85, 2.15, 3.53, 6.97, 11.94),
    "str40": (0.62, 0.99, 2.00, 3.24, 6.63),
    "tri50": (0.57, 1.48, 4.96, 7.55, 16.10),
}

#: the quick (200, 200) NN, leave-one-path-out on the cyl35 paths, at H = 50/100/200/400
REFERENCE_QUICK_NN_CYL35 = {50: 1.23, 100: 2.30, 200: 3.76, 400: 8.43}


def reference_gp(object_name: str | None, horizon: int) -> float | None:
    """The reference GP's median RMSE for this object at this horizon's bucket, if known."""
    row = REFERENCE_GP_RMSE.get(object_name or "")
    if row is None:
        return None
    for (lo, hi), value in zip(HORIZON_BUCKETS, row):
        if lo <= horizon <= hi:
            return value
    return None
