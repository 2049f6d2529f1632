r"""MACBF's training loop (PyTorch), on :mod:`mpc_smg.env`.

As in the original (MIT-REALM/macbf ``cars/train.py``): every iteration rolls out one episode
with the current action network (no refinement), then updates the CBF network or the action
network (alternating every ``switch_every`` iterations) by Adam steps on the loss over that
episode's states (and, every other step, an earlier episode's: gcbf-pytorch's replay)

``10 (2 L_dang + L_safe + 2 L_dang_deriv + L_safe_deriv + 0.01 L_action)``

with ``L_dang = mean relu(h + eps)`` over dangerous pairs (in contact or within ``ttc`` of it,
:func:`baselines.macbf.dangerous_pairs`), ``L_safe = mean relu(-h)`` over the other pairs,
the derivative terms ``mean relu(-(h(x') - h(x) + dt alpha h(x)) [+ eps])`` over the same two
sets, and ``L_action = mean |residual|^2`` (the action network's correction to the nominal
control, in units of the limits). ``x'`` is the forward-Euler step of both robots of a pair
under their actions, so the derivative terms train both networks, jointly across agents.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from baselines.macbf import MacbfSettings, dangerous_pairs, next_neighbours
from baselines.modelfile import mlp_arrays, save_model
from baselines.nets import export_mlp, mlp
from baselines.nominal import path_target_velocity, track_velocity
from baselines.training import (
    Progress,
    resumable,
    save_checkpoint,
    seed_everything,
    training_env,
)
from mpc_smg.env import OWN_SIZE, PAIR_SIZE, SLOT_SIZE, ObservationSpec, StartNoise, pair_features

__all__ = ["MacbfNets", "MacbfRecipe", "macbf_losses", "train_macbf"]

EPS = 1e-3
"""Margin of the dangerous-set hinges (the original's ``eps = [1e-3, 0]``)."""


@dataclass(frozen=True)
class MacbfRecipe:
    episodes: int = 1500
    """Iterations (one rolled-out episode each); the original runs 70 000."""
    lr: float = 1e-3
    """Adam step (the original's 1e-4 is for 70 000 iterations; gcbf-pytorch uses 3e-4/1e-3)."""
    switch_every: int = 10
    inner_steps: int = 10
    """Adam steps per iteration, alternating this episode's batch and an earlier one (the
    replay of gcbf-pytorch's ``memory``; the original takes one step per iteration)."""
    memory: int = 20
    """Earlier episodes kept for those steps."""
    checkpoint_every: int = 50
    seed: int = 0
    start_position_noise: float = 0.05
    start_heading_noise: float = 0.1


class MacbfNets(nn.Module):
    """The CBF network (per pair) and the action network (per-neighbour features, max-pooled,
    then a head), sized as in the original (64-128-64-1; 64-128 and 64-128-64)."""

    def __init__(self) -> None:
        super().__init__()
        self.cbf = mlp([PAIR_SIZE, 64, 128, 64, 1])
        self.phi = mlp([SLOT_SIZE, 64, 128])
        self.head = mlp([128 + OWN_SIZE + 2, 64, 128, 64, 2])

    def residual(self, own: torch.Tensor, slots: torch.Tensor, u_nom: torch.Tensor,
                 scale: float) -> torch.Tensor:
        feats = torch.relu(self.phi(slots)) * slots[..., -1:]
        pooled = feats.max(dim=-2).values
        return scale * torch.tanh(self.head(torch.cat([pooled, own, u_nom], dim=-1)))

    def export(self) -> dict[str, np.ndarray]:
        return {**mlp_arrays("cbf", export_mlp(self.cbf)),
                **mlp_arrays("phi", export_mlp(self.phi)),
                **mlp_arrays("head", export_mlp(self.head))}


def _pairs(nets: MacbfNets, rel: torch.Tensor, vel: torch.Tensor, gap: torch.Tensor,
           theta: torch.Tensor, v: torch.Tensor, R: float, vmax: float) -> torch.Tensor:
    f = pair_features(rel[..., 0], rel[..., 1], vel[..., 0], vel[..., 1], gap, theta[:, None],
                      v[:, None], R, vmax, torch.cos, torch.sin)
    return nets.cbf(torch.stack(f, dim=-1))[..., 0]


def macbf_losses(nets: MacbfNets, batch: dict[str, torch.Tensor], settings: MacbfSettings,
                 dt: float, u_max: torch.Tensor, v_max: float, R: float
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted loss of one batch and its parts (see the module docstring).

    ``batch``: ``own`` (B, 6), ``slots`` (B, S, 6), ``u_nom`` (B, 2) in units of the limits,
    ``theta``, ``v`` (B,), now: ``rel``, ``vel`` (B, S, 2), ``gap``, ``mask``, ``dang`` (B, S);
    next: ``rel1`` (B, S, 2), ``gap1`` (B, S), ``nb`` (B, S) the batch row of the robot in a
    slot (-1: an obstacle or padding).
    """
    res = nets.residual(batch["own"], batch["slots"], batch["u_nom"], settings.residual_scale)
    z = torch.clamp(batch["u_nom"] + res, -1.0, 1.0)
    theta1 = batch["theta"] + dt * z[:, 0] * u_max[0]
    v1 = torch.clamp(batch["v"] + dt * z[:, 1] * u_max[1], 0.0, v_max)
    vel_robot = v1[:, None] * torch.stack([torch.cos(theta1), torch.sin(theta1)], dim=1)
    nb = batch["nb"]
    vel1 = torch.where((nb >= 0)[..., None], vel_robot[nb.clamp(min=0)],
                       torch.zeros_like(batch["vel"]))
    h = _pairs(nets, batch["rel"], batch["vel"], batch["gap"], batch["theta"], batch["v"], R,
               v_max)
    h1 = _pairs(nets, batch["rel1"], vel1, batch["gap1"], theta1, v1, R, v_max)
    deriv = h1 - h + dt * settings.alpha * h
    valid = batch["mask"] > 0
    dang = valid & batch["dang"]
    safe = valid & ~batch["dang"]

    def mean(x: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
        return (x * where).sum() / (where.sum() + 1e-5)

    parts = {
        "dang": mean(torch.relu(h + EPS), dang),
        "safe": mean(torch.relu(-h), safe),
        "dang_deriv": mean(torch.relu(-deriv + EPS), dang),
        "safe_deriv": mean(torch.relu(-deriv), safe),
        "action": (res**2).sum(dim=1).mean(),
    }
    loss = 10 * (2 * parts["dang"] + parts["safe"] + 2 * parts["dang_deriv"]
                 + parts["safe_deriv"] + 0.01 * parts["action"])
    stats = {k: float(v.detach()) for k, v in parts.items()}
    stats["acc_dang"] = float(mean((h < 0).float(), dang))
    stats["acc_safe"] = float(mean((h >= 0).float(), safe))
    stats["acc_deriv"] = float(mean((deriv >= 0).float(), valid))
    return loss, stats


def _rollout(env: Any, nets: MacbfNets, settings: MacbfSettings, seed: int
             ) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """One episode with the current action network; its samples, stacked, and its outcome."""
    env.reset(seed=seed)
    n = len(env.possible_agents)
    lim, dt = env.scenario.limits, env.scenario.dt
    u_max = np.array([lim.omega_max, lim.a_max])
    rows: dict[str, list[np.ndarray]] = {k: [] for k in (
        "own", "slots", "u_nom", "theta", "v", "rel", "vel", "gap", "mask", "dang", "rel1",
        "gap1", "nb")}
    steps, contact = 0, False
    while env.agents:
        base = len(rows["own"])
        for i in range(n):
            ob, state, others = env.observers[i], env.states[i], env.others(i)
            nb = ob.neighbours(state[:2], others)
            nxt = next_neighbours(ob, state, others, nb)
            u_nom = track_velocity(state, path_target_velocity(state, ob), dt, lim) / u_max
            global_j = np.where(nb.robot_index >= i, nb.robot_index + 1, nb.robot_index)
            slot_rows = np.concatenate([np.where(nb.robot_index >= 0, base + global_j, -1),
                                        np.full(len(nb.wall_index), -1)])
            for key, value in (("own", ob.own(state)), ("slots", ob.slots(state, nb)),
                               ("u_nom", u_nom), ("theta", state[2]), ("v", state[3]),
                               ("rel", nb.rel), ("vel", nb.vel), ("gap", nb.gap),
                               ("mask", nb.mask), ("dang", dangerous_pairs(nb, state,
                                                                           settings.ttc)),
                               ("rel1", nxt.rel), ("gap1", nxt.gap), ("nb", slot_rows)):
                rows[key].append(np.asarray(value))
        with torch.no_grad():
            own = torch.tensor(np.array(rows["own"][base:]), dtype=torch.float32)
            slots = torch.tensor(np.array(rows["slots"][base:]), dtype=torch.float32)
            u_nom = torch.tensor(np.array(rows["u_nom"][base:]), dtype=torch.float32)
            z = torch.clamp(u_nom + nets.residual(own, slots, u_nom, settings.residual_scale),
                            -1, 1).numpy()
        _, _, _, _, infos = env.step({a: z[i] * u_max for i, a in
                                      enumerate(env.possible_agents)})
        steps += 1
        contact = contact or any(info["contact"] for info in infos.values())
    batch = {k: torch.tensor(np.array(v), dtype=torch.long if k == "nb" else
                             torch.bool if k == "dang" else torch.float32)
             for k, v in rows.items()}
    outcome = "collision" if contact else ("success" if env.arrived.all() else "timeout")
    return batch, {"steps": steps, "outcome": outcome, "scene": env.scenario.name}


def train_macbf(work: Path, out: Path, recipe: MacbfRecipe,
                settings: MacbfSettings | None = None, spec: ObservationSpec | None = None,
                progress: Progress | None = None) -> dict[str, Any]:
    """Train (resuming from ``work/macbf.ckpt.pt``), then write the model file ``out``."""
    settings, spec = settings or MacbfSettings(), spec or ObservationSpec()
    ckpt_path = work / "macbf.ckpt.pt"
    seed_everything(recipe.seed)
    nets = MacbfNets()
    opt_cbf = torch.optim.Adam(nets.cbf.parameters(), lr=recipe.lr)
    opt_act = torch.optim.Adam([*nets.phi.parameters(), *nets.head.parameters()], lr=recipe.lr)
    history: list[dict[str, Any]] = []
    memory: list[dict[str, torch.Tensor]] = []
    seconds = 0.0
    state = resumable(ckpt_path, asdict(recipe))
    if state is not None:
        nets.load_state_dict(state["nets"])
        opt_cbf.load_state_dict(state["opt_cbf"])
        opt_act.load_state_dict(state["opt_act"])
        history, seconds, memory = state["history"], state["seconds"], state["memory"]
        torch.set_rng_state(state["torch_rng"])
    env = training_env(spec, StartNoise(recipe.start_position_noise, recipe.start_heading_noise))
    scen = env.scenarios[0]
    u_max = torch.tensor([scen.limits.omega_max, scen.limits.a_max])
    t0 = time.perf_counter() - seconds
    for episode in range(len(history), recipe.episodes):
        batch, outcome = _rollout(env, nets, settings, recipe.seed * 1_000_003 + episode)
        opt = opt_cbf if (episode // recipe.switch_every) % 2 == 0 else opt_act
        for step in range(recipe.inner_steps):
            use = batch if step % 2 == 0 or not memory else memory[
                int(torch.randint(len(memory), ()))]
            loss, step_stats = macbf_losses(nets, use, settings, scen.dt, u_max,
                                            scen.limits.v_max, spec.sensing_radius)
            if step == 0:
                stats = step_stats
            opt_cbf.zero_grad(set_to_none=True)
            opt_act.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        memory = [*memory, batch][-recipe.memory:]
        history.append({"episode": episode, **stats, **outcome})
        done = episode + 1
        if done % recipe.checkpoint_every == 0 or done == recipe.episodes:
            save_checkpoint(ckpt_path, {
                "recipe": asdict(recipe), "nets": nets.state_dict(),
                "opt_cbf": opt_cbf.state_dict(), "opt_act": opt_act.state_dict(),
                "history": history, "memory": memory, "seconds": time.perf_counter() - t0,
                "torch_rng": torch.get_rng_state()})
        if progress is not None:
            recent = history[-50:]
            rate = sum(h["outcome"] == "collision" for h in recent) / len(recent)
            progress(f"macbf (loss {stats['safe'] + stats['dang']:.3f}, collisions "
                     f"{rate:.0%} of the last {len(recent)})", done, recipe.episodes)
    seconds = time.perf_counter() - t0
    save_model(out, "macbf", spec, {"macbf": settings.to_json(), "recipe": asdict(recipe),
                                   "train_seconds": seconds}, nets.export())
    return {"history": history, "seconds": seconds, "model": str(out)}
