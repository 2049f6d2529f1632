r"""The braking invariant: from every state a robot is left in, braking along its heading is safe.

**Statement.** A robot's state ``x = (p, theta, v)`` is *brake-safe* when braking fully along its
heading from ``x`` (:func:`mpc_smg.model.dynamics.braking_control`, which covers at most
:func:`mpc_smg.model.dynamics.braking_distance` ``(v)``) keeps its disc, grown by
:data:`~mpc_smg.control.safety.tolerances.HARD_MARGIN`, clear of

1. every static capsule of the map,
2. every robot that is stopped (speed at most ``stopped_speed``), where it stands,
3. every *leader* (a moving robot ahead whose heading is within ``arccos(follow_cos)`` of this
   one's) along its path: the capsule of its radius along its heading from the nearest point
   where it could stop (:func:`mpc_smg.model.dynamics.braking_distance_min`) to the farthest
   point where it can be at rest if it drives on at full throttle while this robot still
   moves (this step and the braking steps of its next speed,
   :meth:`BrakingInvariant.moving_steps`) and brakes from then on
   (:func:`~mpc_smg.model.dynamics.full_throttle_travel` and
   :func:`~mpc_smg.model.dynamics.braking_distance`),

and when, in addition, for every other moving robot (speed above ``stopped_speed``), this
robot applying its control now and braking fully from the next step never touches that robot
doing the same after its own control this step (clause 4, :func:`braking_paths_clear`), for
that control sampled as

* next speeds ``v_j - a dt``, ``v_j`` and ``v_j + a dt`` and next headings ``theta_j`` and
  ``theta_j +- omega_max dt`` (nine samples), for a robot ahead (its centre in front of this
  robot's heading normal) with no liveness role, and for one this robot yields to (their
  roles, :func:`mpc_smg.model.liveness.decide_order`, passed as ``roles``) wherever it is;
* braking along its heading only, for a robot that yields to this one, and for one behind
  this robot (its centre not in front of the heading normal) with no liveness role: the
  fallback of a robot that has this one ahead and checks it by the nine samples. Where that
  braking meets this robot braking too (beyond the premise of the four cases below: the pair
  was left safe for both braking; under an observation spread, a robot behind may be seen
  faster than it is), the control must only bring this robot no nearer to it than braking
  would (:func:`_no_nearer_than_braking`): this robot may still brake or drive away.

A robot at rest that stays at rest meets clause 4 (it is an obstacle the others' clause 2 keeps
away from); one that starts from rest meets it against every other robot, stopped or moving,
ahead or not, with the nine samples and no role relief, except that another robot also at rest
is sampled staying, or starting at ``a_max dt`` only along those of its three headings whose
braking line is clear of this robot where it stands: the starts its own clause 2 allows it
this step, when it sees this robot at rest (*assuming*, as the induction does, that it keeps
the invariant). Without that exception two robots that came to rest a few millimetres apart
(the hard margin and one start's braking line, ``a_max dt^2``) could never start again: each
sampled the other driving into it (a LiveNet robot waiting 1 mm behind one parked at its goal,
``doorway3``). By the same assumption, a sample of a moving robot that comes nearer to this one
standing than the pair may is one that robot's invariant refuses while this one stands (its
clause 2, or its clause 4 against this robot's braking, which at rest is standing), so against
such a sample the start need only come no nearer than standing; every sample it may take is
checked in full. Checked in full, a robot could not start away from one creeping up behind it,
and under sensing noise a robot at rest is seen moving at half the steps. (Under noise the other
robot checks this one's braking from the speed it sees, so "standing" holds to the spread; the
randomized noisy tests cover it.)

*On the margin's edge*, where braking lines end (to :data:`LENGTH_TOL`), "clear" is read as "not
nearer": a disc that touches a capsule by at most :data:`HARD_MARGIN` is clear of it along a
heading that leaves it (:func:`mpc_smg.model.geometry.ray_free_distance`'s ``leave_within``), and
clause 4 asks a pair within each other's margin never to come nearer than it is
(:func:`_nearest_allowed`); touching deeper than the margin is never clear. Without this, a robot
stopped on another's margin edge could move in no direction, away included (a LiveNet robot
parked at its goal could not make way, ``doorway3`` #2).

**Two faces.** :meth:`BrakingInvariant.bounds` is the box face: it caps the next speed so that
the next state, if the robot holds its heading, is brake-safe against 1-3 (:func:`control_bounds`
with :meth:`BrakingInvariant.free_distance`). :meth:`BrakingInvariant.holds_after` is the check
face: it tells whether the state a control leads to is brake-safe, turn included. The box takes
the leaders' paths over the moving steps of the fastest next speed, the check face over those of
the next speed it checks (one or two steps fewer), so the box is within what the check accepts.
The distilled runtime's shield and the experts' fallback chain accept an answer only if
:meth:`~BrakingInvariant.holds_after` holds (:mod:`mpc_smg.control.safety.shield`); the experts' NLP
encodes clauses 1 and 3 by the points at :data:`BRAKING_LINE_FRACTIONS` of the braking line of
every planned state, clear of the walls and of the leaders' paths of
:meth:`BrakingInvariant.planned_leader_paths`.

**What it guarantees, and what it assumes.** If a robot's state is brake-safe, braking keeps
it brake-safe (it stays on its own braking line, which only shortens), so a robot that finds no
acceptable control can always brake, and:

* it never touches a wall (1 needs nothing of the others);
* it never touches a stopped robot, *assuming* stopped robots stay where they are, which
  every robot keeps: one that starts from rest checks all the others first (a start that the
  others, taking it for an obstacle, did not cover, let a yielder touch a leader that had
  stopped and started again in the randomized four-case test);
* it never runs into a leader, *assuming* the leader keeps its heading, with the same
  ``a_max`` and ``v_max``, and does not reverse (the robots cannot). Clause 3's set follows:
  the leader's nearest stopping point only moves forward along its heading (one step of any
  control moves it ``v dt`` and leaves a speed of at least ``v - a_max dt``, from which it
  cannot stop sooner), and by the time this robot is at rest the leader can be no farther
  than full throttle takes it; the leader's braking distance from there is added because this
  robot, at rest, becomes an obstacle of the leader's clause 2, whose braking line is then
  already clear of it. Braking keeps clause 3: one step later the leader's segment lies within
  this one (its near end moved forward, its far end is reached with one step fewer to go) and
  this robot's braking line has only shortened. Taken without time, the segment costs nothing
  against a leader parallel to this robot or heading away from its line (the ray meets it at
  its near end first: the free distance of the old disc at the stopping point); a leader
  whose heading converges on that line comes nearer to it the farther it drives, and the disc
  alone let a follower passing 0.22 m beside it be hit (closed-loop validation of a
  BarrierNet candidate, ``doorway3-s99-00166``, -1.9 cm; the test replays its step 20).
  Positions short of the stopping point the leader holds only while it brakes, which clause 4
  samples in time (its braking from its next step); profiles that brake and then speed up
  again are covered by the randomized test, not by that argument. The leader's turn is
  outside clause 3 (bounded by ``omega_max`` over a whole stop, 0.5 rad/s for the 3.2 s of a
  stop from 0.3 m/s with the built-in limits, the path would become a fan of +-92 degrees):
  the leader answers for it instead, by its clause 4 against the braking of every robot
  behind it, so it never turns (or speeds) into the braking path of a follower, and the pair
  stays safe for both braking (the four cases below). Outside the statement: a robot that
  this one overtakes: once this robot is ahead of the other's heading normal it is the
  other's leader, for the other's clause 3;
* against robots crossing ahead, the guarantee covers exactly the sampled next speeds and
  turns of the other robot this step (the extremes and the middle), *assuming* that robot
  brakes from its next step on when it must: the induction holds when every robot keeps the
  invariant. A pair with no role is checked by both robots: the one that has the other
  ahead against its nine samples, the other against its braking (two robots behind each
  other's heading normals check each other's braking, which they can always do: they move
  apart while both brake). A pair with liveness roles
  (both robots decide them identically, from the same two states) is checked by both, wherever
  they are: with the "ahead" rule alone, a leader coming from behind a yielder's normal was
  checked by no one (closed-loop validation of the shipped LiveNet, doorway-3 perturbations 62
  and 78 of seed 99: -4.7 mm and -22.7 mm). The state after a step stays safe for both braking
  in each of the four cases:
  the yielder's control kept clause 4 against every sample of the leader's (its braking
  included) or the yielder brakes, and the leader's control kept clause 4 against the yielder's
  braking or the leader brakes (braking from a safe pair keeps it safe). The leader thus never
  steers or speeds into the yielder's braking path, yet is not held back by the yielder's
  other options: when the leader checked all nine samples of the yielder too, both braked for
  each other (it cost the expert 4 s of intersection-4's makespan), and when it checked none a
  reckless leader turned into its yielder (the reckless-network test, -6.9 mm). MPC-CBF and
  BarrierNet, whose roles bind no one, pass no roles.

A robot behind this one is its concern only through that robot's braking: the one behind
checks this one against all nine samples (it has it ahead), so the same four cases hold with
this robot as the "leader". Without that check a leader could turn across the braking path of
a follower that relied on clause 3's straight path, and nothing answered for the turn (a
LiveNet file of a DAgger round, ``doorway3`` #800 of seed 0, -22.6 mm from a brake-safe
start; the randomized test of a leader turning at the full rate across a fast follower's line
touched in 16 of 300 draws). The check never refuses this robot's braking. Beyond the
premise it asks for no more than braking: refusing every control there, robots ahead braked
for followers that the spread only made look unable to stop (the issue's noise and delay:
LiveNet's ``doorway3`` 84 -> 69 of 100, ``intersection`` 96 -> 88). With noisy or delayed
observations the others
are grown by the sensing margin (where they are) and every clause takes their true speeds and
headings anywhere within the observation :class:`~mpc_smg.control.safety.sensing.Spread`
(where they stop, which way they turn): clause 3's segment from the slowest speed's near end
to the fastest's far end, its radius grown for the heading's spread (:func:`leader_capsule`),
and clause 4's samples widened at both ends, the exact ones kept. Noise beyond the
``SENSING_Z`` standard deviations of the bounds, the turn a robot may have made during the
delay, and two robots whose noisy views order a pair each its own way, are outside the
statement. ``tests/test_safety_invariant.py`` tests each
clause as written.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from mpc_smg.control.safety.sensing import EXACT, Spread
from mpc_smg.control.safety.shield import SafetySpec
from mpc_smg.control.safety.tolerances import HARD_MARGIN, LENGTH_TOL, SPEED_TOL
from mpc_smg.model.dynamics import (
    braking_distance,
    braking_distance_min,
    braking_speed_cap,
    braking_steps,
    full_throttle_travel,
)
from mpc_smg.model.geometry import Capsules, ray_free_distance
from mpc_smg.scenario import Limits, Scenario

__all__ = [
    "BRAKING_LINE_FRACTIONS",
    "BrakingInvariant",
    "brake_safe_start",
    "braking_paths_clear",
    "control_bounds",
    "free_distance_ahead",
    "is_leader",
    "leader_capsule",
    "leader_path",
]

_NO_WALLS = Capsules.empty()

_Track = list[tuple[float, float, float, float, bool]]
"""A robot's path in :func:`braking_paths_clear`, step by step (:func:`_braking_track`)."""

BRAKING_LINE_FRACTIONS = (0.5, 1.0)
"""Where the experts' NLP samples the braking line of every planned state (a smooth encoding;
the applied control is checked exactly by :meth:`BrakingInvariant.holds_after`)."""


def control_bounds(v: float, dt: float, limits: Limits, free_distance: float = math.inf
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Box on ``(omega, a)`` that keeps the next speed within ``[0, v_max]`` and at or below the
    speed from which braking still stops within ``free_distance`` along the heading
    (:func:`mpc_smg.model.dynamics.braking_speed_cap`). When even full braking does not fit, the box
    leaves full braking only."""
    v = max(float(v), 0.0)
    a_lo = max(-limits.a_max, -v / dt)
    v_next = min(limits.v_max, braking_speed_cap(free_distance, v, dt, limits.a_max))
    a_hi = max(min(limits.a_max, (v_next - v) / dt), a_lo)
    return np.array([-limits.omega_max, a_lo]), np.array([limits.omega_max, a_hi])


def free_distance_ahead(state: np.ndarray | Sequence[float], radius: float, caps: Capsules,
                        others: np.ndarray, stopped_speed: float, follow_cos: float, dt: float,
                        limits: Limits, steps: int, spread: Spread = EXACT) -> float:
    """How far the robot can drive along its heading before it touches a static capsule, a
    stopped robot or the path of a leader (clauses 1-3 of the module docstring): the segment
    along the leader's heading from its nearest stopping point to the farthest point at which
    it can be at rest if it drives on for ``steps`` steps (those in which this robot may still
    move, counted from the observation) and brakes from then on. ``others``: rows
    ``(x, y, theta, v, r)``; ``spread``: how far a leader's true speed and heading may lie from
    its row's (:func:`leader_capsule`).

    Other moving robots (crossing, oncoming) are not obstacles on the ray: counting them made a
    robot keep a braking distance to robots that would be gone by the time it got there, and
    cost the doorway 2-4 s; :func:`braking_paths_clear` covers them instead.
    """
    px, py = float(state[0]), float(state[1])
    c, s = math.cos(state[2]), math.sin(state[2])
    extra = []
    for x, y, th, v, r in np.asarray(others, dtype=float).reshape(-1, 5).tolist():
        if v <= stopped_speed + SPEED_TOL:
            extra.append((x, y, x, y, r))
        elif is_leader(x - px, y - py, c, s, th, follow_cos):
            extra.append(leader_capsule(x, y, th, v, r, steps, dt, limits, spread))
    return ray_free_distance((px, py), (c, s), radius, caps, extra, HARD_MARGIN)


def is_leader(dx: float, dy: float, c: float, s: float, theta: float, follow_cos: float,
              behind: float = 0.0) -> bool:
    """Clause 3's test of a moving robot at offset ``(dx, dy)`` heading ``theta``, seen from a
    robot heading ``(c, s)``: its centre is ahead of that robot's heading normal (or less than
    ``behind`` m behind it) and its heading within ``arccos(follow_cos)`` of that robot's."""
    return dx * c + dy * s > -behind and c * math.cos(theta) + s * math.sin(theta) >= follow_cos


def leader_path(x: float, y: float, theta: float, v: float, steps: int, dt: float,
                limits: Limits, speed_spread: float = 0.0) -> tuple[float, float, float, float]:
    """Clause 3's segment of a leader at ``(x, y)`` heading ``theta`` at speed ``v``,
    ``(sx, sy, ex, ey)`` along its heading: from its nearest stopping point
    (:func:`~mpc_smg.model.dynamics.braking_distance_min`) to the farthest point at which it
    can be at rest if it drives on at full throttle for ``steps`` steps and brakes from then on
    (:func:`~mpc_smg.model.dynamics.full_throttle_travel` plus
    :func:`~mpc_smg.model.dynamics.braking_distance` of its speed then), for a true speed
    anywhere within ``speed_spread`` of ``v``: the near end from the slowest, the far end from
    the fastest."""
    a_max = limits.a_max
    near = braking_distance_min(max(v - speed_spread, 0.0), dt, a_max)
    travel, top = full_throttle_travel(min(v + speed_spread, limits.v_max), steps, dt, a_max,
                                       limits.v_max)
    far = travel + braking_distance(top, dt, a_max)
    c, s = math.cos(theta), math.sin(theta)
    return x + near * c, y + near * s, x + far * c, y + far * s


def leader_capsule(x: float, y: float, theta: float, v: float, r: float, steps: int,
                   dt: float, limits: Limits, spread: Spread = EXACT
                   ) -> tuple[float, float, float, float, float]:
    """Clause 3's capsule ``(sx, sy, ex, ey, r)`` of a leader of radius ``r``: its
    :func:`leader_path` for a true speed within ``spread.speed`` of ``v``, the radius grown by
    the far end's distance times ``spread.heading``: a point ``s`` along a heading within
    ``spread.heading`` of ``theta`` lies within ``s * spread.heading`` of the point ``s`` along
    ``theta`` (the chord ``2 s sin(delta / 2)``), so the capsule holds the true path."""
    sx, sy, ex, ey = leader_path(x, y, theta, v, steps, dt, limits, spread.speed)
    return sx, sy, ex, ey, r + spread.heading * math.hypot(ex - x, ey - y)


def braking_paths_clear(state: np.ndarray, u: np.ndarray, radius: float, others: np.ndarray,
                        dt: float, limits: Limits, stopped_speed: float,
                        roles: Mapping[int, bool] = MappingProxyType({}),
                        spread: Spread = EXACT) -> bool:
    """Clause 4 of the module docstring: this robot, applying ``u`` now and braking fully from
    the next step, stays clear of every other moving robot (speed above ``stopped_speed``;
    clause 2 covers the others) that does the same after its own control this step (which does
    not move it this step, under forward Euler), for next speeds ``v - a_max dt``, ``v`` and
    ``v + a_max dt`` within ``[0, v_max]`` and next headings ``theta - omega_max dt``,
    ``theta`` and ``theta + omega_max dt`` (nine samples of what it can do this step) if it is
    ahead of this robot, and braking along its heading from now on (its fallback) if it is
    behind; against that braking, where this robot's own braking would meet it too, the
    control must come no nearer than braking would. ``roles``: row -> whether this robot goes
    first before that robot, wherever it is: a yielder is sampled braking, a robot this one
    yields to by the nine samples. A robot at rest
    that stays at rest is clear (the others' clause 2 keeps away from it); one that starts
    checks every other robot, stopped ones included (they may start too), with all nine
    samples: the others took it for an obstacle that stays, so none of them covered its start;
    another robot at rest is sampled with only the starts its own clause 2 allows against this
    robot standing (:func:`_starts_past`); against a sample of another robot that comes nearer
    to this one standing than allowed (one its own invariant refuses) the start need only come
    no nearer than standing. ``spread``: the others' true speeds and headings may
    lie that far from their rows', so every sampled range gains its widened ends (next speeds
    ``v -+ (a_max dt + spread.speed)``, turns ``+-(omega_max dt + spread.heading)``; a yielder's
    braking from both ends of its speed's spread too, along both ends of its heading's) and
    keeps the exact samples: the check with a spread refuses whatever the exact one refuses.

    Within a step every robot moves along a straight line at a constant speed (forward Euler),
    so a pair's closest approach in each step is exact.
    """
    px, py, th, v = np.asarray(state, dtype=float).tolist()
    u0, u1 = np.asarray(u, dtype=float).tolist()
    c, s = math.cos(th), math.sin(th)
    c_next, s_next = math.cos(th + u0 * dt), math.sin(th + u0 * dt)
    v_next = min(max(v + u1 * dt, 0.0), limits.v_max)
    step, turn = limits.a_max * dt, limits.omega_max * dt
    dv, dth = spread.speed, spread.heading
    at_rest = v <= stopped_speed + SPEED_TOL
    starting = at_rest and v_next > stopped_speed + SPEED_TOL
    if at_rest and not starting:
        return True  # an obstacle that stays where it is: clause 2 of every other robot
    rows = np.asarray(others, dtype=float).reshape(-1, 5).tolist()
    track: _Track | None = None  # this robot's, made once
    braking: _Track | None = None  # this robot's if it brakes instead, made once if needed
    for row, (x, y, th_j, v_j, r_j) in enumerate(rows):
        if not starting and v_j <= stopped_speed + SPEED_TOL:
            continue
        reach = radius + r_j
        top, top_wide = min(v_j + step, limits.v_max), min(v_j + step + dv, limits.v_max)
        low, low_wide = max(v_j - step, 0.0), max(v_j - step - dv, 0.0)
        travel = (max(v, 0.0) * dt + braking_distance(v_next, dt, limits.a_max)
                  + max(v_j + dv, 0.0) * dt + braking_distance(top_wide, dt, limits.a_max))
        if math.hypot(x - px, y - py) >= reach + travel:
            continue  # too far apart to meet before both have stopped
        if track is None:
            track = _braking_track(px, py, c, s, max(v, 0.0), c_next, s_next, v_next, dt, step)
        jc0, js0 = math.cos(th_j), math.sin(th_j)
        near = _nearest_allowed(x - px, y - py, reach)
        if roles.get(row, (x - px) * c + (y - py) * s <= 0.0) and not starting:
            # a yielder, or a robot behind: its fallback only, braking along its heading
            other = ((x, y, max(v_j, 0.0), jc0, js0),
                     sorted({low_wide, low, max(v_j - step + dv, 0.0)}), _fan(th_j, 0.0, dth))
            on_track = _closest_approaches(track, *other, dt, step, -math.inf)
            if near is None or min(on_track) < near:
                if braking is None:
                    braking = _braking_track(px, py, c, s, max(v, 0.0), c, s,
                                             max(v - step, 0.0), dt, step)
                on_braking = _closest_approaches(braking, *other, dt, step, -math.inf)
                if not _no_nearer_than_braking(on_track, on_braking, near):
                    return False
            continue
        if near is None:
            return False
        turns = _fan(th_j, turn, dth)
        if v_j <= stopped_speed + SPEED_TOL:  # both at rest
            line = braking_distance(top, dt, limits.a_max)
            samples = [([0.0], [(jc0, js0)]),
                       (sorted({top, top_wide}), _starts_past(x, y, turns, px, py, reach,
                                                              line))]
        else:
            samples = [(sorted({low_wide, low, v_j, top, top_wide}), turns)]
        other = (x, y, max(v_j, 0.0), jc0, js0)
        for speeds, headings in samples:
            if not headings or not _paths_meet(track, other, speeds, headings, near, dt, step):
                continue
            if not starting:
                return False
            if braking is None:  # of a robot at rest: standing where it is
                braking = _braking_track(px, py, c, s, max(v, 0.0), c, s,
                                         max(v - step, 0.0), dt, step)
            # a sample nearer to this robot standing than allowed is one the other's own
            # invariant refuses: against it, the start need only come no nearer than standing
            if not _no_nearer_than_braking(
                    _closest_approaches(track, other, speeds, headings, dt, step, -math.inf),
                    _closest_approaches(braking, other, speeds, headings, dt, step, -math.inf),
                    near):
                return False
    return True


def _fan(theta: float, half: float, spread: float) -> list[tuple[float, float]]:
    """Unit vectors of ``theta``, ``theta +- half`` and, with a ``spread``, ``theta +- (half +
    spread)``: the sampled headings, widened and never fewer."""
    offsets = sorted({-half - spread, -half, 0.0, half, half + spread})
    return [(math.cos(theta + w), math.sin(theta + w)) for w in offsets]


def _nearest_allowed(dx: float, dy: float, reach: float) -> float | None:
    """The squared distance that a pair ``(dx, dy)`` apart must not come nearer than: ``reach``
    (the radii and the hard margin), or where they are now if they are within the margin of
    each other already (robots stop on the margin's edge, to the length tolerance; the rule of
    :func:`mpc_smg.model.geometry.ray_free_distance`'s ``leave_within``); ``None``, touching
    deeper than the margin."""
    d2 = dx ** 2 + dy ** 2
    if d2 >= reach * reach:
        return reach * reach
    return d2 if math.sqrt(d2) >= reach - HARD_MARGIN else None


def _starts_past(x: float, y: float, headings: list[tuple[float, float]], px: float,
                 py: float, reach: float, line: float) -> list[tuple[float, float]]:
    """The headings along which a robot at rest at ``(x, y)`` may start, to a braking line of
    ``line``, by its own clause 2 against a robot standing at ``(px, py)`` (``reach``: the two
    radii and the hard margin): the starts it can make while that robot is still at rest."""
    stand = [(px, py, px, py, 0.0)]
    return [h for h in headings
            if line <= ray_free_distance((x, y), h, reach, _NO_WALLS, stand, HARD_MARGIN)
            + LENGTH_TOL]


def _braking_track(px: float, py: float, c: float, s: float, v: float, c_next: float,
                   s_next: float, v_next: float, dt: float, step: float) -> _Track:
    """This robot's path in :func:`braking_paths_clear`, step by step until it has stopped:
    ``(x, y, v cos, v sin, stopped)`` at the start of each step (step 0 at speed ``v`` along
    ``(c, s)``, then ``v_next`` along ``(c_next, s_next)``, falling by ``step`` a step). The
    same for every row and sample, so it is made once; a stopped robot stays where it is."""
    out = [(px, py, v * c, v * s, False)]
    x, y = px + v * c * dt, py + v * s * dt
    speed = v_next
    while True:
        vc, vs = speed * c_next, speed * s_next
        out.append((x, y, vc, vs, speed <= 0.0))
        if speed <= 0.0:
            return out
        x, y = x + vc * dt, y + vs * dt
        speed = max(speed - step, 0.0)


def _paths_meet(track: _Track, other: tuple[float, float, float, float, float],
                speeds: list[float], turns: list[tuple[float, float]], reach2: float, dt: float,
                step: float) -> bool:
    """Whether the other robot ``other = (x, y, v, cos, sin)``, taking any next speed of
    ``speeds`` and heading of ``turns`` this step and braking from the next, comes closer than
    ``sqrt(reach2)`` to this robot on its ``track`` (:func:`_braking_track`) in some step."""
    return min(_closest_approaches(track, other, speeds, turns, dt, step, reach2)) < reach2


def _no_nearer_than_braking(on_track: list[float], on_braking: list[float],
                            reach2: float | None) -> bool:
    """Whether every sample of the other robot comes no nearer to this robot on its track than
    ``sqrt(reach2)`` or than it comes to this robot braking, whichever is nearer (``reach2``
    ``None``: than braking); the squared closest approaches per sample of
    :func:`_closest_approaches` on the two tracks."""
    bound = math.inf if reach2 is None else reach2
    return all(d2 >= min(bound, b2) for d2, b2 in zip(on_track, on_braking, strict=True))


def _closest_approaches(track: _Track, other: tuple[float, float, float, float, float],
                        speeds: list[float], turns: list[tuple[float, float]], dt: float,
                        step: float, floor: float) -> list[float]:
    """Per sample of the other robot ``other = (x, y, v, cos, sin)`` (a next speed of
    ``speeds`` and a heading of ``turns`` this step, braking from the next), the squared
    closest approach to this robot on ``track`` over all steps (each step's exact: both on
    straight lines at constant speeds), until both have stopped; cut short, with the last
    sample's approach so far, as soon as one falls below ``floor``. The first step is every
    sample's (the other's control does not move it yet): it is computed once."""
    x, y, v, c, s = other
    track = track + [track[-1]] * (int(max(speeds) / step) + 3)  # a stopped robot stays put
    x1, y1 = x + v * c * dt, y + v * s * dt
    out: list[float] = []
    first = math.inf
    for vj_next in speeds:
        for jc_next, js_next in turns:
            start = 0 if not out else 1
            jx, jy, jc, js, jv = ((x, y, c, s, v) if start == 0
                                  else (x1, y1, jc_next, js_next, vj_next))
            closest = first
            for k in itertools.count(start):  # ends: both speeds fall by ``step`` a step
                ex, ey, evc, evs, ego_stopped = track[k]
                jvc, jvs = jv * jc, jv * js
                dx, dy = jx - ex, jy - ey
                wx, wy = jvc - evc, jvs - evs
                w2 = wx * wx + wy * wy
                if w2 > 0.0:  # t = min(max(t*, 0), dt), without the calls
                    t = -(dx * wx + dy * wy) / w2
                    t = 0.0 if t < 0.0 else (dt if dt < t else t)
                else:
                    t = 0.0
                d2 = (dx + wx * t) ** 2 + (dy + wy * t) ** 2
                if k == 0:
                    first = d2
                closest = d2 if d2 < closest else closest
                if closest < floor:
                    out.append(closest)
                    return out
                if k > 0 and ego_stopped and jv <= 0.0:
                    break
                jx, jy = jx + jvc * dt, jy + jvs * dt
                if k == 0:
                    jc, js, jv = jc_next, js_next, vj_next
                else:
                    jv -= step
                    if jv < 0.0:
                        jv = 0.0
            out.append(closest)
    return out


@dataclass(frozen=True)
class BrakingInvariant:
    """The invariant for one robot on one map (see the module docstring); made once per episode."""

    radius: float
    """The robot's radius, m (the hard margin is added here)."""
    caps: Capsules
    dt: float
    limits: Limits
    stopped_speed: float
    """m/s; robots at or below it count as stopped (clause 2)."""
    follow_cos: float
    """Cosine of the largest heading difference of a leader (clause 3)."""
    spread: Spread = EXACT
    """How far the others' true speeds and headings may lie from what this robot sees
    (:func:`mpc_smg.control.safety.sensing.observation_spread`; zero for exact sensing)."""

    @classmethod
    def from_spec(cls, radius: float, caps: Capsules, dt: float, limits: Limits,
                  spec: SafetySpec, spread: Spread = EXACT) -> BrakingInvariant:
        """The invariant of a robot of ``radius`` on the (merged) map ``caps``, under ``spec``."""
        return cls(radius, caps, dt, limits, spec.stopped_speed, spec.follow_cos, spread)

    @property
    def reach(self) -> float:
        return self.radius + HARD_MARGIN

    def free_distance(self, state: np.ndarray | Sequence[float], others: np.ndarray,
                      steps: int) -> float:
        """:func:`free_distance_ahead` for this robot, which may still move for ``steps``
        steps."""
        return free_distance_ahead(state, self.reach, self.caps, others, self.stopped_speed,
                                   self.follow_cos, self.dt, self.limits, steps, self.spread)

    def bounds(self, state: np.ndarray, others: np.ndarray, free: float = math.inf
               ) -> tuple[np.ndarray, np.ndarray]:
        """The box face: :func:`control_bounds` within the free distance (and within ``free``,
        a further cap of the caller's). The leaders' paths are taken over the steps the robot
        moves from its fastest next speed, so the box is within what :meth:`holds_after`
        accepts (which takes them over the steps of the next speed it checks)."""
        v, lim = max(float(state[3]), 0.0), self.limits
        top = min(v + lim.a_max * self.dt, lim.v_max)
        free = min(free, self.free_distance(state, others, self.moving_steps(top)))
        return control_bounds(v, self.dt, lim, free)

    def moving_steps(self, v_next: float) -> int:
        """The steps, from now, in which the robot still moves if its next speed is ``v_next``
        and it brakes from then on: this one and :func:`braking_steps` of ``v_next``."""
        return 1 + braking_steps(v_next, self.dt, self.limits.a_max)

    def planned_leader_paths(self, state: np.ndarray, others: np.ndarray, horizon: int
                             ) -> np.ndarray:
        r"""Clause 3 for the experts' NLP, which keeps the braking line of every planned state
        clear of the leaders' paths as it keeps it clear of the walls: per plan stage
        ``k = 0..horizon-1`` (its rows constrain the state ``x_{k+1}``, ``k + 1`` steps ahead)
        and row of ``others``, the capsule ``(sx, sy, ex, ey, r)`` of that robot's path and 1,
        or zeros where it is not a leader. ``(horizon, len(others), 6)``.

        *Derivation.* The check face, applied when the robot is at ``x_k`` and moves to
        ``x_{k+1}``, takes the leader as observed then, with the steps
        :meth:`moving_steps` ``(v_{k+1})``. *Assuming* the leader keeps its heading, its limits
        and does not reverse (clause 3's own assumption), from now to then its nearest
        stopping point only moves forward (so the current near end is kept: the segment only
        grows backward), and its position and speed are at most those of full throttle from
        now, so the far end it then has lies no farther than :func:`leader_path` with ``k``
        more steps: ``k + moving_steps(v_{k+1})``. The plan's speed ``v_{k+1}`` is a decision;
        it is at most ``min(v + (k+1) a_max dt, v_max)``, whose moving steps are taken. At
        stage 0 this is the box face's segment (:meth:`bounds`): the check face's at the
        fastest next speed, and a segment containing it at any other (the same near end, a
        far end no nearer). A robot counts as a leader where the check face may count it at
        the next state: from the next position (fixed by this state), for some heading within
        one step's turn ``omega_max dt`` of this one (each of :func:`is_leader`'s two
        conditions widened by the turn on its own: a superset); the plan keeps that set at
        every stage. So the first stage is at least as strict as the check face, equal at the
        fastest next speed and the leaders it counts, and the previous plan shifted by one step
        meets every stage but the last against the same leaders (stage ``k`` now lies within
        stage ``k + 1`` before).
        """
        dt, lim = self.dt, self.limits
        px, py, theta, v = np.asarray(state, dtype=float)[:4].tolist()
        v = max(v, 0.0)
        c, s = math.cos(theta), math.sin(theta)
        ax, ay = px + v * c * dt, py + v * s * dt
        turn = lim.omega_max * dt
        wide_cos = math.cos(min(math.acos(self.follow_cos) + turn, math.pi))
        steps = [k + self.moving_steps(min(v + (k + 1) * lim.a_max * dt, lim.v_max))
                 for k in range(horizon)]
        rows = np.asarray(others, dtype=float).reshape(-1, 5).tolist()
        out = np.zeros((horizon, len(rows), 6))
        for j, (x, y, th, v_j, r) in enumerate(rows):
            dx, dy = x - ax, y - ay
            if v_j > self.stopped_speed + SPEED_TOL and is_leader(
                    dx, dy, c, s, th, wide_cos, math.hypot(dx, dy) * math.sin(turn)):
                for k, n in enumerate(steps):
                    out[k, j] = (*leader_capsule(x, y, th, v_j, r, n, dt, lim, self.spread),
                                 1.0)
        return out

    def holds_after(self, state: np.ndarray, u: np.ndarray, others: np.ndarray,
                    roles: Mapping[int, bool] = MappingProxyType({})) -> bool:
        """The check face: whether the state that ``u`` leads to is brake-safe. ``roles``: row
        of ``others`` -> whether this robot goes first before it (liveness roles), for clause 4
        (:func:`braking_paths_clear`)."""
        dt, a_max = self.dt, self.limits.a_max
        px, py, theta, v = np.asarray(state, dtype=float).tolist()
        u0, u1 = np.asarray(u, dtype=float).tolist()
        v_next = min(max(v + u1 * dt, 0.0), self.limits.v_max)
        after = (px + v * math.cos(theta) * dt, py + v * math.sin(theta) * dt,
                 theta + u0 * dt, v_next)
        return (braking_distance(v_next, dt, a_max)
                <= self.free_distance(after, others, self.moving_steps(v_next)) + LENGTH_TOL
                and braking_paths_clear(state, u, self.reach, others, dt, self.limits,
                                        self.stopped_speed, roles, self.spread))


def brake_safe_start(scenario: Scenario, spec: SafetySpec | None = None) -> bool:
    """Whether every robot starts brake-safe against the walls, the stopped robots and its
    leaders (clauses 1-3): the invariant's premise. From a start that is not (a robot at full
    speed 0.3 m behind a stopped one, as random perturbations can draw), no controller can
    avoid the contact, so such a start tests no controller's safety."""
    spec = spec if spec is not None else SafetySpec()
    states = scenario.initial_states()
    rows = np.column_stack([states, scenario.radii()])
    caps = scenario.capsules()
    for i in range(scenario.n_agents):
        invariant = BrakingInvariant.from_spec(float(rows[i, 4]), caps, scenario.dt,
                                               scenario.limits, spec)
        v, a_max = float(states[i, 3]), scenario.limits.a_max
        if braking_distance(v, scenario.dt, a_max) > LENGTH_TOL + invariant.free_distance(
                states[i], np.delete(rows, i, 0), braking_steps(v, scenario.dt, a_max)):
            return False
    return True
