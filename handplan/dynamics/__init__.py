"""Transition models behind one protocol (`model`): learned ones (`learned`: an NN ensemble, the GP
kinds, k-NN over a regressor), the simulated hand as a model (`sim_model`), transferred and
sim-prior models (`transfer`, `priors`), their training and files. The simulator itself is
`handplan.sim`.

    from handplan.dynamics import Capability, load_model
    m = load_model("models/cyl35_nn.npz")
    m.predict(states, actions, episode_start)     # (B, 13) rows in and out
    m.rollout(start_state, actions, episode_start) # (H + 1, 13)
    if Capability.ROLLOUT_UNCERTAINTY in m.capabilities:
        d = m.rollout_dist(starts, actions, episode_start)  # d.mean (B, H + 1, 13), d.cov (B, H + 1, k, k)
"""

from handplan.dynamics.loading import load_model
from handplan.dynamics.learned import LearnedModel
from handplan.dynamics.model import TransitionModel
from handplan.dynamics.sim_model import SimModel
from handplan.dynamics.uncertainty import Capability, CapabilityError, RolloutDistribution, require

__all__ = ["Capability", "CapabilityError", "LearnedModel", "RolloutDistribution", "SimModel", "TransitionModel",
           "load_model", "require"]
