"""PIC at run time: the shared actor's numpy forward pass on the decentralised observation.

PIC learns safety only through its reward (:mod:`mpc_smg.env.parallel`): it has no constraint
and no fallback, so whatever the actor outputs (clipped to the limits by the simulator's rule)
is applied. The trainer is :mod:`baselines.pic_train`.
"""

from __future__ import annotations

import numpy as np

from baselines.mlp import MLP
from baselines.modelfile import BaselineModel, mlp_layers
from baselines.observing import ObservingController
from mpc_smg.control.controllers.base import Observation, StepInfo
from mpc_smg.model.dynamics import clip_control

__all__ = ["PicController"]


class PicController(ObservingController):
    """PIC's actor for one robot (the Controller protocol of :mod:`mpc_smg.control`)."""

    name = "pic"

    def __init__(self, model: BaselineModel) -> None:
        super().__init__(model.spec)
        self.actor = MLP(mlp_layers(model, "actor"))

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        o = self._observer()(obs.state, obs.others)
        u = np.tanh(self.actor(o)) * self.u_max
        lim = self.setup.limits
        return clip_control(u, obs.state[3], self.setup.dt, lim.a_max, lim.omega_max,
                            lim.v_max), StepInfo()
