"""Reference figures of the reference work, to print beside ours.

Median position RMSE (mm) of the reference local GP on real validation
paths, by horizon bucket (steps at 10 Hz); trained on ~300,000 real
transitions per object. Each figure is a median over rollouts of every
horizon in the bucket (mean horizon about 150 steps in 100-199, 300 in
200-399), so ours are compared over the same buckets (or at the bucket's
mean horizon), never at its lowest horizon. `_red` rows: the blue-hand
model on red-hand paths; `_v1` rows: the second batch of validation paths.
"""

from __future__ import annotations

from handplan.data.rum import parse_rum_name
from handplan.errors import InputError

HORIZON_BUCKETS = ((1, 49), (50, 99), (100, 199), (200, 399), (400, 799))
#: the buckets our real-data tables report (the reference's 100-199 and 200-399)
REFERENCE_BUCKETS = ((100, 199), (200, 399))

REFERENCE_GP_RMSE = {
    "cre55": (0.64, 1.80, 3.08, 4.38, 8.06),
    "cre55_v1": (0.57, 1.11, 2.39, 3.65, 6.39),
    "cyl30": (0.48, 0.70, 1.46, 2.18, 4.10),
    "cyl30_v1": (0.44, 0.95, 1.48, 3.19, 5.94),
    "cyl35": (0.67, 0.84, 1.38, 2.32, 4.14),
    "cyl35_red": (2.58, 7.10, 11.52, 24.39, 28.39),
    "cyl35_v1": (0.31, 0.91, 1.26, 2.87, 6.24),
    "cyl45": (0.43, 0.55, 0.65, 1.19, 2.26),
    "cyl45_v1": (0.36, 0.70, 1.83, 3.18, 5.97),
    "egg50": (0.35, 0.86, 2.06, 6.01, 7.00),
    "egg50_red_red": (0.75, 2.37, 7.79, 14.01, 40.13),
    "egg50_v1": (0.45, 1.06, 1.57, 3.26, 6.40),
    "elp40": (0.67, 1.14, 2.72, 5.92, 10.64),
    "elp40_v1": (0.56, 1.95, 2.22, 5.20, 8.40),
    "poly10": (0.56, 1.30, 2.29, 3.78, 6.27),
    "poly10_v1": (0.54, 1.05, 2.33, 2.93, 6.51),
    "poly6": (0.64, 1.43, 2.98, 7.08, 9.70),
    "poly6_red_red": (2.02, 5.46, 12.52, 25.43, 31.99),
    "poly6_v1": (0.55, 0.86, 2.79, 3.95, 7.32),
    "rec10": (0.46, 1.34, 3.72, 6.80, 9.32),
    "rec10_v1": (0.36, 1.20, 1.26, 2.87, 7.88),
    "rec60": (0.81, 1.65, 2.83, 6.95, 7.73),
    "rec60_v1": (0.41, 0.99, 1.74, 3.39, 5.83),
    "sem60": (0.50, 1.20, 1.91, 3.10, 3.92),
    "sem60_v1": (0.52, 0.66, 1.89, 2.66, 5.36),
    "sqr30": (0.85, 2.15, 3.53, 6.97, 11.94),
    "sqr30_v1": (0.47, 1.70, 2.89, 5.73, 9.34),
    "str40": (0.62, 0.99, 2.00, 3.24, 6.63),
    "str40_v1": (0.49, 1.06, 2.05, 3.77, 9.55),
    "tri50": (0.57, 1.48, 4.96, 7.55, 16.10),
    "tri50_v1": (0.51, 1.61, 1.81, 3.92, 8.36),
}

#: the quick (200, 200) NN, leave-one-path-out on the cyl35 paths, at H = 50/100/200/400
REFERENCE_QUICK_NN_CYL35 = {50: 1.23, 100: 2.30, 200: 3.76, 400: 8.43}


def bucket_label(bucket: tuple[int, int]) -> str:
    return f"{bucket[0]}-{bucket[1]}"


def mean_horizon(bucket: tuple[int, int]) -> int:
    """The bucket's mean horizon, rounded up: 150 for 100-199, 300 for 200-399."""
    return (bucket[0] + bucket[1] + 1) // 2


def parse_buckets(text: str, source: str = "buckets") -> list[tuple[int, int]]:
    """"100-199,200-399" -> [(100, 199), (200, 399)]; "none" -> []."""
    if text.strip().lower() == "none":
        return []
    out = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            bucket = (int(lo), int(hi))
        except ValueError:
            bucket = None
        if not sep or bucket is None or not 1 <= bucket[0] <= bucket[1]:
            raise InputError(source, None, f"expected LO-HI step ranges like 100-199,200-399, got {part!r}")
        out.append(bucket)
    return out


def reference_key(path) -> str | None:
    """The reference table's row for a RUM file: object, then `_<hand>` off the blue hand, then
    `_v<n>` for a later batch of paths (testpaths_str40_d_v1.pkl -> str40_v1); None for other files."""
    parsed = parse_rum_name(path)
    if parsed is None:
        return None
    key = parsed.object if parsed.hand == "blue" else f"{parsed.object}_{parsed.hand}"
    return f"{key}_v{parsed.version}" if parsed.version else key


def reference_gp_bucket(key: str | None, bucket: tuple[int, int]) -> float | None:
    """The reference GP's median RMSE for this table row over this bucket, if known."""
    row = REFERENCE_GP_RMSE.get(key or "")
    if row is None or tuple(bucket) not in HORIZON_BUCKETS:
        return None
    return row[HORIZON_BUCKETS.index(tuple(bucket))]


def reference_gp(key: str | None, horizon: int) -> float | None:
    """The reference GP's figure to put beside our median at one horizon: only at a bucket's mean
    horizon (H = 150 for 100-199, 300 for 200-399), where the two are comparable."""
    for bucket in HORIZON_BUCKETS:
        if horizon == mean_horizon(bucket):
            return reference_gp_bucket(key, bucket)
    return None
