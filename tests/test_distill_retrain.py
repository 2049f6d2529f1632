"""``smg retrain`` end to end at a tiny size: data, a training per seed, validation, the choice,
a round of student-driven data (DAgger) and training again, and a rerun that keeps every finished
piece."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("torch")

from distill.dataset import recorded_student, student_digest
from distill.export import load_model
from distill.retrain import DAGGER_FAMILIES, Recipe, retrain


def test_retrain_chooses_by_validation_and_resumes(tmp_path: Path) -> None:
    recipe = Recipe(main_episodes=3, multi_episodes=0, crowd_episodes=1, dagger_rounds=1,
                    dagger_episodes=1, seeds=(0, 1), kinds=("barriernet",), epochs=1,
                    batch_size=64, validation=1, workers=1, jobs=2)
    lines: list[str] = []
    summary = retrain(tmp_path / "work", tmp_path / "out", recipe, log=lines.append)
    data = tmp_path / "work" / "data"
    crowd = json.loads((data / "crowd" / "manifest.json").read_text())
    assert crowd["perturbations"] == 1  # the first crowd family, doorway4, of seed 2
    assert summary["data"] == {"barriernet": [str(data / d) for d in
                                              ("main", "crowd", "dagger-barriernet-r1")]}
    first = json.loads((tmp_path / "work" / "retrain-r0.json").read_text())  # round 0's choice
    driver = Path(first["chosen"]["barriernet"]["file"])  # ... drove round 1's episodes
    assert driver.parent == tmp_path / "work" / "rounds" / "r0"
    assert recorded_student(data / "dagger-barriernet-r1") == student_digest(driver.read_bytes())
    dagger = json.loads((data / "dagger-barriernet-r1" / "manifest.json").read_text())
    assert dagger["perturbations"] == 1 and dagger["samples"] > 0
    assert dagger["families"] == [DAGGER_FAMILIES[0]]  # every family, the paper's first
    assert any(line.startswith("barriernet seed 1: epoch 1/1") for line in lines)  # progress
    chosen = summary["chosen"]["barriernet"]
    model = load_model(tmp_path / "out" / "barriernet.npz")
    assert model.kind == "barriernet" and model.training["config"]["seed"] == chosen["seed"]
    validation = summary["validation"]
    assert set(validation) == {"barriernet-s0", "barriernet-s1"}
    for v in validation.values():
        assert sum(v["counts"].values()) == 1  # one perturbation each
        assert v["solved"] == v["counts"].get("doorway/success", 0)
        assert (v["mean_ratio"] is None) == (v["solved"] == 0)
    assert chosen["reason"].startswith("fewest collisions")
    assert chosen["from"].startswith(str(tmp_path / "work" / "models" / "r1"))  # the last round
    saved = json.loads((tmp_path / "work" / "retrain.json").read_text())
    assert saved["chosen"] == summary["chosen"]

    candidates = sorted((tmp_path / "work" / "models").glob("r*/*.npz"))
    assert len(candidates) == 4  # two seeds, two rounds
    stamps = [p.stat().st_mtime_ns for p in candidates]
    lines.clear()
    again = retrain(tmp_path / "work", tmp_path / "out", recipe, log=lines.append)
    assert [p.stat().st_mtime_ns for p in candidates] == stamps  # nothing retrained
    assert sum("exists, kept" in line for line in lines) == 4
    assert again["chosen"] == summary["chosen"]
    assert not any("driving" in line for line in lines)  # validation read from the cache

    cache_path = tmp_path / "work" / "validation.json"  # a cache of format 1: counts only
    cache = json.loads(cache_path.read_text())
    cache_path.write_text(json.dumps({p: {"stamp": e["stamp"].split(":", 1)[1],
                                          "counts": {"doorway/success": 1}}
                                      for p, e in cache.items()}))
    lines.clear()
    assert retrain(tmp_path / "work", tmp_path / "out", recipe, log=lines.append) == again
    assert sum("driving" in line for line in lines) == 4  # validated again, not misread

    lines.clear()  # another epoch budget: the candidates are stale and trained again
    retrain(tmp_path / "work", tmp_path / "out", replace(recipe, epochs=2), log=lines.append)
    assert sum("trained otherwise" in line for line in lines) == 4
    assert any("recorded again" in line for line in lines)  # round 0 chose another file
    assert [p.stat().st_mtime_ns for p in candidates] != stamps


def test_recipe_rejects_bad_sizes() -> None:
    with pytest.raises(ValueError, match="kinds"):
        Recipe(kinds=("resnet",))
    with pytest.raises(ValueError, match="seeds"):
        Recipe(seeds=())
    with pytest.raises(ValueError, match="dagger-rounds"):
        Recipe(dagger_rounds=-1)
    with pytest.raises(ValueError, match="dagger-episodes"):
        Recipe(dagger_rounds=1, dagger_episodes=0)
