"""What the two learned baselines share at run time: one decentralised :class:`Observer` per
robot, made at ``reset`` from the model's observation spec, and the limits as the scale of the
networks' outputs."""

from __future__ import annotations

import numpy as np

from mpc_smg.control.controllers.base import RobotSetup
from mpc_smg.env.observation import ObservationSpec, Observer

__all__ = ["ObservingController"]


class ObservingController:
    """Base of :class:`~baselines.macbf.MacbfController` and
    :class:`~baselines.pic.PicController`."""

    name = ""

    def __init__(self, spec: ObservationSpec) -> None:
        self.spec = spec
        self.observer: Observer | None = None

    def reset(self, setup: RobotSetup) -> None:
        self.setup = setup
        self.observer = Observer(self.spec, setup)
        self.u_max = np.array([setup.limits.omega_max, setup.limits.a_max])

    def _observer(self) -> Observer:
        """The robot's observer (``act`` before ``reset`` is a programming error)."""
        if self.observer is None:
            raise RuntimeError(f"{self.name}: act() before reset()")
        return self.observer
