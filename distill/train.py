"""``smg train``: LiveNet or BarrierNet, end to end through the QP layer (torch).

* Loss: mean squared error between the expert's ``u*`` and the QP's output ``u``, each input
  scaled by its limit (``omega / omega_max``, ``a / a_max``) so both count alike; plus a small
  penalty (weight :data:`CLAMP_WEIGHT`) on the part of ``u_ref`` outside the actuator box, which
  the QP clips away (as :func:`mpc_smg.control.safety.step_qp` does) and so would get no gradient.
* Split **by perturbation** (episode), not by sample: ``val_fraction`` of the episodes,
  drawn with the seed, are held out for validation and early stopping.
* Adam, learning rate 1e-3, at most 30 epochs (the paper's settings), batch 256 (the paper uses
  64; 256 gives the same validation loss here in a quarter of the steps, which matters on two
  cores); early stopping when the validation loss has not improved for ``patience`` epochs; the
  best epoch is exported.
* Inputs are standardised with scikit-learn's ``StandardScaler`` fitted on the training split.
  Features that never vary in the training data (e.g. the slots of a third robot when every
  episode has two) get zero first-layer weights: they receive no gradient, so they stay zero
  and the model ignores them at run time instead of applying untrained weights to them.
* Seeded (torch, numpy, split); float64 throughout so the runtime's numpy forward pass and QP
  reproduce the trained model's ``u`` to 1e-5.
* Interruptible and resumable: a checkpoint (``OUT.ckpt.pt``) is written after every epoch; a
  rerun with the same data and settings continues from it. Ctrl-C stops after saving it.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.preprocessing import StandardScaler

from distill.dataset import DatasetArrays, load_dataset
from distill.errors import TrainingError
from distill.export import save_model
from distill.model import LiveNet, head_names
from distill.qp_spec import QpSpec
from mpc_smg import __version__
from mpc_smg.control.safety import SafetySpec

__all__ = ["CLAMP_WEIGHT", "TrainConfig", "TrainResult", "model_arrays", "model_from_file",
           "split_episodes",
           "to_tensors", "train"]

CLAMP_WEIGHT = 0.1


@dataclass(frozen=True)
class TrainConfig:
    model: str = "livenet"
    epochs: int = 30
    batch_size: int = 256
    lr: float = 1e-3
    patience: int = 5
    val_fraction: float = 0.15
    seed: int = 0
    threads: int = 2
    liveness_margin: float = QpSpec.liveness_margin
    penalty_floor: float = QpSpec.penalty_floor
    penalty_max: float | None = QpSpec.penalty_max
    max_samples: int | None = None
    """Use at most this many training samples (whole episodes, in seeded order); None: all."""


@dataclass
class TrainResult:
    path: Path
    best_epoch: int
    best_val_loss: float
    epochs_run: int
    seconds: float
    n_train: int
    n_val: int
    history: list[dict[str, float]]
    stopped: str


def split_episodes(data: DatasetArrays, val_fraction: float, seed: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices of the training and validation episodes (split by perturbation)."""
    eps = np.unique(data.episode)
    rng = np.random.default_rng(seed)
    rng.shuffle(eps)
    n_val = max(1, round(val_fraction * len(eps))) if len(eps) > 1 else 0
    val_eps = set(eps[:n_val].tolist())
    is_val = np.array([e in val_eps for e in data.episode])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def to_tensors(data: DatasetArrays, idx: np.ndarray | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    sel = slice(None) if idx is None else idx
    z = torch.as_tensor(data.z[sel], dtype=torch.float64)
    u = torch.as_tensor(data.u[sel], dtype=torch.float64)
    terms = {k: torch.as_tensor(v[sel], dtype=torch.float64) for k, v in data.terms.items()}
    return z, u, terms


def model_arrays(net: LiveNet) -> dict[str, np.ndarray]:
    """The export arrays (fused heads, ``x @ W`` convention) of a trained network."""
    names = head_names(net.qp.liveness)
    W1 = [net.layer(n, 0).weight.detach().numpy().T for n in names]
    b1 = [net.layer(n, 0).bias.detach().numpy() for n in names]
    width = W1[0].shape[1]
    W2 = np.zeros((width * len(names), 2 * len(names)))
    for k, n in enumerate(names):
        W2[k * width:(k + 1) * width, 2 * k:2 * k + 2] = net.layer(n, 2).weight.detach().numpy().T
    b2 = np.concatenate([net.layer(n, 2).bias.detach().numpy() for n in names])
    return {"shared.W": net.shared.weight.detach().numpy().T.copy(),
            "shared.b": net.shared.bias.detach().numpy().copy(),
            "heads.W1": np.concatenate(W1, axis=1), "heads.b1": np.concatenate(b1),
            "heads.W2": W2, "heads.b2": b2,
            "scaler.mean": net.z_mean.numpy().copy(), "scaler.scale": net.z_scale.numpy().copy(),
            "u_scale": net.u_scale.numpy().copy()}


def _loss(net: LiveNet, z: torch.Tensor, u_star: torch.Tensor, terms: dict[str, torch.Tensor]
          ) -> tuple[torch.Tensor, torch.Tensor]:
    u, _, out = net(z, terms)
    scale = net.u_scale
    mse = (((u - u_star) / scale) ** 2).sum(1).mean()
    u_ref = out["u_ref"]
    excess = u_ref - torch.minimum(torch.maximum(u_ref, terms["lb"]), terms["ub"])
    return mse + CLAMP_WEIGHT * ((excess / scale) ** 2).sum(1).mean(), mse


def _batches(n: int, size: int, gen: torch.Generator) -> list[torch.Tensor]:
    perm = torch.randperm(n, generator=gen)
    return list(torch.split(perm, size))


def _evaluate(net: LiveNet, z: torch.Tensor, u: torch.Tensor, terms: dict[str, torch.Tensor],
              size: int = 4096) -> float:
    total, n = 0.0, z.shape[0]
    with torch.no_grad():
        for s in range(0, n, size):
            sl = slice(s, s + size)
            _, mse = _loss(net, z[sl], u[sl], {k: v[sl] for k, v in terms.items()})
            total += float(mse) * (min(s + size, n) - s)
    return total / max(n, 1)


def _fingerprint(fp: dict[str, Any]) -> dict[str, Any]:
    """What must match to resume: everything but the epoch budget and the patience (a run may
    be resumed with more epochs, or with fewer to export the best epoch so far)."""
    config = {k: v for k, v in fp.get("config", {}).items() if k not in ("epochs", "patience")}
    return {**fp, "config": config}


def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(data_dir: str | Path | list[Path], out: str | Path, config: TrainConfig,
          progress: Callable[[str, int, int], None] | None = None,
          resume: bool = True, command: str = "") -> TrainResult:
    """Train, early-stop, export the best epoch to ``out``; see the module docstring."""
    if config.model not in ("livenet", "barriernet"):
        raise TrainingError(f"--model: unknown {config.model!r}; choose livenet or barriernet")
    t_start = time.perf_counter()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, config.threads))
    torch.manual_seed(config.seed)
    data = load_dataset(data_dir)
    tr_idx, va_idx = split_episodes(data, config.val_fraction, config.seed)
    if config.max_samples is not None and len(tr_idx) > config.max_samples:
        tr_idx = tr_idx[: config.max_samples]
    if len(tr_idx) == 0:
        raise TrainingError(f"{data_dir}: no training samples")
    qp = QpSpec(liveness=config.model == "livenet", liveness_margin=config.liveness_margin,
                penalty_floor=config.penalty_floor, penalty_max=config.penalty_max)
    safety = SafetySpec()
    scaler = StandardScaler().fit(data.z[tr_idx])
    u_scale = (float(np.max(np.abs(np.r_[data.terms["lb"][:, 0], data.terms["ub"][:, 0]]))),
               float(np.max(np.abs(np.r_[data.terms["lb"][:, 1], data.terms["ub"][:, 1]]))))
    net = LiveNet(data.z.shape[1], u_scale, qp, safety).double()
    net.set_scaler(torch.as_tensor(scaler.mean_), torch.as_tensor(scaler.scale_))
    constant = torch.as_tensor(scaler.var_ == 0.0)
    with torch.no_grad():
        net.shared.weight[:, constant] = 0.0
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    z_tr, u_tr, t_tr = to_tensors(data, tr_idx)
    z_va, u_va, t_va = to_tensors(data, va_idx) if len(va_idx) else (z_tr, u_tr, t_tr)
    gen = torch.Generator().manual_seed(config.seed)

    ckpt = out.with_name(out.name + ".ckpt.pt")
    folders = [Path(data_dir)] if isinstance(data_dir, (str, Path)) else list(data_dir)
    fingerprint = _fingerprint({"config": asdict(config), "n_train": len(tr_idx),
                                "n_val": len(va_idx),
                                "data": [str(f.resolve()) for f in folders]})
    state: dict[str, Any] = {"epoch": 0, "best": float("inf"), "best_epoch": 0, "bad": 0,
                             "history": [], "best_state": None}
    if resume and ckpt.is_file():
        saved = torch.load(ckpt, weights_only=False)
        if _fingerprint(saved.get("fingerprint", {})) != fingerprint:
            raise TrainingError(f"{ckpt}: checkpoint of another run (data or settings differ); "
                                f"delete it or use --no-resume")
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optim"])
        gen.set_state(saved["gen"])
        torch.set_rng_state(saved["torch_rng"])
        state = saved["state"]
    stopped = "max epochs"
    try:
        while state["epoch"] < config.epochs:
            epoch = state["epoch"] + 1
            net.train()
            batches = _batches(len(tr_idx), config.batch_size, gen)
            running = 0.0
            for k, b in enumerate(batches):
                loss, mse = _loss(net, z_tr[b], u_tr[b], {n: v[b] for n, v in t_tr.items()})
                opt.zero_grad()
                loss.backward()
                opt.step()
                running += float(mse.detach()) * len(b)
                if progress is not None and (k % 20 == 0 or k == len(batches) - 1):
                    progress(f"epoch {epoch}/{config.epochs}", k + 1, len(batches))
            net.eval()
            val = _evaluate(net, z_va, u_va, t_va)
            state["history"].append({"epoch": epoch, "train_mse": running / len(tr_idx),
                                     "val_mse": val})
            if val < state["best"]:
                state.update(best=val, best_epoch=epoch, bad=0,
                             best_state={k: v.clone() for k, v in net.state_dict().items()})
            else:
                state["bad"] += 1
            state["epoch"] = epoch
            _atomic_torch_save({"fingerprint": fingerprint, "model": net.state_dict(),
                                "optim": opt.state_dict(), "gen": gen.get_state(),
                                "torch_rng": torch.get_rng_state(), "state": state}, ckpt)
            if state["bad"] >= config.patience:
                stopped = f"early stop (no improvement for {config.patience} epochs)"
                break
    except KeyboardInterrupt:
        raise TrainingError(f"interrupted; {state['epoch']} epochs saved in {ckpt}, rerun the "
                            f"same command to resume") from None
    if state["best_state"] is not None:
        net.load_state_dict(state["best_state"])
    seconds = time.perf_counter() - t_start
    commands = []
    for f in folders:
        mpath = f / "manifest.json"
        if mpath.is_file():
            commands.append(json.loads(mpath.read_text(encoding="utf-8")).get("command"))
    val_labels = sorted({data.episodes[int(g)]["label"] for g in np.unique(data.episode[va_idx])})
    training = {"config": asdict(config), "dataset": [str(f) for f in folders],
                "dataset_commands": commands, "command": command,
                "n_train_samples": len(tr_idx), "n_val_samples": len(va_idx),
                "n_train_episodes": len(np.unique(data.episode[tr_idx])),
                "val_episodes": val_labels, "best_epoch": state["best_epoch"],
                "best_val_mse": state["best"], "epochs_run": state["epoch"], "stopped": stopped,
                "history": state["history"], "seconds": seconds,
                "package_version": __version__, "torch_version": torch.__version__,
                "python": platform.python_version(), "u_scale": list(u_scale)}
    save_model(out, config.model, model_arrays(net), data.spec, qp, safety,
               head_names(qp.liveness), training)
    ckpt.unlink(missing_ok=True)
    return TrainResult(out, state["best_epoch"], state["best"], state["epoch"], seconds,
                       len(tr_idx), len(va_idx), state["history"], stopped)


def model_from_file(model: Any) -> LiveNet:
    """The torch network of an exported :class:`distill.export.ModelFile` (inverse of
    :func:`model_arrays`): the reference the runtime is tested against."""
    a = model.arrays
    names = head_names(model.qp.liveness)
    n, hidden = a["shared.W"].shape
    width = a["heads.W1"].shape[1] // len(names)
    net = LiveNet(n, (float(a["u_scale"][0]), float(a["u_scale"][1])), model.qp, model.safety,
                  hidden, width).double()
    t = torch.as_tensor
    with torch.no_grad():
        net.shared.weight.copy_(t(a["shared.W"].T))
        net.shared.bias.copy_(t(a["shared.b"]))
        for k, name in enumerate(names):
            rows = slice(k * width, (k + 1) * width)
            net.layer(name, 0).weight.copy_(t(a["heads.W1"][:, rows].T))
            net.layer(name, 0).bias.copy_(t(a["heads.b1"][rows]))
            net.layer(name, 2).weight.copy_(t(a["heads.W2"][rows, 2 * k:2 * k + 2].T))
            net.layer(name, 2).bias.copy_(t(a["heads.b2"][2 * k:2 * k + 2]))
        net.set_scaler(t(a["scaler.mean"]), t(a["scaler.scale"]))
    return net
