"""``smg retrain``: the shipped LiveNet and BarrierNet files from scratch, in one command.

The recipe (docs/distillation.md, "Retrain the shipped models"):

1. **data**: the expert over ``main_episodes`` random 2-robot perturbations (seed 0, the
   ``doorway-28`` neighbourhood excluded, so that suite stays a hold-out), ``multi_episodes``
   3- and 4-robot ones (seed 1) and ``crowd_episodes`` crowds of 2-6 robots (seed 2, the
   :data:`~mpc_smg.scenarios.families.CROWD_FAMILIES` in turn), on Dask
   (:func:`distill.dataset.generate`);
2. **training**: each model kind with each seed (:func:`distill.train.train`), ``jobs`` trainings
   at once in separate processes with one torch thread each;
3. **selection**: every candidate's closed-loop episodes on ``validation`` fresh perturbations
   (:func:`distill.figures.closed_loop_validation`, every family in turn, neither training data
   nor a test suite:
   each episode's outcome and makespan over its solo bound); the best of each kind is copied
   atomically to ``out/<kind>.npz``. Best (:mod:`distill.selection`): fewest collisions (a
   safety failure outranks any success); then the candidates whose solved count is within
   ``tie_margin`` (1 % of the episodes by default) of the best; among those, the lowest mean
   makespan ratio over the validation episodes that all of them solve; then the lowest seed.
   ``WORK/retrain.json`` records each candidate's solved count, collisions and mean ratio, and
   why the chosen one was chosen;
4. **rounds of DAgger** (``dagger_rounds``, none by default): the chosen model of each kind
   drives ``dagger_episodes`` perturbations of every family the data holds (the paper's and
   the crowds, :data:`DAGGER_FAMILIES`; seed ``2 + round``) while the expert labels
   every step (:mod:`distill.dataset`, "student-driven episodes"); every seed of that kind is
   trained again from scratch on all its data so far and chosen as in step 3. Only the last
   round's choice goes to ``out``; an earlier round's goes to ``WORK/rounds/r<k>/``.

Why DAgger: trained on the expert's own states only, LiveNet met states the expert never stood
in, and did nothing there: in the crowds, robots stopped 5-8 cm short of a goal straight ahead
with a reference of no acceleration (``doorway4`` #20 of the sweep's seed 0), two robots a few
millimetres apart each waited on the other. The expert's answer at the student's states is
the data that teaches them (Ross, Gordon and Bagnell, 2011).

Why several seeds: with the same data, two seeds of LiveNet solved 28/28 and 16/28 of doorway-28.
The choice is made on other episodes, so the reported suite results stay a fair test. Why speed
weighs: with most-solved alone, LiveNet seed 1 (174/200) won over seed 0 (173/200) on one
episode, which says nothing, and was the slower of the two on the test scenes.

Every step skips what an earlier run finished (shards, model files, validation episodes in
``WORK/validation.json``), so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import asdict
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Any

from distill.dataset import Task, generate, make_tasks, recorded_student, student_digest
from distill.export import load_model
from distill.features import FeatureSpec
from distill.recipe import Recipe
from distill.selection import ValidationEpisode, outcome_counts, score, select
from mpc_smg.scenarios.families import CROWD_FAMILIES, TRAINING_FAMILIES

__all__ = ["DAGGER_FAMILIES", "VALIDATION_FORMAT", "Recipe", "candidate_paths",
           "record_student_data", "retrain", "select_models", "stale_validations",
           "validate_candidates", "validation_stamp"]

Log = Callable[[str], None]

DAGGER_FAMILIES = TRAINING_FAMILIES + CROWD_FAMILIES
"""The families a DAgger round's student drives: every family of the expert's data. A round
that drove the crowds only gained there and lost ``doorway3`` (99.9 -> 89.7 %): the student
was never corrected where it had been good."""


def record_data(work: Path, recipe: Recipe, scheduler: str | None, log: Log
                ) -> list[Path]:
    """Step 1: the datasets (a finished folder is only re-checked)."""
    plan: list[tuple[str, dict[str, Any]]] = [
        ("main", {"seed": 0, "random": recipe.main_episodes, "exclude_suite": "doorway-28"})]
    if recipe.multi_episodes:
        plan.append(("multi", {"seed": 1, "random": recipe.multi_episodes,
                               "families": ("doorway3", "intersection4")}))
    if recipe.crowd_episodes:
        plan.append(("crowd", {"seed": 2, "random": recipe.crowd_episodes,
                               "families": CROWD_FAMILIES}))
    folders = []
    for name, kwargs in plan:
        folder = work / "data" / name
        manifest = _record(make_tasks(folder, FeatureSpec(), **kwargs), folder, recipe,
                           scheduler, log, "perturbations")
        log(f"data/{name}: {manifest['succeeded']}/{manifest['perturbations']} expert episodes "
            f"succeeded, {manifest['samples']} samples")
        folders.append(folder)
    return folders


def _record(tasks: list[Task], folder: Path, recipe: Recipe, scheduler: str | None, log: Log,
            what: str) -> dict[str, Any]:
    """Record ``tasks`` into ``folder`` (:func:`distill.dataset.generate`), logging every 20
    episodes; the manifest."""

    def progress(done: int, total: int, _: dict[str, Any]) -> None:
        if done == total or done % 20 == 0:
            log(f"data/{folder.name}: {done}/{total} {what}")

    return generate(tasks, folder, scheduler=scheduler, workers=recipe.workers,
                    progress=progress, command=f"smg retrain (data/{folder.name})")


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _in_processes(jobs: int, calls: dict[Any, tuple[Callable[..., Any], tuple[Any, ...]]],
                  on_result: Callable[[Any, Any], None], log: Log) -> None:
    """Run ``calls`` (key -> function and arguments; each function also gets an ``events``
    queue to report progress on) in at most ``jobs`` spawned processes, passing each result to
    ``on_result`` as it comes. The workers ignore Ctrl-C; on an interrupt of this process they
    are stopped at once, which loses nothing finished: every call writes its output
    atomically (a training also checkpoints every epoch)."""
    ctx = multiprocessing.get_context("spawn")
    manager = SyncManager(ctx=ctx)
    manager.start(_ignore_sigint)
    pool = ctx.Pool(min(jobs, len(calls)), initializer=_ignore_sigint)
    try:
        events = manager.Queue()
        pending = {key: pool.apply_async(fn, (*args, events)) for key, (fn, args) in calls.items()}
        while pending:
            time.sleep(0.5)
            while not events.empty():
                log(events.get())
            for key in [k for k, r in pending.items() if r.ready()]:
                on_result(key, pending.pop(key).get())
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
        manager.shutdown()


def _train_one(data: list[Path], out: Path, kind: str, seed: int, epochs: int,
               batch_size: int, events: Any) -> dict[str, Any]:
    """One training in its own process (torch is imported here, not by the parent); each
    finished epoch is reported on ``events``."""
    from distill.train import TrainConfig, train

    def progress(desc: str, done: int, total: int) -> None:
        if done == total:
            events.put(f"{kind} seed {seed}: {desc}")

    config = TrainConfig(model=kind, seed=seed, epochs=epochs, batch_size=batch_size, threads=1)
    result = train(data, out, config, progress=progress,
                   command=f"smg retrain ({kind}, seed {seed})")
    return {"best_epoch": result.best_epoch, "val_mse": result.best_val_loss,
            "seconds": result.seconds}


def _made_by(path: Path, data: list[Path], kind: str, seed: int, recipe: Recipe) -> bool:
    """Whether a finished model file was trained by this recipe on these data folders."""
    training = load_model(path).training
    config = training.get("config", {})
    return (config.get("model") == kind and config.get("seed") == seed
            and config.get("epochs") == recipe.epochs
            and config.get("batch_size") == recipe.batch_size
            and training.get("dataset") == [str(d) for d in data])


def candidate_paths(work: Path, recipe: Recipe, round_: int = 0) -> dict[tuple[str, int], Path]:
    """Where each (kind, seed) candidate's model file of a round goes."""
    folder = work / "models" / f"r{round_}"
    return {(k, s): folder / f"{k}-s{s}.npz" for k in recipe.kinds for s in recipe.seeds}


def train_candidates(data: dict[str, list[Path]], work: Path, recipe: Recipe, log: Log,
                     round_: int = 0) -> dict[tuple[str, int], Path]:
    """Step 2: one model file per (kind, seed), each kind on its data folders; finished files
    are kept, and an interrupted training resumes from its checkpoint."""
    candidates = candidate_paths(work, recipe, round_)
    todo = {}
    for (kind, seed), path in candidates.items():
        if not path.is_file():
            todo[(kind, seed)] = path
        elif _made_by(path, data[kind], kind, seed, recipe):
            log(f"{kind} seed {seed}: {path} exists, kept")
        else:
            log(f"{kind} seed {seed}: {path} was trained otherwise (data or settings), retrained")
            path.unlink()
            todo[(kind, seed)] = path

    def done(key: tuple[str, int], r: dict[str, Any]) -> None:
        log(f"{key[0]} seed {key[1]}: best epoch {r['best_epoch']}, validation MSE "
            f"{r['val_mse']:.4g}, {r['seconds']:.0f} s")

    if todo:
        for path in todo.values():
            path.parent.mkdir(parents=True, exist_ok=True)
        _in_processes(recipe.jobs, {(kind, seed): (_train_one, (data[kind], path, kind, seed,
                                                                recipe.epochs, recipe.batch_size))
                                    for (kind, seed), path in todo.items()}, done, log)
    return candidates


VALIDATION_FORMAT = 2
"""Version of the entries of ``WORK/validation.json``, part of each entry's stamp: an entry of
another version (1: outcome counts only) is validated again, never misread."""


def _validate_one(path: Path, n: int, events: Any) -> list[dict[str, Any]]:
    from distill.figures import closed_loop_validation

    events.put(f"{path.name}: driving {n} validation perturbations")
    return [e.to_json() for e in closed_loop_validation(path, n)]


def validation_stamp(path: Path, recipe: Recipe) -> str:
    """What a cached validation must match: the format, the file's modification time (a
    retrained file is validated again) and the number of episodes."""
    return f"v{VALIDATION_FORMAT}:{path.stat().st_mtime_ns}:{recipe.validation}"


def stale_validations(paths: list[Path], cache: dict[str, dict[str, Any]], recipe: Recipe
                      ) -> list[Path]:
    """The candidates whose cached validation is missing or stamped otherwise."""
    return [p for p in paths if cache.get(str(p), {}).get("stamp") != validation_stamp(p, recipe)]


def validate_candidates(candidates: dict[tuple[str, int], Path], work: Path, recipe: Recipe,
                        log: Log) -> dict[Path, list[ValidationEpisode]]:
    """Step 3a: every candidate's validation episodes, cached in ``WORK/validation.json`` (one
    entry per file, written as each finishes)."""
    cache_path = work / "validation.json"
    cache: dict[str, dict[str, Any]] = (json.loads(cache_path.read_text(encoding="utf-8"))
                                        if cache_path.is_file() else {})
    todo = stale_validations(list(candidates.values()), cache, recipe)

    def done(p: Path, episodes: list[dict[str, Any]]) -> None:
        cache[str(p)] = {"stamp": validation_stamp(p, recipe), "episodes": episodes}
        _atomic_write(cache_path, json.dumps(cache, indent=2, sort_keys=True))

    if todo:
        _in_processes(recipe.jobs, {p: (_validate_one, (p, recipe.validation)) for p in todo},
                      done, log)
    results = {p: [ValidationEpisode.from_json(e) for e in cache[str(p)]["episodes"]]
               for p in candidates.values()}
    for (kind, seed), p in candidates.items():
        log(f"{kind} seed {seed}: {score(seed, results[p])} (validation)")
    return results


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def select_models(work: Path, out: Path, recipe: Recipe, data: dict[str, list[Path]],
                  candidates: dict[tuple[str, int], Path], log: Log,
                  summary_name: str = "retrain.json") -> dict[str, Any]:
    """Step 3: validate the candidates, choose one per kind (:func:`distill.selection.select`),
    copy it atomically to ``out/<kind>.npz``, and write ``WORK/<summary_name>``; return it."""
    results = validate_candidates(candidates, work, recipe, log)
    out.mkdir(parents=True, exist_ok=True)
    chosen: dict[str, Any] = {}
    for kind in recipe.kinds:
        selection = select({seed: results[candidates[(kind, seed)]] for seed in recipe.seeds},
                           recipe.tie_margin)
        source = candidates[(kind, selection.seed)]
        target = out / f"{kind}.npz"
        tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
        shutil.copyfile(source, tmp)
        os.replace(tmp, target)
        chosen[kind] = {**selection.to_json(), "file": str(target), "from": str(source)}
        log(f"{kind}: seed {selection.seed} -> {target} ({selection.reason})")
    validation = {}
    for (kind, seed), p in candidates.items():
        s = score(seed, results[p])
        validation[f"{kind}-s{seed}"] = {
            "solved": s.solved, "collisions": s.collisions, "mean_ratio": s.mean_ratio,
            "counts": {f"{f}/{o}": v for (f, o), v in sorted(outcome_counts(results[p]).items())}}
    summary = {"recipe": asdict(recipe), "data": {k: [str(d) for d in v] for k, v in data.items()},
               "validation": validation, "chosen": chosen}
    _atomic_write(work / summary_name, json.dumps(summary, indent=2, sort_keys=True))
    return summary


def record_student_data(work: Path, recipe: Recipe, kind: str, round_: int, student: Path,
                        scheduler: str | None, log: Log) -> Path:
    """Step 4's data: ``student`` (a model of ``kind``) drives perturbations of
    :data:`DAGGER_FAMILIES` of seed ``2 + round_`` while the expert labels
    (:mod:`distill.dataset`). A folder driven by another student (an earlier round chose
    otherwise) is recorded again."""
    folder = work / "data" / f"dagger-{kind}-r{round_}"
    model = student.read_bytes()
    if folder.is_dir() and recorded_student(folder) not in (None, student_digest(model)):
        log(f"data/{folder.name}: driven by another {kind} file, recorded again")
        shutil.rmtree(folder)
    tasks = make_tasks(folder, FeatureSpec(), seed=2 + round_, random=recipe.dagger_episodes,
                       families=DAGGER_FAMILIES, student=model)
    manifest = _record(tasks, folder, recipe, scheduler, log, "student-driven perturbations")
    log(f"data/{folder.name}: the student solved {manifest['succeeded']}/"
        f"{manifest['perturbations']}, {manifest['samples']} expert-labelled samples")
    return folder


def retrain(work: Path, out: Path, recipe: Recipe | None = None, scheduler: str | None = None,
            log: Log = print) -> dict[str, Any]:
    """Run the four steps; write ``out/<kind>.npz`` and ``WORK/retrain.json``; return it."""
    recipe = recipe if recipe is not None else Recipe()
    work.mkdir(parents=True, exist_ok=True)
    expert_data = record_data(work, recipe, scheduler, log)
    data = {kind: list(expert_data) for kind in recipe.kinds}
    for round_ in range(recipe.dagger_rounds):
        log(f"round {round_}: training on the data so far")
        candidates = train_candidates(data, work, recipe, log, round_)
        summary = select_models(work, work / "rounds" / f"r{round_}", recipe, data, candidates,
                                log, f"retrain-r{round_}.json")
        for kind in recipe.kinds:
            data[kind].append(record_student_data(work, recipe, kind, round_ + 1,
                                                  Path(summary["chosen"][kind]["file"]),
                                                  scheduler, log))
    log(f"round {recipe.dagger_rounds} (the last): training on all the data")
    candidates = train_candidates(data, work, recipe, log, recipe.dagger_rounds)
    return select_models(work, out, recipe, data, candidates, log)
