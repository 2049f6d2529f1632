"""The rule that picks the shipped seed (``distill.selection``) on constructed validation
episodes, the versioned cache of ``smg retrain``'s validation (no training, no simulation), and
the validation command at two episodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from distill.recipe import Recipe
from distill.retrain import (
    VALIDATION_FORMAT,
    stale_validations,
    validate_candidates,
    validation_stamp,
)
from distill.selection import ValidationEpisode, score, select

N = 200


def episodes(solved: int, collisions: int = 0, ratio: float = 1.2,
             faster_on: range = range(0)) -> list[ValidationEpisode]:
    """``N`` episodes: the first ``solved`` succeed at ``ratio`` (0.1 less on ``faster_on``),
    the next ``collisions`` collide, the rest deadlock."""
    out = []
    for i in range(N):
        if i < solved:
            r = ratio - 0.1 if i in faster_on else ratio
            out.append(ValidationEpisode(f"e{i:03d}", "doorway", "success", r))
        else:
            outcome = "collision" if i < solved + collisions else "deadlock"
            out.append(ValidationEpisode(f"e{i:03d}", "doorway", outcome, None))
    return out


def test_a_collision_outranks_any_number_of_successes() -> None:
    chosen = select({0: episodes(190, collisions=1, ratio=1.0), 1: episodes(150, ratio=1.5)},
                    tie_margin=0.01)
    assert chosen.seed == 1 and chosen.contenders == (1,)
    assert chosen.scores[0].collisions == 1 and chosen.scores[1].collisions == 0


def test_solved_counts_within_the_margin_tie_and_speed_decides() -> None:
    # seed 1 solves one episode more (1 / 200 = 0.5 % <= 1 %): a tie, and seed 0 is faster
    chosen = select({0: episodes(173, ratio=1.10), 1: episodes(174, ratio=1.15)}, 0.01)
    assert chosen.contenders == (0, 1) and chosen.seed == 0
    assert chosen.common_episodes == 173  # the episodes both solve
    assert chosen.common_ratio == pytest.approx({0: 1.10, 1: 1.15})
    assert "seed 0" in chosen.reason.rsplit(";", 1)[-1]


def test_beyond_the_margin_the_count_decides_whatever_the_speed() -> None:
    # three episodes more (1.5 % > 1 %): seed 1 wins although slower
    chosen = select({0: episodes(171, ratio=1.0), 1: episodes(174, ratio=1.5)}, 0.01)
    assert chosen.contenders == (1,) and chosen.seed == 1
    assert chosen.common_ratio == {}
    # the margin's edge is inclusive: two episodes (1 % of 200) still tie
    assert select({0: episodes(172, ratio=1.0), 1: episodes(174, ratio=1.5)}, 0.01).seed == 0
    # with no margin, only the best count contends
    assert select({0: episodes(173, ratio=1.0), 1: episodes(174, ratio=1.5)}, 0.0).seed == 1


def test_the_ratio_is_compared_on_the_episodes_every_contender_solves() -> None:
    # seed 1's own successes include an extra slow one (episode 173 at 3.0): over its own
    # successes it is slower, over the 173 both solve it is faster
    slow_extra = episodes(174, ratio=1.04, faster_on=range(173))
    slow_extra[173] = ValidationEpisode("e173", "doorway", "success", 3.0)
    chosen = select({0: episodes(173, ratio=0.95), 1: slow_extra}, 0.01)
    assert chosen.scores[1].mean_ratio > chosen.scores[0].mean_ratio
    assert chosen.common_ratio == pytest.approx({0: 0.95, 1: 0.94})
    assert chosen.seed == 1


def test_equal_ratios_or_no_shared_success_go_to_the_lowest_seed() -> None:
    assert select({2: episodes(174), 1: episodes(174), 5: episodes(173)}, 0.01).seed == 1
    disjoint = [ValidationEpisode(e.name, e.family, "deadlock", None) if e.outcome == "success"
                else ValidationEpisode(e.name, e.family, "success", 1.0)
                for e in episodes(100)]
    chosen = select({3: episodes(100, ratio=2.0), 4: disjoint}, 0.01)
    assert chosen.common_episodes == 0 and chosen.seed == 3
    assert "no episode that they all solve" in chosen.reason


def test_select_refuses_candidates_on_different_episodes() -> None:
    with pytest.raises(ValueError, match="different episodes"):
        select({0: episodes(10), 1: episodes(10)[:-1]}, 0.01)
    with pytest.raises(ValueError, match="different episodes"):
        select({0: episodes(10), 1: episodes(10)[::-1]}, 0.01)


def test_score_counts_and_means_over_the_candidates_own_successes() -> None:
    s = score(7, episodes(4, collisions=2, ratio=1.5, faster_on=range(2)))
    assert (s.seed, s.episodes, s.solved, s.collisions) == (7, N, 4, 2)
    assert s.mean_ratio == pytest.approx(1.45)
    assert str(s) == "4/200 solved, 2 collisions, mean makespan ratio 1.4500 over the solved"
    assert "ratio - over" in str(score(0, episodes(0)))


def test_recipe_rejects_a_margin_that_is_no_fraction() -> None:
    with pytest.raises(ValueError, match="tie_margin"):
        Recipe(tie_margin=1.0)
    with pytest.raises(ValueError, match="tie_margin"):
        Recipe(tie_margin=-0.01)


def test_an_old_format_validation_cache_is_validated_again(tmp_path: Path) -> None:
    recipe = Recipe(kinds=("livenet",), seeds=(0, 1), validation=2)
    candidates = {("livenet", s): tmp_path / "models" / f"livenet-s{s}.npz" for s in (0, 1)}
    for p in candidates.values():
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"")  # only its modification time matters to the cache
    new, old = candidates[("livenet", 0)], candidates[("livenet", 1)]
    recorded = [ValidationEpisode("a", "doorway", "success", 1.25).to_json(),
                ValidationEpisode("b", "doorway", "deadlock", None).to_json()]
    cache = {str(new): {"stamp": validation_stamp(new, recipe), "episodes": recorded},
             # format 1: "mtime:episodes" and outcome counts only
             str(old): {"stamp": f"{old.stat().st_mtime_ns}:{recipe.validation}",
                        "counts": {"doorway/success": 2}}}
    assert validation_stamp(new, recipe).startswith(f"v{VALIDATION_FORMAT}:")
    assert stale_validations(list(candidates.values()), cache, recipe) == [old]
    assert stale_validations([new], cache, Recipe(validation=3)) == [new]  # another size

    (tmp_path / "validation.json").write_text(json.dumps({str(new): cache[str(new)]}))
    lines: list[str] = []
    results = validate_candidates({("livenet", 0): new}, tmp_path, recipe, lines.append)
    assert [e.to_json() for e in results[new]] == recorded  # read back, nothing recomputed
    assert lines == ["livenet seed 0: 1/2 solved, 0 collisions, mean makespan ratio 1.2500 over "
                     "the solved (validation)"]


def test_the_validation_command_prints_counts_and_the_mean_ratio(monkeypatch, capsys) -> None:
    """``python -m distill.figures MODEL --validation N`` (docs/distillation.md), at N = 2."""
    from distill import figures
    from distill.runtime import default_model_path

    model = default_model_path("livenet")
    monkeypatch.setattr("sys.argv", ["distill.figures", str(model), "--validation", "2"])
    figures.main()
    episodes = figures.closed_loop_validation(model, 2)
    s = score(0, episodes)
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"{model}: {s.solved}/2 solved, {s.collisions} collisions, "
                           f"mean makespan ratio {s.mean_ratio:.4f} over the solved (")
    # every success has a ratio, and no pair beats the slowest robot's solo bound
    assert s.solved >= 1
    assert all(e.makespan_ratio is not None and e.makespan_ratio >= 1.0
               for e in episodes if e.outcome == "success")


def test_the_validation_draws_every_family_in_turn() -> None:
    """The closed-loop validation that chooses the shipped seed covers the crowds too (they
    are in the data since ``smg retrain`` records them)."""
    from distill.figures import validation_perturbations
    from distill.perturb import FAMILIES

    perts = validation_perturbations(27)
    assert {p.family for p in perts} == set(FAMILIES)
    assert [p.family for p in perts[:2]] == ["doorway", "intersection"]
