"""End to end on a tiny dataset: Dask generation (resumable, failures counted), training through
the QP layer, export, and the numpy runtime reproducing the trained model and driving a doorway."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from distill.dataset import generate, load_dataset, make_tasks, run_task  # noqa: E402
from distill.errors import DatasetError  # noqa: E402
from distill.export import load_model  # noqa: E402
from distill.features import FeatureSpec, unpad_terms  # noqa: E402
from distill.runtime import LiveNetController, Policy  # noqa: E402
from distill.train import (  # noqa: E402
    TrainConfig,
    model_from_file,
    split_episodes,
    to_tensors,
    train,
)
from mpc_smg.metrics import compute_metrics  # noqa: E402
from mpc_smg.scenarios import doorway  # noqa: E402
from mpc_smg.sim import simulate  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("distill")
    data = root / "data"
    tasks = make_tasks(data, FeatureSpec(), seed=7, random=3, exclude_suite="doorway-28")
    manifest = generate(tasks, data, workers=1)
    assert manifest["succeeded"] == 3 and manifest["samples"] > 200
    model = root / "livenet.npz"
    result = train(data, model, TrainConfig(epochs=3, batch_size=32, threads=1,
                                            val_fraction=0.34))
    assert result.epochs_run == 3 and np.isfinite(result.best_val_loss)
    return {"data": data, "model": model, "root": root}


def test_generation_is_resumable_and_atomic(tiny: dict[str, Path]) -> None:
    data = tiny["data"]
    shards = sorted(data.glob("ep-*.parquet"))
    assert len(shards) == 3 and not list(data.glob(".*tmp*"))
    mtimes = [s.stat().st_mtime_ns for s in shards]
    tasks = make_tasks(data, FeatureSpec(), seed=7, random=3, exclude_suite="doorway-28")
    manifest = generate(tasks, data, workers=1)  # everything finished: no cluster, no rerun
    assert manifest["finished"] == 3 and manifest["wall_seconds_this_run"] < 5.0
    assert [s.stat().st_mtime_ns for s in shards] == mtimes
    import pyarrow.parquet as pq

    meta = json.loads(pq.read_schema(shards[0]).metadata[b"distill"])
    assert {"scenario", "params", "package_version", "seed", "feature_spec"} <= set(meta)


def test_generation_refuses_a_folder_of_another_feature_spec(tiny: dict[str, Path]) -> None:
    data = tiny["data"]
    before = sorted(p.name for p in data.iterdir())
    tasks = make_tasks(data, FeatureSpec(time_cap=5.0), seed=7, random=3,
                       exclude_suite="doorway-28")
    with pytest.raises(DatasetError, match="time_cap"):
        generate(tasks, data, workers=1)
    assert sorted(p.name for p in data.iterdir()) == before


def test_failed_episodes_are_counted_not_recorded(tmp_path: Path) -> None:
    task = make_tasks(tmp_path, FeatureSpec(), seed=7, random=1)[0]
    short = replace(task, scenario={**task.scenario, "duration": 1.0})  # cannot reach the goal
    summary = run_task(short)
    assert not summary["success"] and summary["outcome"] in ("timeout", "deadlock")
    assert not list(tmp_path.glob("*.parquet"))
    manifest = generate([short], tmp_path, workers=1)
    assert manifest["failed"] == 1 and manifest["samples"] == 0
    assert manifest["failures"][0]["label"] == task.label


def _shield(policy: Policy, data: Any, i: int) -> np.ndarray:
    """The runtime's shield on a recorded sample, with the invariant taken as holding (the
    training layer's acceptance: see :mod:`distill.qp_layer`)."""
    terms = unpad_terms({k: v[i] for k, v in data.terms.items()}, data.spec)
    return policy.shield(*policy.outputs(data.z[i]), terms, lambda u: True).u


def test_runtime_reproduces_the_trained_model(tiny: dict[str, Path]) -> None:
    """Held-out samples: the numpy forward pass + PIQP equals the torch model + QP layer."""
    mf = load_model(tiny["model"])
    data = load_dataset(tiny["data"])
    _, val = split_episodes(data, 0.34, 0)
    assert len(val) > 50
    net = model_from_file(mf)
    z, _, t = to_tensors(data, val)
    with torch.no_grad():
        u_torch, _, _ = net(z, t)
    policy = Policy(mf, "piqp")
    u_np = np.array([_shield(policy, data, i) for i in val])
    assert np.max(np.abs(u_np - u_torch.numpy())) < 1e-5
    assert mf.training["val_episodes"]  # the held-out episodes are recorded in the file


def test_trained_model_drives_a_doorway_without_collision(tiny: dict[str, Path]) -> None:
    scen = doorway()
    model = load_model(tiny["model"])
    rollout = simulate(scen, [LiveNetController(model=model) for _ in scen.agents])
    m = compute_metrics(rollout, None)
    assert not m.collision
    assert np.all(np.isfinite(rollout.controls))


@pytest.mark.slow
def test_shipped_model_matches_torch_on_1000_held_out_samples(tmp_path: Path) -> None:
    """1000+ samples from perturbations of a seed never used for the shipped models."""
    from distill.runtime import default_model_path

    path = default_model_path("livenet")
    if not path.is_file():
        pytest.skip("no shipped model")
    tasks = make_tasks(tmp_path, FeatureSpec(), seed=12345, random=12)
    for task in tasks:
        run_task(task)
    data = load_dataset(tmp_path)
    idx = np.arange(min(len(data), 1000))
    assert len(idx) == 1000
    mf = load_model(path)
    z, _, t = to_tensors(data, idx)
    with torch.no_grad():
        u_torch, _, _ = model_from_file(mf)(z, t)
    policy = Policy(mf, "piqp")
    u_np = np.array([_shield(policy, data, i) for i in idx])
    assert np.max(np.abs(u_np - u_torch.numpy())) < 1e-5


def test_training_is_interruptible_and_resumes(tiny: dict[str, Path]) -> None:
    from distill.errors import TrainingError

    out = tiny["root"] / "resumed.npz"
    config = TrainConfig(epochs=2, batch_size=64, threads=1, val_fraction=0.34, seed=3)
    calls = {"n": 0}

    def interrupt(desc: str, done: int, total: int) -> None:
        if desc.startswith("epoch 2"):
            raise KeyboardInterrupt

    with pytest.raises(TrainingError, match="rerun the same command to resume"):
        train(tiny["data"], out, config, progress=interrupt)
    ckpt = out.with_name(out.name + ".ckpt.pt")
    assert ckpt.is_file() and not out.exists()
    first = torch.load(ckpt, weights_only=False)["state"]["history"]
    assert len(first) == 1

    def count(desc: str, done: int, total: int) -> None:
        calls["n"] += 1
        assert desc.startswith("epoch 2")  # epoch 1 is not run again

    result = train(tiny["data"], out, config, progress=count)
    assert calls["n"] > 0 and result.epochs_run == 2
    assert result.history[0] == first[0]
    assert out.is_file() and not ckpt.exists()
