"""``smg dataset``: the (tuned) expert over many perturbations, recorded for distillation.

Layout of a dataset folder::

    DATA/
      ep-<label>.parquet        one shard per successful perturbation (rows: robot x step)
      ep-<label>.failed.json    one marker per failed perturbation (outcome, reason)
      manifest.json             what the folder holds: counts, failures, timing, spec

Each shard is written under a temporary name and renamed, so no half shard is ever visible; a
rerun skips every perturbation that has a shard or a failure marker (resumable). The Parquet
schema metadata (key ``distill``) holds the scenario (as resolved), the expert's parameters,
the package version, the seed, the perturbation index, the feature spec and the episode's
metrics.

Columns per row (one robot at one step; ``K`` capsules, ``M`` robots of the feature spec):
``episode`` (perturbation index), ``robot``, ``step``, ``z`` (features), ``u`` (the expert's
applied ``u*``), ``fallback`` (the expert's fallback code), and the QP terms of
:class:`distill.features.PaddedTerms`: ``obs_b, obs_lf, obs_lf2`` (K+M), ``obs_lglf`` (2(K+M),
row-major), ``obs_mask``, ``live_b, live_lf, live_delta, live_mask`` (M), ``live_lg`` (2M),
``lb, ub`` (2). Only successful episodes (every robot at its goal, no collision) are written.
Where the expert makes way for a waiting robot (:mod:`mpc_smg.control.make_way`), its detour
becomes the features' path and goal, as it does for LiveNet at run time.

**Student-driven episodes (DAgger).** A task with a ``student`` (a distilled model file) is
driven by that model, robot by robot, while the expert, fed the same observations, labels every
step: ``u`` is the expert's answer at the state the *student* reached, ``z`` and the terms are
the features there (the previous control in ``z`` is the student's, the one applied). This
records the states the student drifts into and the expert never visits (a robot stopped short
of its goal, two robots waiting on each other), which expert-driven data cannot contain
(Ross, Gordon and Bagnell, 2011). Every such episode is written whatever the student's outcome
(its failures are what it must learn from); the shard's metadata names the student's digest and
its outcome.

Parallelism: one Dask task per perturbation, on a local cluster (2 single-threaded worker
processes by default) or an existing one (``--scheduler ADDRESS``). A task carries everything it
needs (scenario, parameters as content, feature spec) and returns the shard's bytes; the
submitting process writes every file, so workers on other machines need only the package.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from distill.errors import DatasetError
from distill.export import ModelFile, read_model
from distill.features import FeatureExtractor, FeatureSpec, PaddedTerms, pad_terms
from mpc_smg import __version__
from mpc_smg.control.controllers import SmgCbfController, SmgCbfParams, read_params_for
from mpc_smg.control.controllers.base import Controller, Observation, RobotSetup, StepInfo
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario, scenario_from_dict
from mpc_smg.sim import simulate

__all__ = [
    "TERM_COLUMNS",
    "DatasetArrays",
    "Recorder",
    "Task",
    "generate",
    "load_dataset",
    "make_student",
    "make_tasks",
    "record_task",
    "recorded_student",
    "run_task",
    "save_result",
    "student_digest",
    "student_model",
]

TERM_COLUMNS = ("obs_b", "obs_lf", "obs_lf2", "obs_lglf", "obs_mask", "live_b", "live_lf",
                "live_lg", "live_delta", "live_mask", "lb", "ub")
_META_KEY = b"distill"


class Recorder:
    """Wraps the expert: records ``z``, the QP terms and the expert's ``u*`` at every step.
    With a ``student``, the student's control is the one applied and returned (DAgger)."""

    def __init__(self, expert: SmgCbfController, spec: FeatureSpec, robot: int,
                 student: Controller | None = None) -> None:
        self.expert = expert
        self.spec = spec
        self.robot = robot
        self.student = student
        self.name = expert.name if student is None else student.name
        self.rows: list[tuple[int, np.ndarray, np.ndarray, PaddedTerms, int]] = []

    def reset(self, setup: RobotSetup) -> None:
        self.expert.reset(setup)
        if self.student is not None:
            self.student.reset(setup)
        self.extractor = FeatureExtractor(self.spec, setup, self.expert.invariant)
        self.u_prev = np.zeros(2)
        self.step = 0
        self.rows = []
        self._detour: np.ndarray | None = None

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        u, info = self.expert.act(obs)
        detour = self.expert.detour
        if detour is not None and detour is not self._detour:
            self.extractor.follow(detour)  # as LiveNet follows it at run time
            self._detour = detour
        z, terms = self.extractor(obs, self.u_prev)
        u = np.asarray(u, float)
        self.rows.append((self.step, z, u.copy(), pad_terms(terms, self.spec),
                          int(info.fallback)))
        if self.student is not None:
            u, info = self.student.act(obs)
            u = np.asarray(u, float)
        self.u_prev = u  # the control applied: the student's when it drives
        self.step += 1
        return u, info


@dataclass(frozen=True)
class Task:
    """One perturbation to run (plain data: it travels to Dask workers)."""

    index: int
    label: str
    family: str
    scenario: dict[str, Any]
    params: dict[str, Any] | None
    params_source: str | None
    seed: int
    spec: dict[str, Any]
    out: str
    """The dataset folder, where :func:`run_task` writes; a Dask worker never reads it."""
    student: bytes | None = None
    """A distilled model file's bytes: that model drives and the expert labels (DAgger, module
    docstring). The bytes travel with the task, so a worker on another machine needs no file."""


def student_digest(data: bytes) -> str:
    """A student model's identity in a shard's metadata: the SHA-256 of its file."""
    return hashlib.sha256(data).hexdigest()


_STUDENTS: dict[str, ModelFile] = {}
"""The students this process has read, by digest (a round has one; each is about 0.5 MB)."""


def student_model(data: bytes) -> ModelFile:
    """The model file of ``data``, read and checked once per process (keyed by its digest):
    from the bytes themselves, so a worker writes no file for it."""
    digest = student_digest(data)
    if digest not in _STUDENTS:
        _STUDENTS[digest] = read_model(data, f"DAgger student {digest[:12]}")
    return _STUDENTS[digest]


def make_student(model: ModelFile) -> Controller:
    """One robot's distilled controller for ``model`` (the reference runtime: it runs beside
    the expert on any set-up)."""
    from distill.runtime import BarrierNetController, LiveNetController

    return (LiveNetController if model.kind == "livenet" else BarrierNetController)(model=model)


def _shard(out: Path, label: str) -> Path:
    return out / f"ep-{label}.parquet"


def _failed(out: Path, label: str) -> Path:
    return out / f"ep-{label}.failed.json"


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def run_task(task: Task) -> dict[str, Any]:
    """Run the expert on one perturbation and write its shard or its failure marker into
    ``task.out``."""
    summary, shard = record_task(task)
    save_result(Path(task.out), task.label, summary, shard)
    return summary


def save_result(out: Path, label: str, summary: dict[str, Any], shard: bytes | None) -> None:
    """Write what :func:`record_task` returned: the shard, or the failure marker (atomic)."""
    if shard is None:
        _atomic_write_text(_failed(out, label), json.dumps(summary))
        return
    final = _shard(out, label)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    tmp.write_bytes(shard)
    os.replace(tmp, final)


def record_task(task: Task) -> tuple[dict[str, Any], bytes | None]:
    """Run the expert on one perturbation: its summary and, if it succeeded, its shard (the
    Parquet file's bytes). Reads and writes no file: everything comes in ``task`` and goes back
    in the result, so a Dask worker on any machine can run it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    t0 = time.perf_counter()
    scenario = scenario_from_dict(task.scenario, source=task.label)
    params = SmgCbfParams.model_validate(task.params) if task.params else None
    spec = FeatureSpec(**{**task.spec, "path_lookahead": tuple(task.spec["path_lookahead"])})
    student = None if task.student is None else student_model(task.student)
    recorders = [Recorder(SmgCbfController(params), spec, i,
                          None if student is None else make_student(student))
                 for i in range(scenario.n_agents)]
    summary: dict[str, Any] = {"index": task.index, "label": task.label, "family": task.family}
    try:
        rollout = simulate(scenario, recorders)
    except Exception as exc:  # a broken episode is a counted failure, never a crash
        summary.update(success=False, outcome="error", reason=f"{type(exc).__name__}: {exc}",
                       seconds=time.perf_counter() - t0, rows=0)
        return summary, None
    m = compute_metrics(rollout, None)
    outcome = next(k for k in ("success", "collision", "deadlock", "timeout") if getattr(m, k))
    summary.update(success=m.success, outcome=outcome, makespan=m.makespan,
                   fallback_steps=m.fallback_steps, seconds=time.perf_counter() - t0)
    if not m.success and student is None:
        summary["rows"] = 0
        return summary, None
    cols: dict[str, list[Any]] = {k: [] for k in ("episode", "robot", "step", "z", "u",
                                                    "fallback", *TERM_COLUMNS)}
    for rec in recorders:
        for step, z, u, terms, fb in rec.rows:
            cols["episode"].append(task.index)
            cols["robot"].append(rec.robot)
            cols["step"].append(step)
            cols["z"].append(z)
            cols["u"].append(u)
            cols["fallback"].append(fb)
            d = terms.as_dict()
            for k in TERM_COLUMNS:
                cols[k].append(np.ravel(d[k]))
    arrays = {
        "episode": pa.array(cols["episode"], pa.int32()),
        "robot": pa.array(cols["robot"], pa.int16()),
        "step": pa.array(cols["step"], pa.int32()),
        "fallback": pa.array(cols["fallback"], pa.int8()),
    }
    for k in ("z", "u", *TERM_COLUMNS):
        mat = np.asarray(cols[k], dtype=np.float64)
        arrays[k] = pa.FixedSizeListArray.from_arrays(pa.array(mat.ravel()), mat.shape[1])
    meta = {"label": task.label, "family": task.family, "index": task.index, "seed": task.seed,
            "scenario": task.scenario, "params": task.params, "params_source": task.params_source,
            "expert": "smg-cbf", "package_version": __version__, "feature_spec": task.spec,
            "student": None if student is None else student_digest(task.student),
            "metrics": m.to_json_dict(), "seconds": time.perf_counter() - t0}
    table = pa.table(arrays).replace_schema_metadata({_META_KEY: json.dumps(meta).encode()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    summary["rows"] = table.num_rows
    return summary, sink.getvalue().to_pybytes()


# Tasks -------------------------------------------------------------------------------------
def _params_lookup(params_dir: Path | None) -> Callable[[str], tuple[dict[str, Any] | None,
                                                                   str | None]]:
    """``label -> (params, source file)``: ``DIR/<label>.json`` if present, else the defaults."""
    if params_dir is not None and not params_dir.is_dir():
        raise DatasetError(f"--params: {params_dir} is not a folder of <configuration>.json files")

    def lookup(label: str) -> tuple[dict[str, Any] | None, str | None]:
        if params_dir is None:
            return None, None
        for name in (f"{label}.json", f"{label}.yaml"):
            path = params_dir / name
            if path.is_file():
                return read_params_for("smg-cbf", path).model_dump(mode="json"), str(path)
        return None, None

    return lookup


def make_tasks(out: Path, spec: FeatureSpec, seed: int, suite: str | None = None,
               random: int | None = None, families: tuple[str, ...] = ("doorway", "intersection"),
               params_dir: Path | None = None, exclude_suite: str | None = None,
               student: bytes | None = None) -> list[Task]:
    """The perturbations of a suite, or ``random`` seeded draws (:mod:`distill.perturb`);
    ``student``: a model file's bytes that drive them while the expert labels (DAgger)."""
    from distill.perturb import draw
    from mpc_smg.scenarios import get_suite

    if (suite is None) == (random is None):
        raise DatasetError("give exactly one of --suite NAME and --random N")
    lookup = _params_lookup(params_dir)
    exclude = [s for _, s in get_suite(exclude_suite)] if exclude_suite else None
    items: list[tuple[int, str, str, Scenario]] = []
    if suite is not None:
        if exclude_suite == suite:
            raise DatasetError(f"--exclude-suite {suite} would exclude the whole --suite")
        for i, (label, scen) in enumerate(get_suite(suite)):
            items.append((i, f"{suite}_{label}", suite, scen))
    else:
        assert random is not None
        if random < 1:
            raise DatasetError(f"--random: expected a positive count, got {random}")
        for i in range(random):
            p = draw(i, seed, families, exclude)
            items.append((i, p.label, p.family, p.scenario))
    tasks = []
    for index, label, family, scen in items:
        params, source = lookup(label.removeprefix(f"{suite}_") if suite else label)
        tasks.append(Task(index, label, family, scen.model_dump(mode="json"), params, source,
                          seed, spec.to_dict(), str(out), student))
    if params_dir is not None and not any(t.params_source for t in tasks):
        first = items[0][1].removeprefix(f"{suite}_") if suite else items[0][1]
        raise DatasetError(f"--params: {params_dir} has no parameter file for any of the "
                           f"{len(tasks)} configurations (expected names like {first}.json)")
    return tasks


def _done(out: Path, label: str) -> dict[str, Any] | None:
    """The summary of a finished perturbation (shard or failure marker), or None."""
    failed = _failed(out, label)
    if failed.is_file():
        return dict(json.loads(failed.read_text(encoding="utf-8")))
    shard = _shard(out, label)
    if shard.is_file():
        import pyarrow.parquet as pq

        meta = json.loads(pq.read_schema(shard).metadata[_META_KEY])
        rows = pq.read_metadata(shard).num_rows
        m = meta["metrics"]  # a student's shard may hold a failed episode
        outcome = next(k for k in ("success", "collision", "deadlock", "timeout") if m[k])
        return {"index": meta["index"], "label": label, "family": meta["family"],
                "success": m["success"], "outcome": outcome, "rows": rows,
                "makespan": m["makespan"], "seconds": meta.get("seconds", 0.0),
                "resumed": True}
    return None


def generate(tasks: list[Task], out: Path, scheduler: str | None = None, workers: int = 2,
             progress: Callable[[int, int, dict[str, Any]], None] | None = None,
             command: str = "") -> dict[str, Any]:
    """Run every unfinished task on Dask; write and return the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".ep-*.tmp-*"):
        stale.unlink(missing_ok=True)  # a half shard of an interrupted run is never kept
    if tasks:
        _check_recorded(out, tasks[0])
    summaries: dict[str, dict[str, Any]] = {}
    todo = []
    for t in tasks:
        done = _done(out, t.label)
        if done is not None:
            summaries[t.label] = done
        else:
            todo.append(t)
    total, finished = len(tasks), len(summaries)
    if progress is not None:
        progress(finished, total, {})
    t0 = time.perf_counter()
    if todo:
        for summary, shard in _run_on_dask(todo, scheduler, workers):
            save_result(out, summary["label"], summary, shard)  # here: workers write nothing
            summaries[summary["label"]] = summary
            finished += 1
            if progress is not None:
                progress(finished, total, summary)
    wall = time.perf_counter() - t0
    manifest = _manifest(tasks, summaries, wall, command)
    _atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2))
    return manifest


def _first_meta(out: Path) -> dict[str, Any] | None:
    """The metadata of a folder's first shard, or None for a folder without shards."""
    shard = next(iter(sorted(out.glob("ep-*.parquet"))), None)
    if shard is None:
        return None
    import pyarrow.parquet as pq

    return dict(json.loads(pq.read_schema(shard).metadata[_META_KEY]))


def recorded_student(out: Path) -> str | None:
    """The digest of the student that drove a folder's shards (None: the expert, or no shard)."""
    meta = _first_meta(out)
    return None if meta is None else meta.get("student")


def _check_recorded(out: Path, task: Task) -> None:
    """Refuse to resume into a folder recorded with another feature spec or another driver:
    its shards would be kept as finished, and training would meet the mixture only at load
    time."""
    meta = _first_meta(out)
    if meta is None:
        return
    recorded, spec = meta["feature_spec"], task.spec
    changed = sorted(k for k in set(recorded) | set(spec) if recorded.get(k) != spec.get(k))
    if changed:
        raise DatasetError(f"{out}: recorded with another feature spec (differs in "
                           f"{', '.join(changed)}); record into a new folder")
    student = None if task.student is None else student_digest(task.student)
    if meta.get("student") != student:
        raise DatasetError(f"{out}: recorded with another driver (student "
                           f"{meta.get('student')}, not {student}); record into a new folder")


def _run_on_dask(todo: list[Task], scheduler: str | None, workers: int
                 ) -> Iterable[tuple[dict[str, Any], bytes | None]]:
    from dask.base import tokenize

    from mpc_smg.dask_pool import dask_client, run_tasks

    with dask_client(scheduler, workers) as client:
        yield from run_tasks(client, record_task, todo,
                             key=lambda t: f"distill-{t.label}-{tokenize(t)}")


def _manifest(tasks: list[Task], summaries: dict[str, dict[str, Any]], wall: float,
              command: str) -> dict[str, Any]:
    done = [summaries[t.label] for t in tasks if t.label in summaries]
    ok = [s for s in done if s.get("success")]
    failed = [s for s in done if not s.get("success")]
    by_outcome: dict[str, int] = {}
    for s in failed:
        by_outcome[s.get("outcome", "?")] = by_outcome.get(s.get("outcome", "?"), 0) + 1
    return {
        "package_version": __version__,
        "command": command,
        "perturbations": len(tasks),
        "finished": len(done),
        "succeeded": len(ok),
        "failed": len(failed),
        "failures_by_outcome": by_outcome,
        "failures": [{"label": s["label"], "outcome": s.get("outcome"),
                      "reason": s.get("reason")} for s in failed],
        "samples": int(sum(s.get("rows", 0) for s in done)),
        "families": sorted({t.family for t in tasks}),
        "tuned_params": sum(1 for t in tasks if t.params_source),
        "feature_spec": tasks[0].spec if tasks else None,
        "wall_seconds_this_run": wall,
        "episode_seconds_total": float(sum(s.get("seconds", 0.0) for s in done)),
    }


# Reading ------------------------------------------------------------------------------------
@dataclass
class DatasetArrays:
    """A dataset in memory: ``z`` (N, F), ``u`` (N, 2), ``episode`` (N,), ``terms`` (each
    (N, ...)), the feature spec and per-episode metadata."""

    z: np.ndarray
    u: np.ndarray
    episode: np.ndarray
    robot: np.ndarray
    step: np.ndarray
    terms: dict[str, np.ndarray]
    spec: FeatureSpec
    episodes: dict[int, dict[str, Any]]

    def __len__(self) -> int:
        return int(self.z.shape[0])

    def subset(self, idx: np.ndarray) -> DatasetArrays:
        return DatasetArrays(self.z[idx], self.u[idx], self.episode[idx], self.robot[idx],
                             self.step[idx], {k: v[idx] for k, v in self.terms.items()},
                             self.spec, self.episodes)


def load_dataset(paths: str | Path | Sequence[str | Path]) -> DatasetArrays:
    """Every shard of one or more dataset folders, concatenated; each shard (perturbation) gets
    its own episode id, in sorted order of the shard names."""
    import pyarrow.parquet as pq

    folders = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    shards: list[Path] = []
    for path in folders:
        if not path.is_dir():
            raise DatasetError(f"{path}: not a dataset folder")
        found = sorted(path.glob("ep-*.parquet"))
        if not found:
            raise DatasetError(f"{path}: no shards (run `smg dataset --out {path}` first)")
        shards += found
    parts: dict[str, list[np.ndarray]] = {}
    episodes: dict[int, dict[str, Any]] = {}
    spec: FeatureSpec | None = None
    for gid, shard in enumerate(shards):
        try:
            table = pq.read_table(shard)
            meta = json.loads(table.schema.metadata[_META_KEY])
        except Exception as exc:
            raise DatasetError(f"{shard}: unreadable shard ({exc})") from exc
        s = FeatureSpec.from_dict(meta["feature_spec"])
        if spec is None:
            spec = s
        elif s != spec:
            raise DatasetError(f"{shard}: feature spec differs from the other shards")
        episodes[gid] = {k: meta[k] for k in ("label", "family", "index", "seed",
                                              "params_source")}
        n = table.num_rows
        for name in table.column_names:
            col = table.column(name).combine_chunks()
            if name in ("episode", "robot", "step", "fallback"):
                arr = col.to_numpy()
            else:
                width = col.type.list_size
                arr = col.flatten().to_numpy().reshape(n, width)
            parts.setdefault(name, []).append(arr)
        parts.setdefault("gid", []).append(np.full(n, gid))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    assert spec is not None
    K, M = spec.n_capsules, spec.n_robots
    terms = {k: cat[k] for k in TERM_COLUMNS}
    terms["obs_lglf"] = terms["obs_lglf"].reshape(-1, K + M, 2)
    terms["live_lg"] = terms["live_lg"].reshape(-1, M, 2)
    return DatasetArrays(cat["z"], cat["u"], cat["gid"], cat["robot"], cat["step"], terms,
                         spec, episodes)
