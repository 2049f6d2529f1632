"""The recipe of ``smg retrain``: its sizes, one default each (the command's options read them
from here). A module of its own, with no heavy import, so that the command line stays light."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["KINDS", "Recipe"]

KINDS = ("livenet", "barriernet")
"""The model kinds a retraining builds."""


@dataclass(frozen=True)
class Recipe:
    """The sizes of one retraining; the defaults are the shipped models' recipe."""

    main_episodes: int = 690
    multi_episodes: int = 120
    crowd_episodes: int = 150
    """Crowd perturbations (:data:`~mpc_smg.scenarios.families.CROWD_FAMILIES`, in turn)."""
    dagger_rounds: int = 0
    """Rounds in which the chosen model drives and the expert labels (:mod:`distill.retrain`,
    step 4); 0, the shipped models' recipe: the expert's own episodes only (one round's file
    gained in the crowds but lost ``doorway3``: docs/distillation.md, "A round of DAgger")."""
    dagger_episodes: int = 270
    """Perturbations each round records, 30 per family of
    :data:`distill.retrain.DAGGER_FAMILIES` (seed ``2 + round``)."""
    seeds: tuple[int, ...] = (0, 1)
    kinds: tuple[str, ...] = KINDS
    epochs: int = 30
    batch_size: int = 256
    validation: int = 270
    """30 per family (:func:`distill.figures.validation_perturbations`)."""
    tie_margin: float = 0.01
    """Solved counts this close to the best (a fraction of the validation episodes) tie, and
    speed decides (:mod:`distill.selection`): 1 %, 2 of 200, is well inside the sampling noise
    of a count on 200 episodes yet too small to cost a success target (3 points)."""
    workers: int = 2
    """Dask workers of the local cluster (data generation)."""
    jobs: int = 4
    """Trainings (and validations) at once."""

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise ValueError(f"kinds: {f'unknown {bad}' if bad else 'none given'}; choose from "
                             f"{', '.join(KINDS)}")
        if not self.seeds:
            raise ValueError("seeds: give at least one seed")
        if (self.main_episodes < 1 or self.validation < 1
                or min(self.multi_episodes, self.crowd_episodes) < 0):
            raise ValueError("main_episodes and validation must be >= 1, multi_episodes and "
                             "crowd_episodes >= 0")
        if self.dagger_rounds < 0 or (self.dagger_rounds and self.dagger_episodes < 1):
            raise ValueError(f"dagger-rounds {self.dagger_rounds}, dagger-episodes "
                             f"{self.dagger_episodes}: rounds must be >= 0, and a round needs "
                             f"at least one episode")
        if not 0 <= self.tie_margin < 1:
            raise ValueError(f"tie_margin: {self.tie_margin} is not a fraction in [0, 1)")
