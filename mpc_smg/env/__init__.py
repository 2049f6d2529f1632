"""A PettingZoo Parallel API environment over the simulator (:mod:`mpc_smg.env.parallel`) and
the decentralised observation it shares with the learned baselines
(:mod:`mpc_smg.env.observation`). No deep-learning framework is imported here."""

from mpc_smg.env.observation import (
    OWN_SIZE,
    PAIR_SIZE,
    SLOT_SIZE,
    Neighbours,
    ObservationSpec,
    Observer,
    pair_features,
)
from mpc_smg.env.parallel import NavigationEnv, RewardWeights, StartNoise, parallel_env

__all__ = [
    "OWN_SIZE",
    "PAIR_SIZE",
    "SLOT_SIZE",
    "NavigationEnv",
    "Neighbours",
    "ObservationSpec",
    "Observer",
    "RewardWeights",
    "StartNoise",
    "pair_features",
    "parallel_env",
]
