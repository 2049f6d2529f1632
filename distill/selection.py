"""How ``smg retrain`` picks one model of each kind among its training seeds, from every
candidate's closed-loop validation episodes (:func:`distill.figures.closed_loop_validation`).

The rule weighs only what the validation can tell apart:

1. **fewest collisions**: a collision is a safety failure, so it outranks any success;
2. among those, the **contenders**: every candidate whose solved count is within the tie margin
   (:attr:`distill.recipe.Recipe.tie_margin`, a fraction of the validation episodes) of the
   best; a difference that small is sampling noise, not a better model;
3. among the contenders, the **lowest mean makespan ratio** (makespan over the episode's solo
   bound, :func:`mpc_smg.sweep.makespan_ratio`) over the validation episodes that every
   contender solves, so that each is judged on the same episodes;
4. then the **lowest seed** (also when the contenders share no solved episode).

No torch, no simulator: the rule is a function of the recorded episodes.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

__all__ = ["CandidateScore", "Selection", "ValidationEpisode", "outcome_counts", "score", "select"]


@dataclass(frozen=True)
class ValidationEpisode:
    """One validation episode of one candidate: what the selection needs of it."""

    name: str
    """The scenario's name (the same episode has the same name for every candidate)."""
    family: str
    outcome: str
    """success, collision, deadlock or timeout."""
    makespan_ratio: float | None
    """Makespan over the solo bound (None unless the episode succeeded)."""

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "family": self.family, "outcome": self.outcome,
                "makespan_ratio": self.makespan_ratio}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ValidationEpisode:
        return cls(str(data["name"]), str(data["family"]), str(data["outcome"]),
                   None if data["makespan_ratio"] is None else float(data["makespan_ratio"]))


def outcome_counts(episodes: list[ValidationEpisode]) -> Counter[tuple[str, str]]:
    """Episodes by (family, outcome)."""
    return Counter((e.family, e.outcome) for e in episodes)


@dataclass(frozen=True)
class CandidateScore:
    """One candidate's validation in three numbers."""

    seed: int
    episodes: int
    solved: int
    collisions: int
    mean_ratio: float | None
    """Mean makespan ratio over the episodes this candidate solves (None: it solves none)."""

    def __str__(self) -> str:
        ratio = "-" if self.mean_ratio is None else f"{self.mean_ratio:.4f}"
        return (f"{self.solved}/{self.episodes} solved, {self.collisions} collisions, "
                f"mean makespan ratio {ratio} over the solved")


def score(seed: int, episodes: list[ValidationEpisode]) -> CandidateScore:
    ratios = _solved_ratios(episodes)
    return CandidateScore(seed, len(episodes), len(ratios),
                          sum(e.outcome == "collision" for e in episodes),
                          sum(ratios.values()) / len(ratios) if ratios else None)


def _solved_ratios(episodes: list[ValidationEpisode]) -> dict[str, float]:
    """Episode name -> makespan ratio of the solved episodes (a success always has a makespan;
    one without a solo bound would have no ratio and could not be compared, so it is left
    out)."""
    return {e.name: e.makespan_ratio for e in episodes
            if e.outcome == "success" and e.makespan_ratio is not None}


@dataclass(frozen=True)
class Selection:
    """The chosen seed and why."""

    seed: int
    scores: dict[int, CandidateScore]
    contenders: tuple[int, ...]
    """Fewest collisions and solved within the tie margin of the best of those."""
    common_episodes: int
    """Validation episodes that every contender solves."""
    common_ratio: dict[int, float]
    """Each contender's mean makespan ratio over those (empty with one contender or none)."""
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {"seed": self.seed, "contenders": list(self.contenders),
                "common_episodes": self.common_episodes,
                "common_mean_ratio": {str(s): r for s, r in self.common_ratio.items()},
                "reason": self.reason}


def select(episodes: dict[int, list[ValidationEpisode]], tie_margin: float) -> Selection:
    """The rule of this module over ``seed -> that candidate's validation episodes`` (the same
    episodes for every seed)."""
    if not episodes:
        raise ValueError("no candidate to select from")
    names = {tuple(e.name for e in eps) for eps in episodes.values()}
    if len(names) != 1:
        raise ValueError("candidates validated on different episodes")
    n = len(names.pop())
    if n == 0:
        raise ValueError("candidates validated on no episode")
    scores = {seed: score(seed, e) for seed, e in sorted(episodes.items())}
    fewest = min(s.collisions for s in scores.values())
    safe = [s for s in scores.values() if s.collisions == fewest]
    best = max(s.solved for s in safe)
    contenders = tuple(s.seed for s in safe if (best - s.solved) / n <= tie_margin)
    why = [f"fewest collisions ({fewest}): seed{_plural(safe)} {_seeds(s.seed for s in safe)}",
           f"solved within {tie_margin * 100:g} % of the {n} episodes of the best ({best}): "
           f"seed{_plural(contenders)} {_seeds(contenders)}"]
    common_ratio: dict[int, float] = {}
    common: list[str] = []
    if len(contenders) > 1:
        solved = {seed: _solved_ratios(episodes[seed]) for seed in contenders}
        common = sorted(set.intersection(*(set(r) for r in solved.values())))  # a fixed sum order
        if common:
            common_ratio = {seed: sum(r[name] for name in common) / len(common)
                            for seed, r in solved.items()}
            why.append(f"mean makespan ratio over the {len(common)} episodes they all solve: "
                       + ", ".join(f"seed {s} {r:.4f}" for s, r in common_ratio.items()))
        else:
            why.append("no episode that they all solve")
    chosen = min(contenders, key=lambda s: (common_ratio.get(s, 0.0), s))
    tied = [s for s in contenders if common_ratio.get(s, 0.0) == common_ratio.get(chosen, 0.0)]
    why.append(f"seed {chosen}" + (" (lowest seed)" if len(tied) > 1 else ""))
    return Selection(chosen, scores, contenders, len(common), common_ratio, "; ".join(why))


def _plural(items: Any) -> str:
    return "s" if len(list(items)) > 1 else ""


def _seeds(seeds: Any) -> str:
    return ", ".join(str(s) for s in seeds)
