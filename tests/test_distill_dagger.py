"""Student-driven recording (DAgger, :mod:`distill.dataset`): the student's controls drive, the
expert's answers at the student's states are the labels, and a failed episode is kept."""

from __future__ import annotations

import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _cli import smg
from _distill_models import write_random_model

from distill.dataset import (
    Recorder,
    generate,
    load_dataset,
    make_student,
    make_tasks,
    record_task,
    recorded_student,
    student_digest,
    student_model,
)
from distill.errors import DatasetError, ModelFileError
from distill.export import load_model
from distill.features import FeatureSpec
from mpc_smg.control.controllers import SmgCbfController
from mpc_smg.scenario import scenario_from_dict
from mpc_smg.sim import simulate


class SpyExpert(SmgCbfController):
    """The expert, keeping every control it answers."""

    def reset(self, setup):  # type: ignore[no-untyped-def]
        super().reset(setup)
        self.answers: list[np.ndarray] = []

    def act(self, obs):  # type: ignore[no-untyped-def]
        u, info = super().act(obs)
        self.answers.append(np.array(u, float))
        return u, info


@pytest.fixture()
def student(tmp_path: Path) -> bytes:
    """A random network: it drives nothing like the expert, so the two are told apart."""
    return write_random_model(tmp_path / "student.npz", seed=3).read_bytes()


def _task(out: Path, student: bytes, duration: float = 3.0):  # type: ignore[no-untyped-def]
    task = make_tasks(out, FeatureSpec(), seed=7, random=1, student=student)[0]
    return replace(task, scenario={**task.scenario, "duration": duration})


def test_the_student_drives_and_the_expert_labels_its_states(tmp_path: Path,
                                                             student: bytes) -> None:
    task = _task(tmp_path, student)
    scenario = scenario_from_dict(task.scenario)
    model = student_model(student)
    alone = simulate(scenario, [make_student(model) for _ in scenario.agents])
    recorders = [Recorder(SpyExpert(), FeatureSpec(), i, make_student(model))
                 for i in range(scenario.n_agents)]
    rollout = simulate(scenario, recorders)

    # the student's controls, exactly: the expert beside it changes nothing of the episode
    np.testing.assert_array_equal(rollout.controls, alone.controls)
    for i, rec in enumerate(recorders):
        labels = np.array([u for _, _, u, _, _ in rec.rows])
        np.testing.assert_array_equal(labels, np.array(rec.expert.answers))  # the expert's
        applied = rollout.controls[:len(labels), i]
        assert np.abs(labels - applied).max() > 0.05  # ... not the student's
        z_prev = np.array([z[1:3] for _, z, _, _, _ in rec.rows])
        np.testing.assert_array_equal(z_prev[1:], applied[:-1])  # the previous control applied


def test_a_student_is_read_from_its_bytes_and_leaves_no_file(tmp_path: Path, student: bytes,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    tempfile.tempdir = None  # re-read TMPDIR
    try:
        model = student_model(student)
    finally:
        tempfile.tempdir = None
    assert list((tmp_path / "tmp").iterdir()) == []
    assert student_model(student) is model  # once per process
    on_disk = load_model(tmp_path / "student.npz")
    assert model.kind == on_disk.kind and model.heads == on_disk.heads
    for key, array in on_disk.arrays.items():
        np.testing.assert_array_equal(model.arrays[key], array)
    with pytest.raises(ModelFileError, match=f"DAgger student {student_digest(student[:-9])[:12]}"
                       ": .*truncated"):
        student_model(student[:-9])


def test_a_failed_student_episode_is_recorded_with_its_driver(tmp_path: Path,
                                                              student: bytes) -> None:
    task = _task(tmp_path, student)
    summary, shard = record_task(task)
    assert not summary["success"] and shard is not None  # kept: its states are the point
    manifest = generate([task], tmp_path, workers=1)
    assert manifest["failed"] == 1 and manifest["samples"] == summary["rows"] > 0
    (path,) = tmp_path.glob("ep-*.parquet")
    meta = json.loads(pq.read_schema(path).metadata[b"distill"])
    assert meta["student"] == student_digest(student) == recorded_student(tmp_path)
    assert not meta["metrics"]["success"]
    assert len(load_dataset(tmp_path)) == summary["rows"]

    again = generate([task], tmp_path, workers=1)  # resumed: the episode is not run again
    assert again["failed"] == 1 and again["samples"] == manifest["samples"]
    assert again["wall_seconds_this_run"] < 5.0

    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(DatasetError, match="another driver"):  # another student, or the expert
        generate([replace(task, student=None)], tmp_path, workers=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_an_expert_folder_records_no_student(tmp_path: Path) -> None:
    task = make_tasks(tmp_path, FeatureSpec(), seed=7, random=1)[0]
    manifest = generate([task], tmp_path, workers=1)
    assert manifest["succeeded"] == 1 and recorded_student(tmp_path) is None


def test_smg_dataset_takes_a_student_and_refuses_a_bad_one(tmp_path: Path,
                                                          student: bytes) -> None:
    model = tmp_path / "student.npz"  # the fixture's file
    out = tmp_path / "data"
    res = smg("dataset", "--random", "1", "--families", "doorway", "--student", str(model),
              "--out", str(out), "--workers", "1")
    assert res.exit_code == 0, res.stderr
    assert "the student driving" in res.stdout
    assert recorded_student(out) == student_digest(student)

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    res = smg("dataset", "--random", "1", "--student", str(bad), "--out", str(tmp_path / "x"))
    assert res.exit_code == 2 and "not a model file" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
