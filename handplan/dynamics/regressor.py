"""The regressor seam under every learned transition model.

A `LearnedModel` (see `handplan.dynamics.learned`) owns everything about
states: feature selection, the initial-grasp context, normalisation and
delta targets. What it delegates is a plain regression on normalised
arrays, which is all a regressor implements:

    X: (N, d_in) float64, already normalised (zero mean, unit std per column)
    Y: (N, d_out) float64, normalised state deltas

Regressors are registered by name (`@register_regressor("nn")`) so that a
saved model rebuilds its regressor from the name stored in the file.
Saved state is plain numpy arrays plus a JSON-able config: no pickle.
"""

from __future__ import annotations

from typing import Callable, ClassVar, Protocol, runtime_checkable

import numpy as np

ProgressFn = Callable[[int, int], None]  # (done, total)


@runtime_checkable
class Regressor(Protocol):
    name: ClassVar[str]
    #: what it offers beyond `predict` (`handplan.dynamics.uncertainty.Capability`): STEP_UNCERTAINTY
    #: is `predict_dist(X) -> (mean, std)` (B, d_out) each in normalised units; ROLLOUT_UNCERTAINTY
    #: comes with `propagation`, "members" (`predict_each`, an ensemble) or "moments"
    #: (`predict_moments`, moment matching for Gaussian inputs); CASADI is `to_casadi(kind)`
    capabilities: frozenset
    propagation: str | None

    def fit(self, X: np.ndarray, Y: np.ndarray, *, seed: int = 0,
            progress: ProgressFn | None = None) -> "Regressor":
        """Fit on (N, d_in) -> (N, d_out); returns self."""

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(B, d_in) -> (B, d_out) mean prediction. Must accept B = 1 cheaply."""

    def config(self) -> dict:
        """JSON-able hyperparameters and sizes needed to rebuild."""

    def arrays(self) -> dict[str, np.ndarray]:
        """The fitted state as named numpy arrays."""

    @classmethod
    def from_saved(cls, config: dict, arrays: dict[str, np.ndarray]) -> "Regressor":
        """Rebuild a fitted regressor from `config()` and `arrays()`."""


REGRESSORS: dict[str, type] = {}


def register_regressor(name: str):
    def deco(cls):
        cls.name = name
        REGRESSORS[name] = cls
        return cls

    return deco


def get_regressor_class(name: str) -> type:
    if name not in REGRESSORS:
        # registration happens on import of the implementing modules; they import this one (their protocol and
        # registry) and the GP imports scipy (about 1 s), so they are imported on the first lookup, not by
        # everything that imports the protocol
        import handplan.dynamics.gp  # noqa: F401
        import handplan.dynamics.knn  # noqa: F401
        import handplan.dynamics.nn  # noqa: F401
    if name not in REGRESSORS:
        raise KeyError(name)
    return REGRESSORS[name]
