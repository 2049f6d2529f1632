r"""PIC (Liu et al. 2020, "PIC: Permutation Invariant Critic for Multi-Agent Deep Reinforcement
Learning"): MADDPG with one actor shared by the robots and a permutation-invariant critic,
trained on :mod:`mpc_smg.env`.

- **actor** ``mu(o_i)``: the robot's own observation to ``(omega, a)`` in units of the limits
  (tanh), shared by every robot, so it runs decentralised (numpy at run time,
  :mod:`baselines.pic`);
- **critic** ``Q(o_1..o_n, a_1..a_n)``: a graph network over the robots' observation-action
  pairs on the fully connected graph (PIC's setting): two message-passing layers
  ``h_i <- relu(W h_i + V mean_j h_j)``, then max (or mean) pooling over the robots and an MLP.
  Renumbering the robots permutes the nodes and leaves ``Q`` unchanged (a test checks it);
- **learning**: the team reward (mean of the robots' rewards), a replay buffer, target networks
  with Polyak averaging, Gaussian exploration decaying linearly, uniform random actions while the
  buffer warms up; MADDPG's updates (critic on ``r + gamma (1 - terminal) Q'(o', mu'(o'))``,
  actor on ``-Q(o, mu(o))``, gradients clipped at 0.5). A truncation at the episode's duration is
  not terminal.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from baselines.errors import BaselineError
from baselines.modelfile import mlp_arrays, save_model
from baselines.nets import export_mlp, mlp
from baselines.training import (
    Progress,
    resumable,
    save_checkpoint,
    seed_everything,
    training_env,
)
from mpc_smg.env import ObservationSpec, StartNoise

__all__ = ["PicActor", "PicCritic", "PicRecipe", "train_pic"]


@dataclass(frozen=True)
class PicRecipe:
    episodes: int = 1000
    """Episodes of at most ``duration / dt`` = 90 steps (PIC's default: 60 000 of 25 steps)."""
    batch_size: int = 256
    buffer: int = 50_000
    gamma: float = 0.95
    tau: float = 0.01
    lr_actor: float = 1e-4
    lr_critic: float = 1e-3
    update_every: int = 4
    """Environment steps between two updates (of the critic, then the actor)."""
    warmup: int = 2000
    """Steps of uniform random actions before learning starts."""
    noise_start: float = 0.3
    noise_end: float = 0.05
    """Std of the Gaussian exploration noise (units of the limits), linear over the episodes."""
    pool: Literal["max", "mean"] = "max"
    hidden: int = 128
    checkpoint_every: int = 100
    seed: int = 0
    start_position_noise: float = 0.05
    start_heading_noise: float = 0.1


class PicActor(nn.Module):
    def __init__(self, obs_size: int) -> None:
        super().__init__()
        self.net = mlp([obs_size, 64, 64, 2])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class PicCritic(nn.Module):
    """``Q`` of (B, n, obs) observations and (B, n, 2) actions: (B,)."""

    def __init__(self, obs_size: int, hidden: int = 128, pool: str = "max") -> None:
        super().__init__()
        if pool not in ("max", "mean"):
            raise BaselineError(f"pool: {pool!r} is not max or mean")
        self.pool = pool
        self.self1, self.nbr1 = nn.Linear(obs_size + 2, hidden), nn.Linear(obs_size + 2, hidden,
                                                                           bias=False)
        self.self2, self.nbr2 = nn.Linear(hidden, hidden), nn.Linear(hidden, hidden, bias=False)
        self.out = mlp([hidden, hidden, 1])

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        h = torch.relu(self.self1(x) + self.nbr1(x.mean(dim=1, keepdim=True)))
        h = torch.relu(self.self2(h) + self.nbr2(h.mean(dim=1, keepdim=True)))
        pooled = h.max(dim=1).values if self.pool == "max" else h.mean(dim=1)
        return self.out(pooled)[:, 0]


def _soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.mul_(1 - tau).add_(tau * s)


class _Buffer:
    def __init__(self, size: int, n: int, obs: int) -> None:
        self.o = np.zeros((size, n, obs), np.float32)
        self.a = np.zeros((size, n, 2), np.float32)
        self.r = np.zeros(size, np.float32)
        self.o2 = np.zeros((size, n, obs), np.float32)
        self.d = np.zeros(size, np.float32)
        self.count = 0

    def add(self, o: np.ndarray, a: np.ndarray, r: float, o2: np.ndarray, d: bool) -> None:
        k = self.count % len(self.r)
        self.o[k], self.a[k], self.r[k], self.o2[k], self.d[k] = o, a, r, o2, d
        self.count += 1

    def sample(self, rng: np.random.Generator, batch: int) -> list[torch.Tensor]:
        idx = rng.integers(min(self.count, len(self.r)), size=batch)
        return [torch.from_numpy(x[idx]) for x in (self.o, self.a, self.r, self.o2, self.d)]


def train_pic(work: Path, out: Path, recipe: PicRecipe, spec: ObservationSpec | None = None,
              progress: Progress | None = None) -> dict[str, Any]:
    """Train (resuming from ``work/pic.ckpt.pt``), then write the model file ``out``."""
    spec = spec or ObservationSpec()
    ckpt_path = work / "pic.ckpt.pt"
    seed_everything(recipe.seed)
    env = training_env(spec, StartNoise(recipe.start_position_noise, recipe.start_heading_noise))
    n, D = len(env.possible_agents), spec.size
    lim = env.scenarios[0].limits
    u_max = np.array([lim.omega_max, lim.a_max])
    actor, critic = PicActor(D), PicCritic(D, recipe.hidden, recipe.pool)
    actor_t, critic_t = PicActor(D), PicCritic(D, recipe.hidden, recipe.pool)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    opt_a = torch.optim.Adam(actor.parameters(), lr=recipe.lr_actor)
    opt_c = torch.optim.Adam(critic.parameters(), lr=recipe.lr_critic)
    buffer = _Buffer(recipe.buffer, n, D)
    rng = np.random.default_rng(recipe.seed)
    history: list[dict[str, Any]] = []
    steps, seconds = 0, 0.0
    state = resumable(ckpt_path, asdict(recipe))
    if state is not None:
        for module, key in ((actor, "actor"), (critic, "critic"), (actor_t, "actor_t"),
                            (critic_t, "critic_t"), (opt_a, "opt_a"), (opt_c, "opt_c")):
            module.load_state_dict(state[key])
        buffer.__dict__.update(state["buffer"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        history, steps, seconds = state["history"], state["steps"], state["seconds"]

    def update() -> dict[str, float]:
        o, a, r, o2, d = buffer.sample(rng, recipe.batch_size)
        with torch.no_grad():
            target = r + recipe.gamma * (1 - d) * critic_t(o2, actor_t(o2))
        loss_c = nn.functional.mse_loss(critic(o, a), target)
        opt_c.zero_grad(set_to_none=True)
        loss_c.backward()
        nn.utils.clip_grad_norm_(critic.parameters(), 0.5)
        opt_c.step()
        loss_a = -critic(o, actor(o)).mean()
        opt_a.zero_grad(set_to_none=True)
        loss_a.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), 0.5)
        opt_a.step()
        _soft_update(actor_t, actor, recipe.tau)
        _soft_update(critic_t, critic, recipe.tau)
        return {"critic_loss": float(loss_c.detach()), "actor_loss": float(loss_a.detach())}

    t0 = time.perf_counter() - seconds
    for episode in range(len(history), recipe.episodes):
        frac = episode / max(recipe.episodes - 1, 1)
        sigma = recipe.noise_start + (recipe.noise_end - recipe.noise_start) * frac
        obs, _ = env.reset(seed=recipe.seed * 1_000_003 + episode)
        o = np.stack([obs[a] for a in env.possible_agents])
        ret, contact, losses = 0.0, False, []
        while env.agents:
            if steps < recipe.warmup:
                act = rng.uniform(-1, 1, size=(n, 2))
            else:
                with torch.no_grad():
                    act = actor(torch.from_numpy(o)).numpy()
                act = np.clip(act + rng.normal(0, sigma, size=act.shape), -1, 1)
            obs, rewards, terms, _, infos = env.step(
                {a: act[i] * u_max for i, a in enumerate(env.possible_agents)})
            o2 = np.stack([obs[a] for a in env.possible_agents])
            r = float(np.mean([rewards[a] for a in env.possible_agents]))
            buffer.add(o, act, r, o2, any(terms.values()))
            o, ret, steps = o2, ret + r, steps + 1
            contact = contact or any(i["contact"] for i in infos.values())
            if steps >= recipe.warmup and steps % recipe.update_every == 0:
                losses.append(update())
        outcome = "collision" if contact else ("success" if env.arrived.all() else "timeout")
        row: dict[str, Any] = {"episode": episode, "return": ret, "outcome": outcome,
                               "scene": env.scenario.name, "steps": env.t, "sigma": sigma}
        if losses:
            row.update({k: float(np.mean([x[k] for x in losses])) for k in losses[0]})
        history.append(row)
        done = episode + 1
        if done % recipe.checkpoint_every == 0 or done == recipe.episodes:
            save_checkpoint(ckpt_path, {
                "recipe": asdict(recipe), "actor": actor.state_dict(),
                "critic": critic.state_dict(), "actor_t": actor_t.state_dict(),
                "critic_t": critic_t.state_dict(), "opt_a": opt_a.state_dict(),
                "opt_c": opt_c.state_dict(), "buffer": dict(buffer.__dict__),
                "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "history": history, "steps": steps, "seconds": time.perf_counter() - t0})
        if progress is not None:
            recent = history[-50:]
            rate = sum(h["outcome"] == "collision" for h in recent) / len(recent)
            progress(f"pic (return {np.mean([h['return'] for h in recent]):.1f}, collisions "
                     f"{rate:.0%} of the last {len(recent)})", done, recipe.episodes)
    seconds = time.perf_counter() - t0
    save_model(out, "pic", spec, {"recipe": asdict(recipe), "train_seconds": seconds},
               mlp_arrays("actor", export_mlp(actor.net)))
    return {"history": history, "seconds": seconds, "model": str(out)}
