r"""What a robot observes of the others: Gaussian noise and a delay, seeded.

Each robot measures its own state exactly. What it observes of another robot ``j`` at step
``t`` is ``j``'s state ``delay`` steps earlier (the initial state before that), plus independent
zero-mean Gaussian noise for each observer, each observed robot and each step:

.. math::

    \hat x_j = x_j(\max(t - d, 0)) + (\epsilon_x, \epsilon_y, \epsilon_\theta, \epsilon_v),
    \qquad \epsilon_{x,y} \sim N(0, \sigma_p^2),\ \epsilon_\theta \sim N(0, \sigma_\theta^2),\
    \epsilon_v \sim N(0, \sigma_v^2),

with the observed speed clipped at 0 (no robot reverses, and a speed below 0 means nothing to a
controller). Radii are known exactly. :func:`perceive` is the one noise model: the simulator
calls it for one episode, and a batched simulator may call it on ``(episodes, robots, 4)``
arrays. The margin a controller keeps for it is
:func:`mpc_smg.control.safety.sensing_margin`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpc_smg.errors import ScenarioError

__all__ = ["Sensing", "perceive", "predict_forward"]


@dataclass(frozen=True)
class Sensing:
    """The noise and delay of every robot's observation of the others (none by default)."""

    position: float = 0.0
    """m; standard deviation of the noise on each observed coordinate."""
    heading: float = 0.0
    """rad; standard deviation of the noise on an observed heading."""
    speed: float = 0.0
    """m/s; standard deviation of the noise on an observed speed."""
    delay: int = 0
    """Steps by which the observations lag behind the true states."""

    def __post_init__(self) -> None:
        for name, flag in (("position", "--noise-pos"), ("heading", "--noise-heading"),
                           ("speed", "--noise-speed")):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ScenarioError(f"{flag}: the noise's standard deviation must be a finite "
                                    f"number >= 0, got {value!r}")
        if not isinstance(self.delay, int) or isinstance(self.delay, bool) or self.delay < 0:
            raise ScenarioError(f"--delay: must be a whole number of steps >= 0, got "
                                f"{self.delay!r}")

    @property
    def noisy(self) -> bool:
        return self.position > 0 or self.heading > 0 or self.speed > 0

    @property
    def exact(self) -> bool:
        """No noise and no delay: observations are the true states."""
        return not self.noisy and self.delay == 0

    def to_dict(self) -> dict[str, float | int]:
        return {"position": self.position, "heading": self.heading, "speed": self.speed,
                "delay": self.delay}


def perceive(states: np.ndarray, sensing: Sensing, rng: np.random.Generator) -> np.ndarray:
    """``states`` (``(..., n, 4)``, the states an observer sees, already delayed) with noise:
    ``(..., n_observers = n, n, 4)``, the view of each robot ``i`` in row ``i`` (its own row
    included; the caller drops it). One draw of ``rng`` per call."""
    states = np.asarray(states, float)
    n = states.shape[-2]
    view = np.repeat(states[..., None, :, :], n, axis=-3)
    if not sensing.noisy:
        return view
    scale = np.array([sensing.position, sensing.position, sensing.heading, sensing.speed])
    view = view + rng.standard_normal(view.shape) * scale
    view[..., 3] = np.maximum(view[..., 3], 0.0)
    return view


def predict_forward(others: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """Observed robots ``(k, >= 4)`` moved ``steps`` steps on at their observed speed and
    heading: what a robot that knows its observations lag by ``steps`` takes them to be now."""
    if steps <= 0 or len(others) == 0:
        return others
    ahead = np.array(others, dtype=float, copy=True)
    reach = steps * dt * ahead[:, 3]
    ahead[:, 0] += reach * np.cos(ahead[:, 2])
    ahead[:, 1] += reach * np.sin(ahead[:, 2])
    return ahead
