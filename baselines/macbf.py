r"""MACBF (Qin et al. 2021, "Learning Safe Multi-Agent Control with Decentralized Neural Barrier
Certificates") on the unicycle with speed, at run time: numpy only.

Per robot and step (:meth:`MacbfController.act`):

1. the slots of the decentralised observation (:class:`mpc_smg.env.observation.Observer`): the
   nearest robots and obstacle points within the sensing radius;
2. the action network: a per-neighbour network on the slots, max-pooled over the neighbours,
   then a head on the pooled vector, the own block and the nominal control, whose bounded
   output is added to the nominal path-tracking control (:mod:`baselines.nominal`);
3. the per-pair CBF network ``h`` on each neighbour's
   :func:`~mpc_smg.env.observation.pair_features`, and the **test-time refinement** of the
   original: while some pair breaks the discrete derivative condition
   ``h(x') - h(x) + dt alpha h(x) >= 0`` (others predicted at constant velocity), a
   gradient step on the control against the sum of the violations, up to ``refine_loops``
   steps. The gradient ``dh/du`` is exact and needs no autograd:
   ``u`` moves only the next heading and speed (forward Euler), and the network's input gradient
   is :meth:`baselines.mlp.MLP.value_and_grad`.

MACBF has no safe fallback of its own: a violation left after the refinement is applied as the
method would, and recorded in the step info (``solver_status = "cbf-violated"``,
``extras["cbf_violations"]``), so the table's collisions are the method's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from baselines.mlp import MLP
from baselines.modelfile import BaselineModel, mlp_layers
from baselines.nominal import path_target_velocity, track_velocity
from baselines.observing import ObservingController
from mpc_smg.control.controllers.base import Observation, StepInfo
from mpc_smg.env.observation import Neighbours, Observer, pair_features
from mpc_smg.model.dynamics import clip_control

__all__ = ["MacbfController", "MacbfPolicy", "MacbfSettings", "dangerous_pairs",
           "next_neighbours"]


@dataclass(frozen=True)
class MacbfSettings:
    """MACBF's constants (the original's ``cars/config.py`` where it has one)."""

    alpha: float = 1.0
    """Class-K rate of the derivative condition (``ALPHA_CBF``)."""
    ttc: float = 2.0
    """s: a pair closer than this to contact at constant velocity is dangerous
    (``TIME_TO_COLLISION``)."""
    refine_loops: int = 50
    """Gradient steps of the test-time refinement (``REFINE_LOOPS``)."""
    refine_lr: float = 0.3
    """Step of the refinement on the control in units of the limits (``REFINE_LEARNING_RATE``)."""
    residual_scale: float = 2.0
    """The action network adds at most this many times the limits to the nominal control."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def next_neighbours(observer: Observer, state: np.ndarray, others: np.ndarray,
                    nb: Neighbours) -> Neighbours:
    """The same slots one step later, with the robot's next position (forward Euler moves the
    position by the current speed and heading, whatever the control) and the other robots
    moved at constant velocity; the velocities in it are the current ones."""
    dt = observer.setup.dt
    p_next = state[:2] + dt * state[3] * np.array([np.cos(state[2]), np.sin(state[2])])
    moved = others.copy()
    if len(moved):
        moved[:, 0] += dt * moved[:, 3] * np.cos(moved[:, 2])
        moved[:, 1] += dt * moved[:, 3] * np.sin(moved[:, 2])
    return observer.neighbours(p_next, moved, (nb.robot_index, nb.wall_index))


def dangerous_pairs(nb: Neighbours, state: np.ndarray, ttc: float) -> np.ndarray:
    """(S,) MACBF's dangerous set: in contact now, or in contact within ``ttc`` at constant
    relative velocity (the original's ``ttc_dangerous_mask``)."""
    w = nb.vel - state[3] * np.array([np.cos(state[2]), np.sin(state[2])])
    dist = np.hypot(nb.rel[:, 0], nb.rel[:, 1])
    reach = dist - nb.gap  # the distance between centres (or to the surface) at contact
    ww = np.einsum("ij,ij->i", w, w)
    t = np.clip(-np.einsum("ij,ij->i", nb.rel, w) / np.maximum(ww, 1e-12), 0.0, ttc)
    closest = np.hypot(nb.rel[:, 0] + t * w[:, 0], nb.rel[:, 1] + t * w[:, 1])
    return (nb.mask > 0) & ((nb.gap < 0) | (closest < reach))


class MacbfPolicy:
    """The three networks of a MACBF model file, in numpy."""

    def __init__(self, model: BaselineModel) -> None:
        self.model = model
        self.settings = MacbfSettings(**model.settings["macbf"])
        self.cbf = MLP(mlp_layers(model, "cbf"))
        self.phi = MLP(mlp_layers(model, "phi"))
        self.head = MLP(mlp_layers(model, "head"))

    def residual(self, own: np.ndarray, slots: np.ndarray, u_nom_n: np.ndarray) -> np.ndarray:
        """The action network's bounded correction in units of the limits."""
        feats = np.maximum(self.phi(slots), 0.0) * slots[:, -1:]
        pooled = feats.max(axis=0) if len(feats) else np.zeros(self.phi.layers[-1][0].shape[1])
        out = self.head(np.concatenate([pooled, own, u_nom_n]))
        return self.settings.residual_scale * np.tanh(out)


class MacbfController(ObservingController):
    """MACBF for one robot (the Controller protocol of :mod:`mpc_smg.control.controllers`)."""

    name = "macbf"

    def __init__(self, model: BaselineModel) -> None:
        super().__init__(model.spec)
        self.policy = MacbfPolicy(model)

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        ob, state = self._observer(), np.asarray(obs.state, dtype=float)
        others = np.asarray(obs.others, dtype=float).reshape(-1, 5)
        lim, dt = self.setup.limits, self.setup.dt
        ob.progress(state[:2])
        nb = ob.neighbours(state[:2], others)
        u_nom = track_velocity(state, path_target_velocity(state, ob), dt, lim)
        z = np.clip(u_nom / self.u_max + self.policy.residual(
            ob.own(state), ob.slots(state, nb), u_nom / self.u_max), -1.0, 1.0)
        z, steps, violations = self.refine(state, nb, next_neighbours(ob, state, others, nb), z)
        u = clip_control(z * self.u_max, state[3], dt, lim.a_max, lim.omega_max, lim.v_max)
        status = "cbf-violated" if violations else "ok"
        return u, StepInfo(solver_status=status, iterations=steps,
                           extras={"refine_steps": float(steps),
                                   "cbf_violations": float(violations)})

    def refine(self, state: np.ndarray, nb: Neighbours, nxt: Neighbours, z: np.ndarray
               ) -> tuple[np.ndarray, int, int]:
        """Gradient steps on the control ``z`` (units of the limits) against the derivative
        condition's violations; returns ``z``, the steps taken and the violations left."""
        keep = nb.mask > 0
        if not keep.any():
            return z, 0, 0
        s, R, vmax = self.policy.settings, self.spec.sensing_radius, self.setup.limits.v_max
        dt, theta, v = self.setup.dt, state[2], state[3]
        now = np.stack(pair_features(nb.rel[keep, 0], nb.rel[keep, 1], nb.vel[keep, 0],
                                     nb.vel[keep, 1], nb.gap[keep], theta, v, R, vmax), axis=1)
        h = self.policy.cbf(now)[:, 0]
        floor = h - dt * s.alpha * h  # the condition: h(x') >= (1 - dt alpha) h(x)
        rel, vel, gap = nxt.rel[keep], nxt.vel[keep], nxt.gap[keep]

        def after(z: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, float]:
            th1 = theta + dt * z[0] * self.u_max[0]
            v1 = v + dt * z[1] * self.u_max[1]
            f = pair_features(rel[:, 0], rel[:, 1], vel[:, 0], vel[:, 1], gap, th1, v1, R, vmax)
            h1, g = self.policy.cbf.value_and_grad(np.stack(f, axis=1))
            return f, h1 < floor, g, v1

        for step in range(s.refine_loops):
            f, bad, g, v1 = after(z)
            if not bad.any():
                return z, step, 0
            # d features / d theta' and / d v' (pair_features differentiated by hand)
            dth = g[:, 0] * f[1] - g[:, 1] * f[0] + g[:, 2] * f[3] - g[:, 3] * (f[2] + v1 / vmax)
            dv = -g[:, 2] / vmax
            grad = -np.array([dth[bad].sum() * dt * self.u_max[0],
                              dv[bad].sum() * dt * self.u_max[1]])
            z = np.clip(z - s.refine_lr * grad, -1.0, 1.0)
        return z, s.refine_loops, int(after(z)[1].sum())
