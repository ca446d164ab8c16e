"""Model files: `.npz` archives (whatever their extension) with a JSON header naming their kind
and format version, read without pickle (`handplan.dynamics.load_model`).

`write_model` writes one atomically; `saved_learned_parts`, `saved_regressor` and `saved_vectors`
rebuild and check a learned model's parts from a file, any problem an `InputError` naming the
file and the field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from handplan.outputs import atomic_write
from handplan.dynamics.regressor import get_regressor_class
from handplan.errors import InputError, short_repr
from handplan.layout import STATE_COLUMNS, T42_LAYOUT, StateLayout

MODEL_FORMAT = "handplan-model"
MODEL_VERSION = 1

#: normalisation arrays of a learned model, and the size each has: "in" the
#: regressor's inputs (features, action, context), "out" its outputs (features)
_NORM_ARRAYS = {"x_mean": "in", "x_std": "in", "y_mean": "out", "y_std": "out", "f_low": "out", "f_high": "out"}


def _saved_columns(header: dict, key: str, source: str, *, empty_ok: bool,
                   columns: Sequence[str] = STATE_COLUMNS) -> list[str]:
    value = header.get(key)
    if (not isinstance(value, list) or not all(isinstance(c, str) and c in columns for c in value)
            or len(set(value)) != len(value) or (not value and not empty_ok)):
        raise InputError(source, key, f"expected a list of distinct state columns ({', '.join(columns)}), "
                                      f"got {short_repr(value)}")
    return value


def saved_regressor(name, config, arrays: dict[str, np.ndarray], source: str, prefix: str):
    """Rebuild a saved regressor `name` from its config and its arrays (keys
    without `prefix`); any problem is an `InputError` naming the file."""
    field = prefix.rstrip("/")
    try:
        reg_cls = get_regressor_class(name) if isinstance(name, str) else None
    except KeyError:
        reg_cls = None
    if reg_cls is None:
        raise InputError(source, "regressor", f"unknown regressor {short_repr(name)}")
    if not isinstance(config, dict):
        raise InputError(source, "regressor_config", f"expected a mapping, got {short_repr(config)}")
    try:
        return reg_cls.from_saved(config, arrays)
    except KeyError as exc:
        raise InputError(source, field, f"missing {exc.args[0]!s} (an array or regressor_config entry "
                                        f"of a {name} regressor)") from None
    except (ValueError, TypeError, IndexError) as exc:
        raise InputError(source, field, f"not a valid {name} regressor ({exc})") from None


def saved_vectors(arrays: dict[str, np.ndarray], source: str, sizes: dict[str, int], why: str) -> dict[str, np.ndarray]:
    """The saved 1-D arrays named in `sizes` (name -> length), as floats; a
    missing or wrongly sized one is an `InputError` (`why` explains the
    sizes), and arrays named `*_std` must be positive."""
    out = {}
    for field, n in sizes.items():
        if field not in arrays:
            raise InputError(source, field, f"missing array (expected shape ({n},))")
        arr = np.asarray(arrays[field], dtype=float)
        if arr.shape != (n,):
            raise InputError(source, field, f"expected shape ({n},) for {why}, got {arr.shape}")
        if field.endswith("_std") and not (arr > 0).all():
            raise InputError(source, field, "expected positive standard deviations")
        out[field] = arr
    return out


def saved_learned_parts(header: dict, arrays: dict[str, np.ndarray], source: str, prefix: str = "",
                        object_inputs: int = 0, layout: StateLayout = T42_LAYOUT):
    """(regressor, features, context, norm) of a saved learned model, checked
    against each other: the columns named, every normalisation array of the
    size the features and context need (standard deviations positive), and a
    regressor mapping exactly those inputs to those outputs."""
    features = _saved_columns(header, "features", source, empty_ok=False, columns=layout.columns)
    context = _saved_columns(header, "context", source, empty_ok=True, columns=layout.columns)
    actions = layout.action_dim
    sizes = {"in": len(features) + actions + len(context) + object_inputs, "out": len(features)}
    why = f"{len(features)} features, {actions} action columns and {len(context)} context columns"
    if object_inputs:
        why += f" and {object_inputs} object inputs"
    vectors = saved_vectors(arrays, source, {f"{prefix}norm/{key}": sizes[size] for key, size in _NORM_ARRAYS.items()},
                            why)
    norm = {field[len(prefix) + 5:]: arr for field, arr in vectors.items()}
    reg = saved_regressor(header.get("regressor"), header.get("regressor_config"),
                          {k[len(prefix) + 4:]: v for k, v in arrays.items() if k.startswith(f"{prefix}reg/")},
                          source, f"{prefix}reg/")
    if (reg.d_in, reg.d_out) != (sizes["in"], sizes["out"]):
        raise InputError(source, f"{prefix}reg", f"the {reg.name} regressor maps {reg.d_in} inputs to {reg.d_out} "
                                                 f"outputs; the features and context need {sizes['in']} -> {sizes['out']}")
    return reg, features, context, norm



def write_model(path, header: dict, arrays: dict[str, np.ndarray]) -> None:
    meta = dict(header, format=MODEL_FORMAT, version=MODEL_VERSION)
    payload = {"__header__": np.array(json.dumps(meta, default=json_default))}
    payload.update({k: np.asarray(v) for k, v in arrays.items()})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: np.savez(f, **payload))


def json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    raise TypeError(f"cannot store {type(v).__name__} in a model header")
