"""Adapting a learned model of one hand to another copy from a few new transitions.

Two prints of the Model T42 differ in springs, link lengths, pads and
tendon routing, and a model of one ("blue") is 5-10x worse on the other
("red"). `transfer(base, new_data, method)` adapts a base `LearnedModel` to
the new hand; the result is a `TransferredModel` (model kind "transfer"),
which saves and loads through `load_model` like any model.

Every method first puts the new hand's data into the base model's frame
(`HandFrame`). The real red hand's camera frame is mirrored in x: under
action (-1, 1) the object moves towards -x there and towards +x on the blue
hand, while the loads behave alike. `frame="auto"` keeps the frame in which
the base model predicts the new hand's recorded transitions better, one
step at a time over all of them (`frame_scores`; a direction sampled at one
state, the base data's mean, picked the wrong frame on real data); a
mirror is about the new hand's centre line (the midpoint of its proximal
finger markers), which lands on the base's when the base records it.

Methods (`METHODS`):

- ``align``: a per-feature affine map of the state into the base frame
  (scale, offset) and a gain on the predicted change, fitted by least
  squares on short rollouts of the new data (12 numbers for x, y, loads).
- ``finetune``: the base network trained further on the new data, from its
  own weights and normalisation, with early stopping on a share of the data.
- ``residual``: a small network (or a local GP, ``residual_kind="local-gp"``)
  learns the base model's one-step error on the new data.
- ``align+finetune``, ``align+residual``: the alignment first, then the
  other in the aligned frame.

Which wins (benchmarks/bench_transfer.py): on the real cyl35 blue -> red
pair, by the reference's buckets (horizons drawn across 100-199 / 200-399),
align reaches 2.28 / 4.19 mm with 100 red transitions, 2.01 / 3.21 with
300 and 1.82 / 3.00 with 1,000, against 1.80 / 3.61 for a red model trained
on all other red paths (~5,400 transitions) and 13.10 / 22.83 for the blue
model unadapted (auto frame: mirrored in 5 of 6 folds at N = 100, 6 of 6
from 300). Before the frame was decided over the transitions: median RMSE at
H = 100, align 1.52 / 1.33 / 1.13 mm with 100 / 300 /
1,000 red transitions and align+finetune 1.41 / 1.82 / 1.06, against 1.29
for a red model trained on all other red paths and 9.58 for the blue model
unadapted; in the sim (blue -> red presets, naive-collected red data) align
0.42 / 0.26 / 0.26 and align+finetune 0.52 / 0.29 / 0.18, against 0.47 and
0.54. Fine-tuning and residuals alone trail at small N (residuals learnt
one step at a time compound over a rollout). `align` is the default: never
far from the best and never worse than the base.

`handplan.bench.transfer.transfer_curve` measures them on each held-out path of the new hand: RMSE
against N new transitions from the other paths (or from other data, never
holding the held-out paths), next to a model trained from scratch on the
same N and to a new-hand model trained leave-one-path-out on all the other
paths, with the frame every fold used and the folds skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from handplan.data.paths import EvalPath
from handplan.data.rum import split_hand
from handplan.data.transitions import episode_starts, fail_labels
from handplan.dynamics.learned import DROP_MARGIN_STEPS, LearnedModel
from handplan.dynamics.model_files import saved_learned_parts, saved_regressor, saved_vectors, write_model
from handplan.dynamics.nn import NNRegressor
from handplan.dynamics.uncertainty import Capability, require
from handplan.dynamics.training import (REAL_SMOOTH_WINDOW, build_regressor, is_simulated, mirror_augment,
                                        mirror_centre, smooth_trajectories)
from handplan.errors import InputError, short_repr
from handplan.layout import ACTION_DIM, COLUMN_INDEX, wrap_angle

METHODS = ("align", "finetune", "residual", "align+finetune", "align+residual")
DEFAULT_METHOD = "align"
RESIDUAL_KINDS = ("nn", "local-gp")
#: fewest usable new transitions each method accepts: fewer say nothing reliable about the new hand
MIN_TRANSITIONS = {"align": 30, "finetune": 50, "residual": 50, "align+finetune": 50, "align+residual": 50}
#: rollout windows (steps) the alignment and the frame check are fitted on
FIT_HORIZON = 20
FIT_STRIDE = 5
#: prior scales of the alignment (log scale, offset in base-data std, log gain): they keep a small sample
#: from bending the map further than it supports
ALIGN_PRIOR = (0.2, 0.5, 0.5)
BOX_MARGIN = 0.1


# --------------------------------------------------------------------------- frames

@dataclass(frozen=True)
class HandFrame:
    """How the new hand's frame maps onto the base model's: an optional mirror in x about
    the new hand's centre line, which then lands on the base hand's centre line (mm)."""

    mirror: bool = False
    centre_new: float = 0.0
    centre_base: float = 0.0

    def column_affine(self, name: str) -> tuple[float, float]:
        """(scale, offset) with base = scale * new + offset for state column `name`."""
        s = -1.0 if self.mirror else 1.0
        if name == "x":
            return s, self.centre_base - s * self.centre_new
        if name == "angle":
            return s, 0.0  # a mirrored body turns the other way
        if self.mirror and name in _MARKER_X + _MARKER_Y:
            raise InputError("features", name, "a mirrored frame swaps the fingers' markers: adapt a model "
                                               "of object position, angle and loads only")
        return 1.0, 0.0

    def to_base_rows(self, rows: np.ndarray) -> np.ndarray:
        """Full RUM rows (N, 13+) of the new hand in the base frame (markers swapped when mirrored)."""
        out = np.array(rows, dtype=float, copy=True)
        if not self.mirror:
            out[:, COLUMN_INDEX["x"]] += self.centre_base - self.centre_new
            for c in _MARKER_X:
                out[:, COLUMN_INDEX[c]] += 1e-3 * (self.centre_base - self.centre_new)
            return out
        out[:, COLUMN_INDEX["x"]] = self.centre_base + self.centre_new - rows[:, COLUMN_INDEX["x"]]
        out[:, COLUMN_INDEX["angle"]] = -rows[:, COLUMN_INDEX["angle"]]
        shift = 1e-3 * (self.centre_base + self.centre_new)  # markers are in m
        for a, b in _MARKER_PAIRS:  # the -x finger's marker becomes the +x finger's
            for axis in ("x", "y"):
                ia, ib = COLUMN_INDEX[f"{a}{axis}"], COLUMN_INDEX[f"{b}{axis}"]
                va, vb = rows[:, ia], rows[:, ib]
                out[:, ia], out[:, ib] = (shift - vb, shift - va) if axis == "x" else (vb, va)
        return out

    def to_dict(self) -> dict:
        return {"mirror": self.mirror, "centre_new_mm": self.centre_new, "centre_base_mm": self.centre_base}


_MARKER_PAIRS = (("f1", "f2"), ("f3", "f4"))
_MARKER_X = ("f1x", "f2x", "f3x", "f4x")
_MARKER_Y = ("f1y", "f2y", "f3y", "f4y")


def hand_centre(dataset) -> float:
    """The hand's centre line (mm) in a dataset's frame: the midpoint of the proximal finger markers."""
    return mirror_centre(dataset)


def lateral_direction(dataset) -> float:
    """+1 when action (-1, 1) moves the object towards +x in this data's frame (as in the sim and on
    the blue hand), -1 when towards -x (a mirrored frame), 0 when the data has no lateral move."""
    acts, dx = dataset.actions, dataset.next_states[:, 0] - dataset.states[:, 0]
    ok = np.isfinite(dx) & ~dataset.failed
    right = ok & np.all(np.isclose(acts, (-1.0, 1.0)), axis=1)
    left = ok & np.all(np.isclose(acts, (1.0, -1.0)), axis=1)
    parts = [np.mean(dx[right])] if right.any() else []
    parts += [-np.mean(dx[left])] if left.any() else []
    return float(np.sign(np.mean(parts))) if parts else 0.0


# --------------------------------------------------------------------------- the transferred model

class TransferredModel(LearnedModel):
    """A base model's regressor seen through a per-feature map of the new hand's state.

    One step, features f of the new hand (B, k):
        z  = A * f + B                    (the base model's frame; A holds the mirror sign)
        dz = D * base_step(z, u, ctx) + A * residual(f, u)
        f' = (clip(z + dz) - B) / A
    `norm` and `regressor` are the base model's (fine-tuned or not); the box
    is the base data's feature box joined with the new data's.
    """

    kind = "transfer"

    def __init__(self, regressor, features, context=(), norm=None, info=None, *,
                 scale=None, offset=None, gain=None, low=None, high=None, residual: "ResidualModel | None" = None):
        super().__init__(regressor, features, context, norm, info)
        k = len(self.features)
        self.scale = np.ones(k) if scale is None else np.asarray(scale, float)
        self.offset = np.zeros(k) if offset is None else np.asarray(offset, float)
        self.gain = np.ones(k) if gain is None else np.asarray(gain, float)
        n = self.norm
        self.low = np.asarray(n["f_low"] if low is None else low, float)
        self.high = np.asarray(n["f_high"] if high is None else high, float)
        self.residual = residual
        # context columns are mapped like the same state columns
        fpos = {f: i for i, f in enumerate(self.features)}
        self._ctx_scale = np.array([self.scale[fpos[c]] if c in fpos else 1.0 for c in self.context])
        self._ctx_offset = np.array([self.offset[fpos[c]] if c in fpos else 0.0 for c in self.context])

    @classmethod
    def from_base(cls, base: LearnedModel, frame: HandFrame, info: dict | None = None) -> "TransferredModel":
        aff = [frame.column_affine(f) for f in base.features]
        return cls(base.regressor, base.features, base.context, dict(base.norm), dict(info or {}),
                   scale=[a for a, _ in aff], offset=[b for _, b in aff])

    @property
    def capabilities(self) -> frozenset:
        """The feature-space step; the base's one-step uncertainty without a residual (the map and
        gain scale it); a CasADi form when the base and the residual have one. No rollout
        uncertainty: the map is not carried through the base's propagation."""
        reg = self.regressor.capabilities
        caps = {Capability.FEATURE_STEP}
        if Capability.STEP_UNCERTAINTY in reg and self.residual is None:
            caps.add(Capability.STEP_UNCERTAINTY)
        if Capability.CASADI in reg and (self.residual is None
                                         or Capability.CASADI in self.residual.regressor.capabilities):
            caps.add(Capability.CASADI)
        return frozenset(caps)

    def with_changes(self, **changes) -> "TransferredModel":
        """A copy with some of regressor, scale, offset, gain, low, high, residual replaced."""
        args = dict(regressor=self.regressor, scale=self.scale, offset=self.offset, gain=self.gain, low=self.low,
                    high=self.high, residual=self.residual)
        args.update(changes)
        reg = args.pop("regressor")
        return TransferredModel(reg, self.features, self.context, self.norm, dict(self.info), **args)

    # ---- the step

    def to_base_features(self, feats: np.ndarray) -> np.ndarray:
        return feats * self.scale + self.offset

    def base_context(self, ctx: np.ndarray | None) -> np.ndarray | None:
        return None if ctx is None else ctx * self._ctx_scale + self._ctx_offset

    def base_delta(self, z: np.ndarray, actions: np.ndarray, zc: np.ndarray | None, with_std: bool = False):
        """The base regressor's change of the base-frame features z (unclipped, before the gain)."""
        n = self.norm
        parts = [z, actions] if zc is None else [z, actions, np.broadcast_to(zc, (len(z), zc.shape[-1]))]
        x = (np.concatenate(parts, axis=1) - n["x_mean"]) / n["x_std"]
        if with_std:
            mu, sd = self.regressor.predict_dist(x)
            return mu * n["y_std"] + n["y_mean"], sd * n["y_std"]
        return self.regressor.predict(x) * n["y_std"] + n["y_mean"], None

    def predict_features(self, feats, actions, ctx=None, with_std=False):
        z = self.to_base_features(feats)
        dz, sd = self.base_delta(z, actions, self.base_context(ctx), with_std)
        dz = self.gain * dz
        if self.residual is not None:
            dz = dz + self.scale * self.residual.predict(feats, actions)
        nxt = (np.clip(z + dz, self.low, self.high) - self.offset) / self.scale
        if with_std:
            return nxt, np.abs(self.gain * sd / self.scale)
        return nxt

    def predict_dist(self, states, actions, episode_start=None):
        require(self, Capability.STEP_UNCERTAINTY, "a transferred model with a residual has none")
        return super().predict_dist(states, actions, episode_start)

    def to_casadi(self, kind: str = "SX"):
        """One step in the new hand's feature space as a CasADi Function (no box clip, as the base's)."""
        require(self, Capability.CASADI, "it is not differentiable in CasADi (it needs an NN base and an NN "
                                         "residual); use the sampling MPC")
        import casadi as ca

        k, c = len(self.features), len(self.context)
        sym = {"SX": ca.SX, "MX": ca.MX}[kind]
        f, u, ctx = sym.sym("features", k), sym.sym("action", 2), sym.sym("context", c)
        n = self.norm
        z = f * ca.DM(self.scale) + ca.DM(self.offset)
        parts = [z, u] + ([ctx * ca.DM(self._ctx_scale) + ca.DM(self._ctx_offset)] if c else [])
        xn = (ca.vertcat(*parts) - ca.DM(n["x_mean"])) / ca.DM(n["x_std"])
        dz = ca.DM(self.gain) * (self.regressor.to_casadi(kind)(xn) * ca.DM(n["y_std"]) + ca.DM(n["y_mean"]))
        if self.residual is not None:
            dz = dz + ca.DM(self.scale) * self.residual.to_casadi(f, u, kind)
        nxt = (z + dz - ca.DM(self.offset)) / ca.DM(self.scale)
        inputs, names = ([f, u, ctx], ["features", "action", "context"]) if c else ([f, u], ["features", "action"])
        return ca.Function("step", inputs, [nxt], names, ["next_features"])

    # ---- persistence

    def header(self) -> dict:
        head = super().header()
        if self.residual is not None:
            head["residual"] = {"regressor": self.residual.regressor.name,
                                "regressor_config": self.residual.regressor.config()}
        return head

    def save(self, path) -> None:
        arrays = {f"norm/{k}": v for k, v in self.norm.items()}
        arrays.update({f"reg/{k}": v for k, v in self.regressor.arrays().items()})
        arrays.update({"map/scale": self.scale, "map/offset": self.offset, "map/gain": self.gain,
                       "map/low": self.low, "map/high": self.high})
        if self.residual is not None:
            arrays.update({f"res/norm/{k}": v for k, v in self.residual.norm.items()})
            arrays.update({f"res/reg/{k}": v for k, v in self.residual.regressor.arrays().items()})
        write_model(path, self.header(), arrays)

    @classmethod
    def from_saved(cls, header: dict, arrays: dict, source: str) -> "TransferredModel":
        reg, features, context, norm = saved_learned_parts(header, arrays, source)
        k = len(features)
        maps = saved_vectors(arrays, source, {f"map/{key}": k for key in ("scale", "offset", "gain", "low", "high")},
                             f"{k} features (a transferred model's map)")
        residual = None
        if "residual" in header:
            r = header["residual"]
            if not isinstance(r, dict):
                raise InputError(source, "residual", f"expected a mapping, got {short_repr(r)}")
            sizes = {"x_mean": k + ACTION_DIM, "x_std": k + ACTION_DIM, "y_mean": k, "y_std": k}
            res_norm = saved_vectors(arrays, source, {f"res/norm/{key}": n for key, n in sizes.items()},
                                     f"{k} features and {ACTION_DIM} action columns (the residual)")
            res_reg = saved_regressor(r.get("regressor"), r.get("regressor_config"),
                                      {key[8:]: v for key, v in arrays.items() if key.startswith("res/reg/")},
                                      source, "res/reg/")
            if (res_reg.d_in, res_reg.d_out) != (k + ACTION_DIM, k):
                raise InputError(source, "res/reg", f"the residual regressor maps {res_reg.d_in} inputs to "
                                                    f"{res_reg.d_out} outputs; expected {k + ACTION_DIM} -> {k}")
            residual = ResidualModel(res_reg, {key[9:]: v for key, v in res_norm.items()})
        return cls(reg, features, context, norm, header.get("info"), residual=residual,
                   **{key[4:]: v for key, v in maps.items()})


@dataclass
class ResidualModel:
    """A regressor of the transferred model's one-step error, in the new hand's feature units.

    Inputs are [features, action] normalised by the new data's statistics."""

    regressor: object
    norm: dict

    def predict(self, feats: np.ndarray, actions: np.ndarray) -> np.ndarray:
        n = self.norm
        x = (np.concatenate([feats, actions], axis=1) - n["x_mean"]) / n["x_std"]
        return self.regressor.predict(x) * n["y_std"] + n["y_mean"]

    def to_casadi(self, f, u, kind: str):
        import casadi as ca

        n = self.norm
        xn = (ca.vertcat(f, u) - ca.DM(n["x_mean"])) / ca.DM(n["x_std"])
        return self.regressor.to_casadi(kind)(xn) * ca.DM(n["y_std"]) + ca.DM(n["y_mean"])


# --------------------------------------------------------------------------- new-hand data

@dataclass
class NewHandData:
    """The new hand's transitions ready to fit on (its own frame), contiguous per episode.

    states, next_states, starts: (N, 13); actions (N, 2); episode (N,); `usable` marks the rows
    a one-step fit may use (finite features, not in the steps before a drop)."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    starts: np.ndarray
    episode: np.ndarray
    usable: np.ndarray
    centre: float
    smooth_window: int
    symmetric: bool
    recorded: int | None = None  # the rows as recorded come first; the mirror image (when symmetric) after

    def __len__(self) -> int:
        return len(self.states)


def prepare_new_data(dataset, features: Sequence[str], *, smooth: int | None = None,
                     symmetric: bool | None = None, source: str = "data") -> NewHandData:
    """Smooth the new hand's trajectories like training does (real data: the evaluation's 2 s window)
    and add their mirror image about the hand's centre line (`training.mirror_augment`) when the
    features allow it, as `train_model` does for real data."""
    real = not is_simulated(dataset)
    window = (REAL_SMOOTH_WINDOW if real else 0) if smooth is None else int(smooth)
    if window < 0:
        raise InputError("smooth", None, f"expected a window of 0 (none) or more steps, got {window}")
    if symmetric is None:
        symmetric = real and "angle" not in features
    idx = [COLUMN_INDEX[f] for f in features]
    for f, j in zip(features, idx):
        if not np.isfinite(dataset.states[:, j]).any():
            raise InputError(source, f, f"the base model uses feature {f!r} but the new data has none: "
                                        "adapt a base model of the features the new data has")
    centre = hand_centre(dataset)
    data = smooth_trajectories(dataset, window) if window > 1 else dataset
    if symmetric:
        data = mirror_augment(data, centre)
    usable = ~fail_labels(data, k_before=DROP_MARGIN_STEPS)
    usable &= np.isfinite(data.states[:, idx]).all(axis=1) & np.isfinite(data.next_states[:, idx]).all(axis=1)
    usable &= np.isfinite(data.actions).all(axis=1)
    return NewHandData(data.states, data.actions, data.next_states, data.states[episode_starts(data.episode)],
                       data.episode, usable, centre, window if window > 1 else 0, bool(symmetric), len(dataset))


def first_transitions(dataset, n: int | None):
    """The first n transitions of a dataset, in its order (the last episode taken may be cut)."""
    if n is None or n >= len(dataset):
        return dataset
    if n < 0:
        raise InputError("budget", None, f"expected a non-negative count, got {n}")
    return dataset.subset(np.arange(n))


@dataclass
class _Windows:
    """Rollout windows of the new data: the row indices (W, H) each covers, the first one its start."""

    rows: np.ndarray  # (W, H)

    @property
    def horizon(self) -> int:
        return self.rows.shape[1]


def _windows(data: NewHandData, horizon: int = FIT_HORIZON, stride: int = FIT_STRIDE) -> _Windows:
    """Windows of `horizon` usable, consecutive rows of one episode, every `stride` rows."""
    ok = data.usable
    same = np.r_[data.episode[1:] == data.episode[:-1], False]
    runs, start = [], None
    for i in range(len(data)):
        if ok[i] and start is None:
            start = i
        if start is not None and (not ok[i] or not same[i] or i == len(data) - 1):
            end = i + 1 if ok[i] else i
            runs.append((start, end))
            start = None
    longest = max((b - a for a, b in runs), default=0)
    h = min(horizon, longest)
    rows = [np.arange(s, s + h) for a, b in runs for s in range(a, b - h + 1, stride)] if h > 0 else []
    return _Windows(np.array(rows, dtype=int).reshape(-1, max(h, 1)))


def _window_residuals(model: TransferredModel, data: NewHandData, win: _Windows, feat_std: np.ndarray) -> np.ndarray:
    """(W, H, k) rollout errors of `model` over the windows, in units of the new data's feature std."""
    first = win.rows[:, 0]
    pred = model.rollout_batch(data.states[first], data.actions[win.rows], data.starts[first])
    fidx = model._fidx
    true = data.next_states[win.rows][:, :, fidx]
    err = pred[:, 1:, fidx] - true
    for j in model._angle_out:
        err[:, :, j] = wrap_angle(err[:, :, j])
    return err / feat_std


def _feature_std(data: NewHandData, model: LearnedModel) -> np.ndarray:
    f = data.states[data.usable][:, model._fidx]
    sd = np.nanstd(f, axis=0) if len(f) else np.ones(len(model.features))
    return np.where(sd > 0, sd, 1.0)


# --------------------------------------------------------------------------- frame choice

#: at most this many new transitions (spread over the data) decide the frame
FRAME_ROWS = 5000


def frame_scores(base: LearnedModel, data: NewHandData, c_base: float) -> tuple[dict[str, float], int]:
    """The base model's one-step error on the new hand's recorded transitions in each candidate frame:
    the RMS (mm) of the error of the predicted change of the object's position (x, y), unclipped by the
    base's feature box (a state outside it would be clipped the same way in any frame); and the number
    of rows scored."""
    recorded = np.zeros(len(data), bool)
    recorded[:data.recorded if data.recorded is not None else len(data)] = True
    rows = np.flatnonzero(recorded & data.usable)
    if len(rows) > FRAME_ROWS:
        rows = rows[np.linspace(0, len(rows) - 1, FRAME_ROWS).astype(int)]
    if not len(rows):
        return {}, 0
    pos = [j for j, f in enumerate(base.features) if f in ("x", "y")]
    feats = data.states[rows][:, base._fidx]
    change = data.next_states[rows][:, base._fidx] - feats
    scores = {}
    for name, mirror in (("none", False), ("mirror", True)):
        model = TransferredModel.from_base(base, HandFrame(mirror, data.centre, c_base))
        ctx = model._context_features(data.starts[rows], len(rows))
        dz, _ = model.base_delta(model.to_base_features(feats), data.actions[rows], model.base_context(ctx))
        err = dz[:, pos] / model.scale[pos] - change[:, pos]
        scores[name] = float(np.sqrt(np.nanmean(np.sum(err ** 2, axis=1))))
    return scores, int(len(rows))


def choose_frame(base: LearnedModel, data: NewHandData, dataset=None, frame: str = "auto") -> tuple[HandFrame, dict]:
    """The frame the new data is mapped by: "mirror", "none", or "auto": the one in which the base model
    predicts the new hand's recorded transitions better, one step at a time over all of them
    (`frame_scores`). The returned info says which frame and why."""
    if frame not in ("auto", "mirror", "none"):
        raise InputError("frame", None, f"expected auto, mirror or none, got {frame!r}")
    c_base = base.info.get("mirror_centre_mm") or base.info.get("hand_centre_mm")
    c_base = float(c_base) if c_base is not None else data.centre
    if frame != "auto":
        return HandFrame(frame == "mirror", data.centre, c_base), {"frame_by": f"--frame {frame}"}
    if "x" not in base.features:
        return HandFrame(False, data.centre, c_base), {"frame_by": "no x feature"}
    scores, n = frame_scores(base, data, c_base)
    if not scores:
        return HandFrame(False, data.centre, c_base), {"frame_by": "no usable transitions"}
    best = min(scores, key=scores.get)
    return HandFrame(best == "mirror", data.centre, c_base), {
        "frame_by": "one-step error", "frame_scores": scores, "frame_rows": n}


# --------------------------------------------------------------------------- methods

def fit_alignment(model: TransferredModel, data: NewHandData, *, prior=ALIGN_PRIOR,
                  max_evaluations: int = 400) -> TransferredModel:
    """Per-feature scale, offset and delta gain on top of `model`'s map, by least squares on rollouts."""
    from scipy.optimize import least_squares

    win = _windows(data)
    if not len(win.rows):
        raise InputError("data", None, "no run of consecutive usable transitions to fit an alignment on")
    k = len(model.features)
    sd_new = _feature_std(data, model)
    sd_base = model.norm["x_std"][:k]
    A0, B0 = model.scale.copy(), model.offset.copy()
    # the box must not bite while fitting: the new hand may reach past the base data
    loose = model.with_changes(low=np.full(k, -np.inf), high=np.full(k, np.inf))
    n_res = win.rows.size * k
    prior_w = np.repeat(np.asarray(prior, float), k)

    def unpack(theta):
        la, b, lg = theta[:k], theta[k:2 * k], theta[2 * k:]
        a = np.exp(la)
        return a * A0, a * B0 + b * sd_base, np.exp(lg)

    def residuals(theta):
        A, B, D = unpack(theta)
        err = _window_residuals(loose.with_changes(scale=A, offset=B, gain=D), data, win, sd_new)
        err = np.nan_to_num(err, nan=10.0, posinf=10.0, neginf=-10.0).ravel() / math.sqrt(n_res)
        return np.concatenate([err, theta / prior_w / math.sqrt(len(win.rows))])

    sol = least_squares(residuals, np.zeros(3 * k), method="trf", x_scale=np.repeat(prior, k),
                        diff_step=1e-3, max_nfev=max_evaluations)
    A, B, D = unpack(sol.x)
    return model.with_changes(scale=A, offset=B, gain=D)


#: rows per block of the fine-tuning validation split: consecutive rows of smoothed trajectories are
#: nearly copies of each other, so a row-wise random split would validate on the training data
SPLIT_BLOCK = 25


class BlockSplitNN(NNRegressor):
    """An NNRegressor validated on whole blocks of consecutive rows (every k-th block) rather than
    on random rows, so that early stopping sees data the fit did not."""

    def split(self, n: int, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        if self.val_fraction <= 0 or n < 4 * SPLIT_BLOCK:
            return super().split(n, seed)
        every = max(2, int(round(1.0 / self.val_fraction)))
        block = np.arange(n) // SPLIT_BLOCK
        val = block % every == (0 if seed is None else int(seed)) % every
        return np.flatnonzero(~val), np.flatnonzero(val)


class ContinuedNN(BlockSplitNN):
    """A BlockSplitNN whose `fit` starts from the weights it holds (fine-tuning)."""

    def _init_weights(self, d_in, d_out, seed):
        if (d_in, d_out) != (self.d_in, self.d_out):
            raise ValueError("fine-tuning data does not match the network's inputs and outputs")
        return [W.copy() for W in self._W], [b.copy() for b in self._b]


def _continued_nn(reg, **settings) -> ContinuedNN:
    """A copy of NN regressor `reg` that trains on from its weights, with `settings` changed."""
    net = ContinuedNN.from_saved(reg.config(), reg.arrays())
    for key, value in settings.items():
        setattr(net, key, value)
    return net


def _one_step_arrays(model: TransferredModel, data: NewHandData):
    """Base-frame inputs z, actions, contexts and next z of the usable rows."""
    rows = np.flatnonzero(data.usable)
    fidx, cidx = model._fidx, model._cidx
    z = model.to_base_features(data.states[rows][:, fidx])
    z1 = model.to_base_features(data.next_states[rows][:, fidx])
    zc = model.base_context(data.starts[rows][:, cidx]) if len(cidx) else None
    return rows, z, data.actions[rows], zc, z1


def fine_tune(model: TransferredModel, data: NewHandData, *, epochs: int = 300, lr: float = 5e-4,
              seed: int = 0, threads: int | None = None, progress=None) -> TransferredModel:
    """The base network trained further on the new data, in the base frame and normalisation."""
    if getattr(model.regressor, "name", None) != "nn":
        raise InputError("base", None, f"finetune needs an nn base model, this one is {model.regressor.name}; "
                                         "use --method align or residual")
    _, z, u, zc, z1 = _one_step_arrays(model, data)
    n = model.norm
    parts = [z, u] + ([zc] if zc is not None else [])
    X = (np.concatenate(parts, axis=1) - n["x_mean"]) / n["x_std"]
    dz = z1 - z
    for j in model._angle_out:
        dz[:, j] = wrap_angle(dz[:, j])
    Y = (dz / model.gain - n["y_mean"]) / n["y_std"]
    batch = int(np.clip(len(X) // 8, 16, 256))
    net = _continued_nn(model.regressor, epochs=epochs, lr=lr, batch_size=batch, patience=20, val_fraction=0.2,
                        lr_patience=6, threads=threads)
    net.fit(X, Y, seed=seed, progress=progress)
    return model.with_changes(regressor=net)


def fit_residual(model: TransferredModel, data: NewHandData, kind: str = "nn", *, seed: int = 0,
                 threads: int | None = None, progress=None) -> TransferredModel:
    """A regressor of `model`'s one-step error on the new data, added to its steps."""
    if kind not in RESIDUAL_KINDS:
        raise InputError("residual", None, f"expected one of {', '.join(RESIDUAL_KINDS)}, got {kind!r}")
    rows = np.flatnonzero(data.usable)
    fidx = model._fidx
    f, u = data.states[rows][:, fidx], data.actions[rows]
    ctx = data.starts[rows][:, model._cidx] if len(model._cidx) else None
    pred = model.with_changes(residual=None).predict_features(f, u, ctx)
    r = data.next_states[rows][:, fidx] - pred
    for j in model._angle_out:
        r[:, j] = wrap_angle(r[:, j])
    X = np.concatenate([f, u], axis=1)
    sx, sy = X.std(axis=0), r.std(axis=0)
    norm = {"x_mean": X.mean(axis=0), "x_std": np.where(sx > 0, sx, 1.0),
            "y_mean": r.mean(axis=0), "y_std": np.where(sy > 0, sy, 1.0)}
    if kind == "nn":
        reg = BlockSplitNN(hidden=(64, 64), epochs=400, lr=1e-3, weight_decay=1e-3, patience=25, val_fraction=0.2,
                           batch_size=int(np.clip(len(X) // 8, 16, 256)), threads=threads)
    else:
        reg = build_regressor("local-gp", k2=min(100, len(X)))
    reg.fit((X - norm["x_mean"]) / norm["x_std"], (r - norm["y_mean"]) / norm["y_std"], seed=seed, progress=progress)
    return model.with_changes(residual=ResidualModel(reg, norm))


def _widen_box(model: TransferredModel, data: NewHandData) -> TransferredModel:
    """The clip box: the base data's joined with the new data's (in the base frame), plus a margin."""
    f = data.states[data.usable][:, model._fidx]
    if not len(f):
        return model
    z = model.to_base_features(f)
    lo, hi = z.min(axis=0), z.max(axis=0)
    span = hi - lo
    return model.with_changes(low=np.minimum(model.low, lo - BOX_MARGIN * span),
                              high=np.maximum(model.high, hi + BOX_MARGIN * span))


def check_base(base, new_object: str | None = None, source: str = "base") -> LearnedModel:
    """A base model transfer can adapt: a learned model (not the sim, not already transferred) of the same object."""
    if not isinstance(base, LearnedModel) or isinstance(base, TransferredModel):
        raise InputError(source, None, f"cannot adapt a {getattr(base, 'kind', type(base).__name__)} model: "
                                       "give a model `handplan train` wrote")
    base_obj = base.info.get("object")
    if base_obj and new_object:
        a, b = split_hand(str(base_obj))[0], split_hand(str(new_object))[0]
        if a != b:
            raise InputError(source, "object", f"the base model is of {a}, the new data of {b}: "
                                               "transfer adapts a model to another hand holding the same object")
    return base


def transfer(base, dataset, method: str = DEFAULT_METHOD, *, budget: int | None = None, frame: str = "auto",
             residual_kind: str = "nn", smooth: int | None = None, symmetric: bool | None = None, seed: int = 0,
             threads: int | None = None, progress=None, source: str = "data") -> TransferredModel:
    """Adapt `base` (a LearnedModel) to the hand that recorded `dataset` (its first `budget` transitions)."""
    if method not in METHODS:
        raise InputError("method", None, f"expected one of {', '.join(METHODS)}, got {method!r}")
    base = check_base(base, dataset.metadata.get("object"))
    dataset = first_transitions(dataset, budget)
    data = prepare_new_data(dataset, base.features, smooth=smooth, symmetric=symmetric, source=source)
    # the hand's mirror image doubles the rows: the minimum counts recorded transitions
    recorded = int(data.usable.sum() // (2 if data.symmetric else 1))
    if recorded < MIN_TRANSITIONS[method]:
        raise InputError(source, None, f"{recorded} usable new transitions; method {method} needs at least "
                                       f"{MIN_TRANSITIONS[method]}")
    hand_frame, frame_info = choose_frame(base, data, dataset, frame)
    info = {"kind": "transfer", "method": method, "object": dataset.metadata.get("object") or base.info.get("object"),
            "base": {k: base.info.get(k) for k in ("object", "kind", "transitions", "data") if k in base.info},
            "new_transitions": recorded, "frame": hand_frame.to_dict(), **frame_info,
            "smooth_window": data.smooth_window, "mirror_centre_mm": data.centre if data.symmetric else None,
            "hand_centre_mm": data.centre, "seed": seed}
    model = TransferredModel.from_base(base, hand_frame, info)
    if method.startswith("align"):
        model = fit_alignment(model, data)
    model = _widen_box(model, data)
    if method.endswith("finetune"):
        model = fine_tune(model, data, seed=seed, threads=threads, progress=progress)
    elif method.endswith("residual"):
        model = fit_residual(model, data, residual_kind, seed=seed, threads=threads, progress=progress)
        model.info["residual_kind"] = residual_kind
    model.info["transitions"] = recorded
    model.info["scale"] = model.scale.tolist()
    model.info["offset"] = model.offset.tolist()
    model.info["gain"] = model.gain.tolist()
    return model


def episode_paths(dataset) -> list:
    """The episodes of a dataset as evaluation paths (states (M + 1, 13), actions (M, 2))."""
    return [EvalPath(np.vstack([ep.states[:, :13], ep.next_states[-1:, :13]]), ep.actions, f"path {i}")
            for i, ep in enumerate(dataset.episodes())]
