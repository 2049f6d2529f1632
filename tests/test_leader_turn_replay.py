"""A leader that turns across its follower, replayed (docs/safety.md, "A leader that turns
across its follower").

``models/livenet-dagger-r1.npz`` is the LiveNet file of one DAgger round (``smg retrain --kinds
livenet --dagger-rounds 1``; not shipped). In ``doorway3`` #800 of seed 0, a brake-safe start,
its robot 2 brakes and turns at the full turn rate across the line of robot 1, which follows at
0.30 m/s, 0.43 m behind. While no clause made a robot answer for the robots behind it, the two
touched (-22.6 mm): the follower relied on clause 3 (a leader keeps its heading). Clause 4 now
checks the braking of every moving robot behind, so the turn is refused while the follower's
braking path is in the way."""

from __future__ import annotations

from pathlib import Path

from distill.runtime import make_distilled
from mpc_smg.control.safety import brake_safe_start
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenarios.families import sample
from mpc_smg.sim import simulate

MODEL = Path(__file__).parent / "models" / "livenet-dagger-r1.npz"


def test_a_leader_turning_across_its_follower_keeps_clear() -> None:
    scen = sample("doorway3", 0, 800)
    assert brake_safe_start(scen)  # a contact from here is the controller's
    rollout = simulate(scen, [make_distilled("livenet", model=MODEL) for _ in scen.agents])
    metrics = compute_metrics(rollout, None)
    assert not metrics.collision, min(a.min_clearance for a in metrics.per_agent)
