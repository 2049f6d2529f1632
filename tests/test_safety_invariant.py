"""The braking invariant of :mod:`mpc_smg.control.safety.invariant`, clause by clause as its
docstring states it: the free distance along the heading (exact ray cast against grown capsules,
stopped robots, leaders' stopping points), the largest next speed that still stops in time (the box
face), the braking paths against crossing robots, the check face, and the distilled goal cap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distill.features import free_distance_to_goal
from mpc_smg.control.safety import (
    BrakingInvariant,
    SafetySpec,
    Spread,
    braking_paths_clear,
    control_bounds,
    is_leader,
    leader_capsule,
    leader_path,
    observation_spread,
    sensing_margin,
    with_margin,
)
from mpc_smg.control.safety import free_distance_ahead as _free_distance_ahead
from mpc_smg.control.safety.sensing import EXACT
from mpc_smg.control.safety.tolerances import HARD_MARGIN
from mpc_smg.model.dynamics import (
    braking_control,
    braking_distance,
    braking_distance_min,
    braking_speed_cap,
    clip_control,
    euler_step,
)
from mpc_smg.model.geometry import Capsules, point_distances, ray_free_distance
from mpc_smg.scenario import Limits

LIMITS = Limits(v_max=0.3, a_max=0.1, omega_max=0.5)
STOPPED, FOLLOW_COS = 0.05, 0.5


def free_distance_ahead(state: np.ndarray, radius: float, caps: Capsules,
                        others: np.ndarray, steps: int = 1) -> float:
    return _free_distance_ahead(state, radius, caps, others, STOPPED, FOLLOW_COS, 0.2, LIMITS,
                                steps)


def _marched(origin: np.ndarray, heading: np.ndarray, radius: float, caps: Capsules,
             step: float, leave_within: float = 0.0) -> float:
    """The first sample ``t`` (spacing ``step``) at which the disc touches a capsule; one it
    touches at the start, by at most ``leave_within``, is no obstacle if the heading leaves it
    (its distance does not shrink), and 0 if it enters it or touches it deeper."""
    start = point_distances(origin, caps)
    touched = start <= radius
    entering = point_distances(origin + 1e-7 * heading, caps) < start
    if np.any(touched & (entering | (start < radius - leave_within))):
        return 0.0
    t = np.arange(0.0, 6.0, step)
    hit = np.flatnonzero(np.min(point_distances(origin + t[:, None] * heading, caps)[:, ~touched],
                                axis=1, initial=math.inf) <= radius)
    return float(t[hit[0]]) if len(hit) else math.inf


def test_ray_free_distance_matches_a_fine_march() -> None:
    rng = np.random.default_rng(0)
    step, hits, left = 5e-4, 0, 0
    for _ in range(300):
        n = int(rng.integers(1, 5))
        start = rng.uniform(-2.0, 2.0, (n, 2))
        end = np.where(rng.random((n, 1)) < 0.3, start, start + rng.uniform(-1.0, 1.0, (n, 2)))
        radii = rng.uniform(0.0, 0.2, n)
        caps = Capsules(start, end, radii)
        origin, angle = rng.uniform(-2.0, 2.0, 2), rng.uniform(-np.pi, np.pi)
        if _ % 2:  # touching the first capsule's start disc, up to 8 cm deep
            out = rng.uniform(-np.pi, np.pi)
            origin = start[0] + (radii[0] + 0.1 - rng.uniform(0.0, 0.08)) * np.array(
                [math.cos(out), math.sin(out)])
        heading = np.array([math.cos(angle), math.sin(angle)])
        leave_within = (0.0, 0.05, math.inf)[_ // 2 % 3]
        exact = ray_free_distance(origin, heading, 0.1, caps, None, leave_within)
        marched = _marched(origin, heading, 0.1, caps, step, leave_within)
        left += bool(leave_within and exact > 0.0
                     and np.any(point_distances(origin, caps) <= 0.1))
        if math.isinf(marched):
            assert exact >= 6.0 - step
            continue
        hits += 1
        assert marched - step <= exact <= marched + 1e-12
    assert hits > 50
    assert left > 5, "rays that leave a capsule they touch"


def test_ray_free_distance_edge_cases() -> None:
    wall = Capsules(np.array([[1.0, -1.0]]), np.array([[1.0, 1.0]]), np.array([0.0]))
    ahead = np.array([1.0, 0.0])
    assert ray_free_distance(np.zeros(2), ahead, 0.1, wall) == pytest.approx(0.9)
    assert ray_free_distance(np.zeros(2), -ahead, 0.1, wall) == math.inf
    assert ray_free_distance(np.array([0.95, 0.0]), ahead, 0.1, wall) == 0.0  # touching now
    assert ray_free_distance(np.zeros(2), ahead, 0.1, Capsules.empty()) == math.inf
    # parallel to the wall, passing its end disc
    assert ray_free_distance(np.array([0.95, -2.0]), np.array([0.0, 1.0]), 0.1,
                             wall) == pytest.approx(1.0 - math.sqrt(0.1**2 - 0.05**2))


@pytest.mark.parametrize("v", [0.0, 0.05, 0.17, 0.3])
def test_braking_from_the_capped_speed_stops_within_the_free_distance(v: float) -> None:
    dt, a_max = 0.2, 0.1
    for free in (0.0, 0.02, 0.1, 0.35, 0.7, 2.0):
        cap = braking_speed_cap(free, v, dt, a_max)
        assert cap >= 0.0
        x = euler_step(np.array([0.0, 0.0, 0.0, v]), np.array([0.0, (cap - v) / dt]), dt)
        while x[3] > 0.0:  # brake along the heading, as the last resort does
            x = euler_step(x, braking_control(x[3], dt, a_max), dt)
        if cap > 0.0:
            assert x[0] <= free + 1e-12
            # the cap is the largest such speed of the bound it solves
            bound = v * dt + cap**2 / (2 * a_max) + cap * dt
            assert bound == pytest.approx(free)
    assert braking_speed_cap(math.inf, v, dt, a_max) == math.inf


def test_control_bounds_with_a_free_distance() -> None:
    lb, ub = control_bounds(0.3, 0.2, LIMITS)
    assert ub[1] == pytest.approx(0.0)  # at v_max
    lb, ub = control_bounds(0.2, 0.2, LIMITS)
    assert ub[1] == pytest.approx(0.1)
    _, ub_far = control_bounds(0.2, 0.2, LIMITS, free_distance=5.0)
    assert ub_far[1] == pytest.approx(0.1)
    _, ub_near = control_bounds(0.2, 0.2, LIMITS, free_distance=0.25)
    assert lb[1] < ub_near[1] < 0.0
    lb_wall, ub_wall = control_bounds(0.2, 0.2, LIMITS, free_distance=0.01)
    assert ub_wall[1] == lb_wall[1] == pytest.approx(-0.1)  # only full braking is left


def test_free_distance_ahead_counts_walls_and_stopped_robots_but_not_oncoming_ones() -> None:
    wall = Capsules(np.array([[2.0, -1.0]]), np.array([[2.0, 1.0]]), np.array([0.0]))
    state = np.array([0.0, 0.0, 0.0, 0.2])
    assert free_distance_ahead(state, 0.1, wall, np.zeros((0, 5))) == pytest.approx(1.9)
    parked = np.array([[1.0, 0.0, 0.0, 0.0, 0.1]])
    oncoming = np.array([[1.0, 0.0, math.pi, 0.2, 0.1]])
    assert free_distance_ahead(state, 0.1, wall, parked) == pytest.approx(0.8)
    assert free_distance_ahead(state, 0.1, wall, oncoming) == pytest.approx(1.9)


def test_free_distance_to_goal_cases() -> None:
    goal = np.array([1.0, 0.0])
    at = lambda x, y, th: np.array([x, y, th, 0.2])  # noqa: E731
    assert free_distance_to_goal(at(0.0, 0.0, 0.0), goal, 0.1) == pytest.approx(1.0)
    assert free_distance_to_goal(at(0.0, 0.05, 0.0), goal, 0.1) == pytest.approx(1.0)
    assert free_distance_to_goal(at(0.0, 0.2, 0.0), goal, 0.1) == math.inf  # passes it wide
    assert free_distance_to_goal(at(1.05, 0.0, 0.0), goal, 0.1) == 0.0  # just past: stop
    assert free_distance_to_goal(at(1.5, 0.0, 0.0), goal, 0.1) == math.inf  # long past
    assert free_distance_to_goal(at(0.0, 0.0, math.pi), goal, 0.1) == math.inf  # facing away
    assert free_distance_to_goal(at(1.0, -1.0, math.pi / 2), goal, 0.1) == pytest.approx(1.0)


@pytest.mark.parametrize("lateral", [0.0, 0.04, -0.09])
def test_the_goal_cap_stops_a_full_throttle_robot_abreast_of_its_goal(lateral: float) -> None:
    """Driving at the top of the capped box from full speed, the robot stops before it passes
    its goal, and within the lateral offset of it."""
    dt, goal = 0.2, np.array([0.6, lateral])
    x = np.array([0.0, 0.0, 0.0, LIMITS.v_max])
    for _ in range(100):
        _, ub = control_bounds(x[3], dt, LIMITS, free_distance_to_goal(x, goal, 0.1))
        x = euler_step(x, np.array([0.0, ub[1]]), dt)
        x[3] = max(x[3], 0.0)
        assert x[0] <= goal[0] + 1e-9
    assert x[3] == pytest.approx(0.0, abs=1e-12)
    assert np.hypot(*(x[:2] - goal)) <= abs(lateral) + 0.05


@pytest.mark.parametrize("steps", [0, 1, 4, 20])
def test_free_distance_ahead_counts_a_leader_along_its_path(steps: int) -> None:
    """Clause 3: a leader is the capsule from its nearest stopping point to the farthest point
    at which it can be at rest if it drives on at full throttle for ``steps`` steps."""
    empty = Capsules.empty()
    state = np.array([0.0, 0.0, 0.0, 0.3])
    dt, a_max, r = 0.2, 0.1, 0.1
    leader = np.array([[1.0, 0.0, 0.2, 0.2, r]])  # ahead, 11 degrees off our heading
    near = 0.2**2 / (2 * a_max) + 0.5 * 0.2 * dt
    speeds = [min(0.2 + k * a_max * dt, LIMITS.v_max) for k in range(steps + 1)]
    far = sum(speeds[:steps]) * dt + speeds[-1] ** 2 / (2 * a_max) + speeds[-1] * dt
    heading = np.array([math.cos(0.2), math.sin(0.2)])
    path = np.array([[*(leader[0, :2] + near * heading), *(leader[0, :2] + far * heading), r]])
    expected = ray_free_distance(state[:2], np.array([1.0, 0.0]), r, empty, path)
    assert free_distance_ahead(state, r, empty, leader, steps) == pytest.approx(expected,
                                                                                abs=1e-12)
    for other in ([-1.0, 0.0, 0.0, 0.2, r],      # behind us
                  [1.0, 0.0, math.pi, 0.2, r],   # oncoming
                  [1.0, 0.0, math.pi / 2, 0.2, r]):  # crossing
        assert free_distance_ahead(state, r, empty, np.array([other]), steps) == math.inf


@pytest.mark.parametrize("brake_at", [0, 3, 8])
def test_a_follower_at_the_top_of_its_box_never_hits_its_leader(brake_at: int) -> None:
    """Both at full speed 0.3 m apart; the leader brakes fully from step ``brake_at``, the
    follower always drives at the largest acceleration its capped box allows."""
    dt, r = 0.2, 0.1
    leader = np.array([0.5, 0.0, 0.0, LIMITS.v_max])
    follower = np.array([0.0, 0.0, 0.0, LIMITS.v_max])
    inv = BrakingInvariant(r, Capsules.empty(), dt, LIMITS, STOPPED, FOLLOW_COS)
    for k in range(60):
        _, ub = inv.bounds(follower, np.array([[*leader, r]]))
        a_lead = -LIMITS.a_max if k >= brake_at else 0.0
        leader = euler_step(leader, np.array([0.0, a_lead]), dt)
        follower = euler_step(follower, np.array([0.0, ub[1]]), dt)
        leader[3], follower[3] = max(leader[3], 0.0), max(follower[3], 0.0)
        assert leader[0] - follower[0] >= 2 * r - 1e-9
    assert follower[3] == pytest.approx(0.0, abs=1e-12)


def _robot(x: float, y: float, theta: float, v: float, r: float = 0.1) -> list[float]:
    return [x, y, theta, v, r]


def _random_control(rng: np.random.Generator) -> np.ndarray:
    """A turn rate and an acceleration drawn uniformly from the box of :data:`LIMITS`."""
    return np.array([rng.uniform(-LIMITS.omega_max, LIMITS.omega_max),
                     rng.uniform(-LIMITS.a_max, LIMITS.a_max)])


def test_braking_paths_clear_cases() -> None:
    lim, dt, r = LIMITS, 0.2, 0.1
    ego = np.array([-1.0, 0.0, 0.0, 0.3])
    coast = np.array([0.0, 0.0])
    crossing_far = np.array([_robot(0.0, -1.5, math.pi / 2, 0.1)])
    crossing_near = np.array([_robot(0.0, -0.6, math.pi / 2, 0.3)])
    assert braking_paths_clear(ego, coast, r, crossing_far, dt, lim, STOPPED)
    near = np.array([-0.6, 0.0, 0.0, 0.3])  # both would stop ~0.09 m short of the crossing
    assert not braking_paths_clear(near, coast, r, crossing_near, dt, lim, STOPPED)
    # both stop far apart
    assert braking_paths_clear(ego, coast, r, crossing_near, dt, lim, STOPPED)
    behind = np.array([_robot(-1.3, 0.0, 0.0, 0.3)])
    # a follower is checked by its braking only, which this robot drives away from
    assert braking_paths_clear(ego, coast, r, behind, dt, lim, STOPPED)
    # a robot ahead that would speed across the braking line of one behind it may brake only
    cutting_in = np.array([0.0, 0.25, -0.6, 0.1])
    follower = np.array([_robot(-0.35, 0.0, 0.0, 0.3)])
    assert (follower[0, :2] - cutting_in[:2]) @ [math.cos(-0.6), math.sin(-0.6)] < 0.0
    assert not braking_paths_clear(cutting_in, np.array([0.0, lim.a_max]), r, follower, dt,
                                   lim, STOPPED)
    assert braking_paths_clear(cutting_in, np.array([0.0, -lim.a_max]), r, follower, dt, lim,
                               STOPPED)
    slow = np.array([_robot(-0.5, 0.0, 0.0, 0.06)])  # 0.3 m ahead; braking takes 0.51 m
    assert not braking_paths_clear(ego, coast, r, slow, dt, lim, STOPPED)
    assert braking_paths_clear(np.array([-1.0, 0.0, 0.0, 0.0]), coast, r, slow, dt, lim,
                               STOPPED)
    parked = np.array([_robot(-0.5, 0.0, 0.0, 0.0)])  # clause 2's, not this one's
    assert braking_paths_clear(ego, coast, r, parked, dt, lim, STOPPED)


def test_robots_that_keep_their_braking_paths_clear_never_collide() -> None:
    """Two robots crossing at right angles, each at full throttle whenever its braking paths
    stay clear and braking otherwise, from random starts that are safe to brake from: no
    contact, whatever the speeds (the induction of :func:`braking_paths_clear`)."""
    rng = np.random.default_rng(3)
    dt, r, tried = 0.2, 0.1, 0
    accelerate, brake = np.array([0.0, LIMITS.a_max]), np.array([0.0, -LIMITS.a_max])
    while tried < 150:
        x = np.array([[-rng.uniform(0.3, 1.5), rng.normal(0.0, 0.05), 0.0,
                       rng.uniform(0.0, LIMITS.v_max)],
                      [rng.normal(0.0, 0.05), -rng.uniform(0.3, 1.5), math.pi / 2,
                       rng.uniform(0.0, LIMITS.v_max)]])
        rows = [np.array([[*x[1 - i], r]]) for i in range(2)]
        if not all(braking_paths_clear(x[i], brake, r, rows[i], dt, LIMITS, -1.0)
                   for i in range(2)):
            continue  # already too late to brake
        tried += 1
        for _ in range(40):
            u = [accelerate if braking_paths_clear(x[i], accelerate, r,
                                                   np.array([[*x[1 - i], r]]), dt, LIMITS, -1.0)
                 else brake for i in range(2)]
            x = euler_step(x, np.array(u), dt)
            x[:, 3] = np.clip(x[:, 3], 0.0, LIMITS.v_max)
            assert np.linalg.norm(x[0, :2] - x[1, :2]) >= 2 * r


def test_the_check_face_agrees_with_the_box_face_when_the_heading_is_held() -> None:
    """Clause 1-3: a control at the top of the invariant's box with no turn leads to a state the
    check face accepts; one just above the cap (if the box is not at full braking) does not."""
    rng = np.random.default_rng(11)
    caps = Capsules(np.array([[1.0, -1.0], [-1.0, 1.2]]), np.array([[1.0, 1.0], [1.0, 1.2]]),
                    np.array([0.0, 0.1]))
    inv = BrakingInvariant(0.1, caps, 0.2, LIMITS, STOPPED, FOLLOW_COS)
    checked = 0
    for _ in range(400):
        state = np.array([*rng.uniform(-0.8, 0.6, 2), rng.uniform(-np.pi, np.pi),
                          rng.uniform(0.0, LIMITS.v_max)])
        parked = np.array([[*rng.uniform(-1.0, 1.0, 2), 0.0, 0.0, 0.1]])
        lb, ub = inv.bounds(state, parked)
        if inv.free_distance(state, parked, 1) <= state[3] * 0.2 + 1e-9 or ub[1] <= lb[1]:
            continue  # braking is all that is left (or too late): nothing to compare
        checked += 1
        assert inv.holds_after(state, np.array([0.0, ub[1]]), parked)
        if ub[1] < LIMITS.a_max - 1e-6 and state[3] + ub[1] * 0.2 < LIMITS.v_max - 1e-6:
            assert not inv.holds_after(state, np.array([0.0, ub[1] + 1e-4]), parked)
    assert checked > 100


def test_braking_keeps_a_brake_safe_state_brake_safe() -> None:
    """The guarantee: from a state the check face accepts, braking leads to states it accepts
    again, and the robot never touches a wall or a parked robot on the way."""
    rng = np.random.default_rng(12)
    wall = Capsules(np.array([[1.0, -1.0]]), np.array([[1.0, 1.0]]), np.array([0.0]))
    inv = BrakingInvariant(0.1, wall, 0.2, LIMITS, STOPPED, FOLLOW_COS)
    parked = np.array([[0.4, 0.3, 0.0, 0.0, 0.1]])
    tried = 0
    while tried < 200:
        x = np.array([rng.uniform(-1.0, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(-1.5, 1.5),
                      rng.uniform(0.0, LIMITS.v_max)])
        u = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1)])
        if not inv.holds_after(x, u, parked):
            continue
        tried += 1
        x = euler_step(x, u, 0.2)
        x[3] = min(max(x[3], 0.0), LIMITS.v_max)
        for _ in range(20):
            brake = braking_control(float(x[3]), 0.2, LIMITS.a_max)
            assert inv.holds_after(x, brake, parked)
            x = euler_step(x, brake, 0.2)
            assert point_distances(x[:2], wall)[0] >= 0.1
            assert np.hypot(*(x[:2] - parked[0, :2])) >= 0.2
        assert abs(x[3]) < 1e-12  # stopped


def test_a_pair_with_roles_is_checked_by_both_wherever_they_are() -> None:
    """A leader coming from behind its yielder's heading normal: by the "ahead" rule alone the
    yielder would not check it (and the leader would leave the pair to the yielder); with roles
    the yielder checks all nine samples of the leader and the leader checks the yielder's
    braking, and here both see the coming contact."""
    lim, dt, r = LIMITS, 0.2, 0.1
    yielder = np.array([0.0, -0.3, math.radians(30.0), 0.2])
    leader = np.array([-0.4, 0.0, 0.0, 0.3])
    coast = np.array([0.0, 0.0])
    assert (leader[:2] - yielder[:2]) @ [math.cos(yielder[2]), math.sin(yielder[2])] < 0.0
    as_row = {name: np.array([[*x, r]]) for name, x in (("y", yielder), ("l", leader))}
    assert braking_paths_clear(yielder, coast, r, as_row["l"], dt, lim, STOPPED)  # no roles
    assert not braking_paths_clear(yielder, coast, r, as_row["l"], dt, lim, STOPPED, {0: False})
    assert not braking_paths_clear(leader, coast, r, as_row["y"], dt, lim, STOPPED, {0: True})


def test_a_leader_samples_only_its_yielders_braking() -> None:
    """Against a yielder the leader assumes the yielder's fallback (braking), not its full
    throttle: a crossing the nine samples reject is accepted for the leader."""
    lim, dt, r = LIMITS, 0.2, 0.1
    leader = np.array([-0.55, 0.0, 0.0, 0.3])
    yielder_row = np.array([_robot(0.0, -0.46, math.pi / 2, 0.2)])
    coast = np.array([0.0, 0.0])
    assert not braking_paths_clear(leader, coast, r, yielder_row, dt, lim, STOPPED)
    assert not braking_paths_clear(leader, coast, r, yielder_row, dt, lim, STOPPED, {0: False})
    assert braking_paths_clear(leader, coast, r, yielder_row, dt, lim, STOPPED, {0: True})


def test_a_pair_that_keeps_its_roles_never_collides_whatever_the_leader_does() -> None:
    """The four-case argument of the invariant's docstring: a reckless leader (random turns and
    throttle, braking whenever its pick fails the check face) and a yielder that does the same
    under its own roles never touch, from random crossings that are safe to brake from, the
    leader starting behind the yielder's normal in some of them, and robots that stop and
    start again in most."""
    rng = np.random.default_rng(5)
    dt, r, tried, from_behind = 0.2, 0.1, 0, 0
    inv = BrakingInvariant.from_spec(r, Capsules.empty(), dt, LIMITS, SafetySpec())
    roles = ({0: True}, {0: False})  # robot 0 leads, robot 1 yields
    while tried < 300:
        x = np.array([[-rng.uniform(0.2, 1.2), rng.normal(0.0, 0.1), rng.normal(0.0, 0.3),
                       rng.uniform(0.0, LIMITS.v_max)],
                      [rng.normal(0.0, 0.2), -rng.uniform(0.2, 1.2),
                       math.pi / 2 + rng.normal(0.0, 0.5), rng.uniform(0.0, LIMITS.v_max)]])
        others = [np.array([[*x[1 - i], r]]) for i in range(2)]
        if not all(inv.holds_after(x[i], braking_control(float(x[i, 3]), dt, LIMITS.a_max),
                                   others[i], roles[i]) for i in range(2)):
            continue  # already too late to brake
        tried += 1
        h1 = np.array([math.cos(x[1, 2]), math.sin(x[1, 2])])
        from_behind += bool((x[0, :2] - x[1, :2]) @ h1 < 0.0)
        for _ in range(40):
            u = []
            for i in range(2):
                pick = _random_control(rng)
                ok = inv.holds_after(x[i], pick, np.array([[*x[1 - i], r]]), roles[i])
                u.append(pick if ok else braking_control(float(x[i, 3]), dt, LIMITS.a_max))
            x = euler_step(x, np.array(u), dt)
            x[:, 3] = np.clip(x[:, 3], 0.0, LIMITS.v_max)
            assert np.linalg.norm(x[0, :2] - x[1, :2]) >= 2 * r
    assert from_behind > 10


def test_a_leader_that_turns_across_its_follower_never_touches_it() -> None:
    """Clause 4 against a robot behind: a leader that brakes and turns at the full rate
    towards the line of a fast follower behind it, whenever its check face lets it (braking
    otherwise), never touches the follower, which drives on at full throttle whenever its own
    check face lets it; no liveness roles. Without the robot ahead checking the braking of
    the one behind, 16 of these 300 draws touched (up to -9.4 cm): the follower relied on
    clause 3, a leader that keeps its heading, and no one answered for the turn (LiveNet of a
    DAgger round, ``doorway3`` #800, ``tests/test_leader_turn_replay.py``)."""
    rng = np.random.default_rng(0)
    dt, r, tried = 0.2, 0.1, 0
    inv = BrakingInvariant.from_spec(r, Capsules.empty(), dt, LIMITS, SafetySpec())
    a, w = LIMITS.a_max, LIMITS.omega_max
    while tried < 300:
        side = rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 0.3)
        x = np.array([[0.0, 0.0, 0.0, rng.uniform(0.1, LIMITS.v_max)],
                      [rng.uniform(0.25, 0.9), side, rng.normal(0.0, 0.3),
                       rng.uniform(0.0, LIMITS.v_max)]])
        others = [np.array([[*x[1 - i], r]]) for i in range(2)]
        if np.hypot(*x[1, :2]) < 2 * r + HARD_MARGIN or not all(
                inv.holds_after(x[i], braking_control(float(x[i, 3]), dt, a), others[i])
                for i in range(2)):
            continue  # touching, or already too late to brake
        tried += 1
        for _ in range(50):
            toward = -math.copysign(1.0, x[1, 1] - x[0, 1])  # across the follower's line
            turn = math.remainder(toward * math.pi / 2 - x[1, 2], 2 * math.pi) / dt
            picks = (np.array([rng.uniform(-0.1, 0.1),
                               a if rng.random() < 0.7 else rng.uniform(-a, a)]),
                     np.array([np.clip(turn, -w, w),
                               -a if rng.random() < 0.6 else rng.uniform(-a, a)]))
            u = [pick if inv.holds_after(x[i], pick, np.array([[*x[1 - i], r]]))
                 else braking_control(float(x[i, 3]), dt, a) for i, pick in enumerate(picks)]
            x = euler_step(x, np.array(u), dt)
            x[:, 3] = np.clip(x[:, 3], 0.0, LIMITS.v_max)
            assert np.linalg.norm(x[0, :2] - x[1, :2]) >= 2 * r


def test_a_robot_ahead_is_held_to_no_nearer_than_braking_beyond_the_premise() -> None:
    """A follower that would meet this robot even if both braked (beyond the four cases'
    premise; under an observation spread a follower may be faster than it is seen) binds this
    robot only to come no nearer to it than braking would: it may brake or drive away, but not
    speed or turn into the follower's braking path. Refusing every control there made robots
    ahead brake for followers that were in truth safe: the issue's noise and delay cost
    LiveNet's ``doorway3`` 84 -> 69 of 100 and ``intersection`` 96 -> 88."""
    lim, dt, r = LIMITS, 0.2, 0.1
    ahead, behind = np.array([0.0, 0.0, 0.0, 0.2]), np.array([-0.3, 0.0, 0.0, 0.3])
    gap = []
    p, q, v, w = 0.0, -0.3, 0.2, 0.3
    while v > 0.0 or w > 0.0:  # both braking along the x axis
        step = lim.a_max * dt
        p, q, v, w = p + v * dt, q + w * dt, max(v - step, 0.0), max(w - step, 0.0)
        gap.append(p - q)
    assert min(gap) < 2 * r + HARD_MARGIN  # beyond the premise
    follower = np.array([[*behind, r]])
    for u in ([0.0, -lim.a_max], [0.0, 0.0], [0.0, lim.a_max], [lim.omega_max, -lim.a_max],
              [-lim.omega_max, lim.a_max]):
        assert braking_paths_clear(ahead, np.array(u), r + HARD_MARGIN, follower, dt, lim,
                                   STOPPED), u
    ahead = np.array([0.0, 0.0, 0.0, 0.15])  # a follower crossing behind it, towards its line
    crossing = np.array([[-0.15, -0.3, 0.6, 0.3, r]])
    assert braking_paths_clear(ahead, np.array([0.0, -lim.a_max]), r + HARD_MARGIN, crossing,
                               dt, lim, STOPPED)
    for u in ([0.0, lim.a_max], [-lim.omega_max, -lim.a_max]):
        assert not braking_paths_clear(ahead, np.array(u), r + HARD_MARGIN, crossing, dt, lim,
                                       STOPPED), u


def test_a_robot_at_rest_is_clear_to_stay_and_checks_everyone_to_start() -> None:
    """Staying at rest needs no clause 4 (the others keep clear of a stopped robot); starting
    checks every robot, a stopped one included, with all nine samples and no role relief."""
    lim, dt, r = LIMITS, 0.2, 0.1
    resting = np.array([0.0, 0.0, 0.0, 0.0])
    stay, start = np.array([0.3, 0.0]), np.array([0.0, lim.a_max])
    closing_from_behind = np.array([_robot(-0.25, -0.02, 0.0, 0.3)])
    assert braking_paths_clear(resting, stay, r, closing_from_behind, dt, lim, 0.0)
    # crossing in front, 2 mm clear of this robot where it stands: not of it one start on
    crossing = np.array([_robot(2 * r + HARD_MARGIN + 0.002, -0.3, math.pi / 2, 0.2)])
    reach = r + HARD_MARGIN
    assert braking_paths_clear(resting, stay, reach, crossing, dt, lim, 0.0)
    assert not braking_paths_clear(resting, start, reach, crossing, dt, lim, 0.0)
    assert not braking_paths_clear(resting, start, reach, crossing, dt, lim, 0.0,
                                   {0: True})  # no role relief for a start
    parked_close = np.array([_robot(0.203, 0.0, math.pi, 0.0)])  # may start towards this one
    assert not braking_paths_clear(resting, start, r, parked_close, dt, lim, 0.0)
    assert braking_paths_clear(resting, start, r, np.array([_robot(1.0, 0.0, math.pi, 0.0)]),
                               dt, lim, 0.0)


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.0])
def test_a_start_answers_only_for_what_the_others_may_do_to_it_standing(heading: float
                                                                         ) -> None:
    """A sample of another robot that comes nearer to this robot standing than the pair may is
    one that robot's own invariant refuses while this one stands (clause 2 if it sees it at
    rest; clause 4, against its braking, which at rest is standing, if it sees it moving).
    Against such a sample a start need only come no nearer than standing. Checked in full, a
    robot could not start away from a follower creeping up 2.5 cm behind it at 0.05 m/s (its
    braking stops it 7 mm short; driving on 0.2 s longer, it would not). Under the issue's noise
    a robot at rest is seen moving at half the steps (its speed's noise, clipped at 0), and
    sampled up to 0.07 m/s: a robot stopped just behind another held it where it stood
    (LiveNet's noisy ``intersection4`` x 1,000, seed 0: 925 -> 970 successes with this rule).
    Starting towards an oncoming robot is still refused (nearer than standing), and so is any
    start into a sample the other may take (the crossing robot of the test above)."""
    lim, dt, r = LIMITS, 0.2, 0.1
    reach, gap = r + HARD_MARGIN, 0.025
    c, s = math.cos(heading), math.sin(heading)
    resting = np.array([0.0, 0.0, heading, 0.0])
    start, stay = np.array([0.0, lim.a_max]), np.array([0.0, 0.0])
    back = 2 * r + HARD_MARGIN + gap
    follower = np.array([_robot(-back * c, -back * s, heading, 0.05)])
    oncoming = np.array([_robot(back * c, back * s, heading + math.pi, 0.05)])
    assert braking_distance(0.05 - lim.a_max * dt, dt, lim.a_max) + 0.05 * dt < gap  # brakes
    assert braking_distance(0.05, dt, lim.a_max) + 0.05 * dt > gap  # driving on, it would not
    assert braking_paths_clear(resting, start, reach, follower, dt, lim, 0.0)
    assert not braking_paths_clear(resting, start, reach, oncoming, dt, lim, 0.0)
    for other in (follower, oncoming):
        assert braking_paths_clear(resting, stay, reach, other, dt, lim, 0.0)


def test_robots_that_stop_and_start_again_never_collide() -> None:
    """Three robots with no roles, each picking random turns and throttle (and full braking at
    half of the steps, so that they come to rest and start again), taking a pick only if the
    check face holds (else braking), from random states that are safe to brake from: no
    contact, with exact observations and with the margin and spread of speed and heading
    noise."""
    rng = np.random.default_rng(11)
    dt, r, sigma = 0.2, 0.1, 0.02
    margin = sensing_margin(0.0, sigma, sigma, 0, dt, LIMITS.v_max, LIMITS.a_max,
                            LIMITS.omega_max)
    spread = observation_spread(sigma, sigma, 0, dt, LIMITS.a_max)
    starts = 0
    for noisy in (False, True):
        inv = BrakingInvariant.from_spec(r, Capsules.empty(), dt, LIMITS, SafetySpec(),
                                         spread if noisy else EXACT)

        def seen(x: np.ndarray, i: int, noisy: bool = noisy) -> np.ndarray:
            rows = np.array([[*x[j], r] for j in range(3) if j != i])
            if not noisy:
                return rows
            rows[:, 2] += np.clip(rng.normal(0.0, sigma, 2), -3 * sigma, 3 * sigma)
            rows[:, 3] = np.maximum(rows[:, 3] + np.clip(rng.normal(0.0, sigma, 2), -3 * sigma,
                                                         3 * sigma), 0.0)
            return with_margin(rows, margin, x[i], r)

        tried = 0
        while tried < 150:
            x = np.column_stack([rng.uniform(-0.6, 0.6, 3), rng.uniform(-0.6, 0.6, 3),
                                 rng.uniform(-math.pi, math.pi, 3),
                                 rng.choice([0.0, 0.1, 0.2], 3)])
            grown = r + (2 * margin if noisy else 0.0)
            apart = min(np.linalg.norm(x[i, :2] - x[j, :2]) for i, j in ((0, 1), (0, 2), (1, 2)))
            safe = all(inv.holds_after(x[i], braking_control(float(x[i, 3]), dt, LIMITS.a_max),
                                       np.array([[*x[j], grown] for j in range(3) if j != i]))
                       for i in range(3))
            if apart < r + grown + HARD_MARGIN or not safe:
                continue  # touching, or already too late to brake
            tried += 1
            for _ in range(40):
                u = []
                for i in range(3):
                    pick = _random_control(rng)
                    if rng.random() < 0.5:
                        pick[1] = -LIMITS.a_max
                    ok = inv.holds_after(x[i], pick, seen(x, i))
                    starts += bool(ok and x[i, 3] == 0.0 and pick[1] > 0.0)
                    u.append(pick if ok else braking_control(float(x[i, 3]), dt, LIMITS.a_max))
                x = euler_step(x, np.array(u), dt)
                x[:, 3] = np.clip(x[:, 3], 0.0, LIMITS.v_max)
                for i, j in ((0, 1), (0, 2), (1, 2)):
                    assert np.linalg.norm(x[i, :2] - x[j, :2]) >= 2 * r
    assert starts > 500


def _closest_in_step(a: np.ndarray, a_next: np.ndarray, b: np.ndarray, b_next: np.ndarray
                     ) -> float:
    """Closest distance of two points each moving on a straight line at a constant speed over
    one step (forward Euler's motion within a step)."""
    d0, w = b - a, (b_next - b) - (a_next - a)
    t = min(max(-float(d0 @ w) / float(w @ w), 0.0), 1.0) if float(w @ w) > 0.0 else 0.0
    return float(np.hypot(*(d0 + t * w)))


def _gap_to_a_leader_driving_on(follower: np.ndarray, u: np.ndarray, leader: np.ndarray,
                                accels: list[float], dt: float = 0.2) -> float:
    """Smallest centre distance while the follower applies ``u`` and then brakes to rest and
    the leader keeps its heading with the accelerations ``accels`` (clipped to the speed
    limits, never reversing; the last one repeated), until the follower is at rest."""
    f, lead, k, gap = follower.copy(), leader.copy(), 0, math.inf
    while k == 0 or f[3] > 0.0:
        a = accels[min(k, len(accels) - 1)]
        a = min(max(a, -lead[3] / dt), (LIMITS.v_max - lead[3]) / dt)
        f_next = euler_step(f, u if k == 0 else braking_control(float(f[3]), dt, LIMITS.a_max),
                            dt)
        lead_next = euler_step(lead, np.array([0.0, a]), dt)
        f_next[3], lead_next[3] = max(f_next[3], 0.0), max(lead_next[3], 0.0)
        gap = min(gap, _closest_in_step(f[:2], f_next[:2], lead[:2], lead_next[:2]))
        f, lead, k = f_next, lead_next, k + 1
    return gap


def test_a_follower_beside_the_stopping_point_of_a_converging_leader_is_not_brake_safe(
        ) -> None:
    """Closed-loop validation episode ``doorway3-s99-00166`` (BarrierNet seed 0, a candidate
    of the retraining of 840f56a), step 20: robot 2, the follower at full speed, turns a
    little towards robot 0, a slow leader 7 degrees off its heading whose heading converges on
    its line. Its braking line passes beside the disc at the leader's nearest stopping point
    (what clause 3 covered), but the leader, driving on along its heading, reaches that line
    before the follower has stopped: the contact of that episode (-1.9 cm there). Clause 3 now
    covers the leader's path, and the invariant refuses the control."""
    dt, r = 0.2, 0.1
    leader = np.array([-0.380954, 0.156901, -0.078616, 0.064349])
    follower = np.array([-0.644299, -0.069803, 0.042049, 0.3])
    u = np.array([0.028591, 0.0])
    after = euler_step(follower, u, dt)
    heading = np.array([math.cos(after[2]), math.sin(after[2])])
    stop = leader[:2] + braking_distance_min(leader[3], dt, LIMITS.a_max) * np.array(
        [math.cos(leader[2]), math.sin(leader[2])])
    beside = ray_free_distance(after[:2], heading, r + HARD_MARGIN, Capsules.empty(),
                               np.array([[*stop, *stop, r]]))
    assert beside > braking_distance(after[3], dt, LIMITS.a_max)  # clear of the disc
    assert _gap_to_a_leader_driving_on(follower, u, leader, [0.0]) < 2 * r  # contact
    inv = BrakingInvariant.from_spec(r, Capsules.empty(), dt, LIMITS, SafetySpec())
    assert not inv.holds_after(follower, u, np.array([[*leader, r]]))
    assert inv.holds_after(follower, u, np.array([[*leader[:3], 0.3, r]]))  # a fast leader


@pytest.mark.parametrize("draw", ["converging", "any"])
def test_braking_from_an_accepted_state_never_touches_a_leader_that_drives_on(draw: str) -> None:
    """Clause 3's guarantee: from a state the invariant accepts, the follower braking to rest
    never touches a leader that keeps its heading with any speed profile within the limits
    (braking, holding, full throttle, braking then full throttle, random), simulated with the
    forward-Euler dynamics, closest approach within each step. A leader: ahead of the
    follower's next state, heading within 60 degrees of it, as clause 3 counts one; the
    follower behind the leader's heading normal, so that the leader owes it nothing (a
    follower ahead of it is the leader's own clause 3). ``converging``: slow leaders beside
    the follower's line, heading towards it (the old clause 3, a disc at the nearest stopping
    point, let 21 of these 400 draws touch); ``any``: converging or diverging, any
    speed."""
    rng = np.random.default_rng(21 if draw == "converging" else 22)
    dt, r, tried = 0.2, 0.1, 0
    inv = BrakingInvariant.from_spec(r, Capsules.empty(), dt, LIMITS, SafetySpec())
    a = LIMITS.a_max
    while tried < 400:
        if draw == "converging":
            follower = np.array([0.0, 0.0, 0.0, rng.uniform(0.1, LIMITS.v_max)])
            side = rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.4)
            leader = np.array([rng.uniform(0.1, 0.6), side,
                               -math.copysign(rng.uniform(0.0, 0.8), side),
                               rng.uniform(0.01, 0.15)])
        else:
            follower = np.array([0.0, 0.0, 0.0, rng.uniform(0.0, LIMITS.v_max)])
            side = rng.uniform(-0.45, 0.45)
            leader = np.array([rng.uniform(0.1, 1.2), side, rng.uniform(-1.0, 1.0),
                               rng.uniform(0.01, LIMITS.v_max)])
        u = np.array([rng.uniform(-LIMITS.omega_max, LIMITS.omega_max), rng.uniform(-a, a)])
        after = euler_step(follower, u, dt)
        h_after = np.array([math.cos(after[2]), math.sin(after[2])])
        h_leader = np.array([math.cos(leader[2]), math.sin(leader[2])])
        others = np.array([[*leader, r]])
        if ((leader[:2] - after[:2]) @ h_after <= 0.0 or h_leader @ h_after < 0.5
                or (follower[:2] - leader[:2]) @ h_leader >= 0.0
                or np.hypot(*leader[:2]) < 2 * r + HARD_MARGIN
                or not inv.holds_after(follower, u, others)):
            continue  # not a leader that owes the follower nothing, touching, or refused
        tried += 1
        switch = int(rng.integers(1, 12))
        for accels in ([-a], [0.0], [a], [-a] * switch + [a], list(rng.uniform(-a, a, 30))):
            assert _gap_to_a_leader_driving_on(follower, u, leader, accels) >= 2 * r, (
                follower, u, leader, accels)


def _leader_ahead(rng: np.random.Generator, follower: np.ndarray) -> np.ndarray:
    """A moving robot somewhere ahead of ``follower``, heading within about 80 degrees of it
    (so that some leaders are outside clause 3's cone, or get there by the follower's turn)."""
    angle = follower[2] + rng.uniform(-1.2, 1.2)
    dist = rng.uniform(0.3, 1.2)
    pos = follower[:2] + dist * np.array([math.cos(angle), math.sin(angle)])
    return np.array([*pos, follower[2] + rng.uniform(-1.4, 1.4), rng.uniform(0.06, 0.3), 0.1])


def test_the_nlps_first_stage_leader_path_is_the_check_faces_at_the_fastest_next_speed() -> None:
    """``planned_leader_paths`` at stage 0 against the check face's own free distance: never
    less strict for any next speed and turn, and equal at the fastest next speed wherever the
    check face counts the robot as a leader."""
    inv = BrakingInvariant(0.1, Capsules.empty(), 0.2, LIMITS, STOPPED, FOLLOW_COS)
    rng = np.random.default_rng(11)
    dt, step = 0.2, LIMITS.a_max * 0.2
    counted = binding = 0
    for case in range(400):
        state = np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(-math.pi, math.pi),
                          rng.uniform(0.0, 0.3)])
        others = _leader_ahead(rng, state)[None]
        planned = inv.planned_leader_paths(state, others, 4)[0, 0]
        top = min(state[3] + step, LIMITS.v_max)
        slower = rng.uniform(max(state[3] - step, 0.0), top)
        for omega, v_next in [(rng.uniform(-0.5, 0.5), top), (rng.uniform(-0.5, 0.5), slower)]:
            after = euler_step(state, np.array([omega, (v_next - state[3]) / dt]), dt)
            check = inv.free_distance(after, others, inv.moving_steps(v_next))
            heading = (math.cos(after[2]), math.sin(after[2]))
            nlp = (ray_free_distance(after[:2], heading, inv.reach, Capsules.empty(),
                                     [tuple(planned[:5])]) if planned[5] else math.inf)
            assert nlp <= check + 1e-12, f"case {case}: the NLP's path is less strict"
            leads = is_leader(others[0, 0] - after[0], others[0, 1] - after[1], *heading,
                              others[0, 2], FOLLOW_COS)
            if leads and v_next == top:
                counted += 1
                binding += math.isfinite(check)
                assert planned[5] == 1.0 and nlp == pytest.approx(check, abs=1e-12), (
                    f"case {case}")
    assert counted > 100 and binding > 30


def test_the_nlps_later_stages_contain_the_path_the_check_face_will_see() -> None:
    """Stage ``k`` against the leader as it is ``k`` steps later, after any speed profile along
    its heading, and any next speed the plan can reach then: that segment lies within the
    stage's."""
    inv = BrakingInvariant(0.1, Capsules.empty(), 0.2, LIMITS, STOPPED, FOLLOW_COS)
    rng = np.random.default_rng(12)
    dt, step, horizon = 0.2, LIMITS.a_max * 0.2, 10
    checked = 0
    for case in range(150):
        state = np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 0.3)])
        leader = _leader_ahead(rng, state)
        planned = inv.planned_leader_paths(state, leader[None], horizon)[:, 0]
        if not planned[0, 5]:
            continue
        direction = np.array([math.cos(leader[2]), math.sin(leader[2])])
        now = leader[:4]
        for k in range(horizon):
            reach = min(state[3] + (k + 1) * step, LIMITS.v_max)
            v_plan = rng.uniform(max(state[3] - (k + 1) * step, 0.0), reach)
            seen = np.array(leader_path(*now, inv.moving_steps(v_plan), dt, LIMITS))
            start, end = planned[k, :2], planned[k, 2:4]
            for point in (seen[:2], seen[2:]):
                offset = point - start
                assert abs(offset[0] * direction[1] - offset[1] * direction[0]) < 1e-9
                assert -1e-12 <= offset @ direction <= np.linalg.norm(end - start) + 1e-12, (
                    f"case {case}, stage {k}")
            checked += 1
            u = clip_control(np.array([0.0, rng.uniform(-0.1, 0.1)]), now[3], dt,
                             LIMITS.a_max, LIMITS.omega_max, LIMITS.v_max)
            now = euler_step(now, u, dt)
    assert checked > 300


def test_a_robot_at_rest_starts_beside_another_at_rest_millimetres_away():
    """Two robots at rest 3 mm apart, one facing the other: the other may start sideways. The
    one that faces it is not sampled driving into it, since its own clause 2 refuses that
    start while the other stands (the assumption the exception rests on, checked here too)."""
    lim = Limits()
    caps = Capsules.empty()
    inv = BrakingInvariant.from_spec(0.1, caps, 0.2, lim, SafetySpec())
    gap = 2 * 0.1 + HARD_MARGIN + 0.003
    sideways = np.array([0.0, 0.0, np.pi / 2, 0.0])
    facing = np.array([-gap, 0.0, 0.0, 0.0])
    start = np.array([0.0, lim.a_max])
    assert not inv.holds_after(facing, start, np.array([[*sideways, 0.1]]))
    assert inv.holds_after(sideways, start, np.array([[*facing, 0.1]]))
    # 2 cm apart, its own clause 2 lets the facing robot start towards the other
    far = np.array([-(2 * 0.1 + HARD_MARGIN + 0.02), 0.0, 0.0, 0.0])
    assert inv.holds_after(far, start, np.array([[*sideways, 0.1]]))


@pytest.mark.parametrize("inside", [0.0, 1e-10, HARD_MARGIN / 2])
def test_a_robot_on_the_margin_of_another_may_leave_it_but_not_approach(inside: float):
    """Robots stop on the edge of each other's hard margin (where braking lines end, to the
    length tolerance). From there a robot may start away from the other, not towards it; one
    touching deeper than the margin may not move at all (``doorway3`` #2: a LiveNet robot parked
    at its goal, with another stopped on its margin, could not make way)."""
    lim = Limits()
    inv = BrakingInvariant.from_spec(0.1, Capsules.empty(), 0.2, lim, SafetySpec())
    other = np.array([[0.0, 0.0, 0.0, 0.0, 0.1]])
    start = np.array([0.0, lim.a_max])
    for d, may_leave in ((0.2 + HARD_MARGIN - inside, True), (0.2 - 1e-4, False)):
        away = np.array([d, 0.0, 0.0, 0.0])
        towards = np.array([d, 0.0, np.pi, 0.0])
        assert inv.holds_after(away, start, other) is may_leave, d
        assert not inv.holds_after(towards, start, other), d
        assert (inv.free_distance(away, other, 1) == math.inf) is may_leave, d
        assert inv.free_distance(towards, other, 1) == 0.0, d
        assert inv.holds_after(away, np.array([0.0, -lim.a_max]), other)  # staying is clear


def test_a_robot_on_the_margin_of_a_wall_may_leave_it():
    wall = Capsules(np.array([[0.0, -1.0]]), np.array([[0.0, 1.0]]), np.array([0.0]))
    inv = BrakingInvariant.from_spec(0.1, wall, 0.2, Limits(), SafetySpec())
    edge = 0.1 + HARD_MARGIN - 1e-10
    start = np.array([0.0, Limits().a_max])
    assert inv.holds_after(np.array([edge, 0.0, 0.3, 0.0]), start, np.zeros((0, 5)))
    assert not inv.holds_after(np.array([edge, 0.0, np.pi - 0.3, 0.0]), start, np.zeros((0, 5)))


# Observation spread (speed and heading noise, delay) -------------------------------------------
def test_the_observation_spread_by_hand() -> None:
    assert observation_spread(0.0, 0.0, 0, 0.2, 0.1) == EXACT
    spread = observation_spread(0.01, 0.01, 1, 0.2, 0.1)
    assert spread.speed == pytest.approx(3 * 0.01 + 0.1 * 0.2)
    assert spread.heading == pytest.approx(3 * 0.01)


def test_a_leaders_capsule_holds_its_true_path_anywhere_within_the_spread() -> None:
    """Clause 3 of a leader seen at ``(theta, v)`` whose true heading and speed lie anywhere
    within the spread: every point of the true path lies inside the capsule (the radius's
    growth covers the heading, the ends the speed); without the spread it does not."""
    rng = np.random.default_rng(11)
    spread, outside_exact = Spread(speed=0.05, heading=0.13), 0
    for _ in range(400):
        x, y, th = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi)
        v, steps = rng.uniform(0.0, LIMITS.v_max), int(rng.integers(0, 20))
        v_true = float(np.clip(v + rng.uniform(-1, 1) * spread.speed, 0.0, LIMITS.v_max))
        th_true = th + rng.uniform(-1, 1) * spread.heading
        true = np.array(leader_path(x, y, th_true, v_true, steps, 0.2, LIMITS))
        points = true[:2] + np.linspace(0.0, 1.0, 21)[:, None] * (true[2:] - true[:2])
        for cap, grown in ((leader_capsule(x, y, th, v, 0.1, steps, 0.2, LIMITS, spread), True),
                           (leader_capsule(x, y, th, v, 0.1, steps, 0.2, LIMITS), False)):
            core = Capsules(np.array([cap[:2]]), np.array([cap[2:4]]), np.array([cap[4] - 0.1]))
            inside = bool(np.all(point_distances(points, core) <= 1e-9))  # the centres' path
            if grown:
                assert inside
            else:
                outside_exact += not inside
    assert outside_exact > 100


def test_a_pair_that_keeps_its_roles_with_noisy_speeds_and_headings_never_collides() -> None:
    """The four-case test above, each robot seeing the other with speed and heading noise
    (truncated at the ``SENSING_Z`` standard deviations the spread covers) and checking with
    the controllers' margin and spread: no contact. With the radius margin alone (no spread)
    the same draws touch (the leader, seeing its yielder slower than it is, cuts in front of a
    braking path longer than it samples)."""
    rng = np.random.default_rng(5)
    dt, r, sigma_v, sigma_th = 0.2, 0.1, 0.02, 0.02
    margin = sensing_margin(0.0, sigma_th, sigma_v, 0, dt, LIMITS.v_max, LIMITS.a_max,
                            LIMITS.omega_max)
    spread = observation_spread(sigma_th, sigma_v, 0, dt, LIMITS.a_max)
    inv = BrakingInvariant.from_spec(r, Capsules.empty(), dt, LIMITS, SafetySpec(), spread)
    roles = ({0: True}, {0: False})

    def seen(x: np.ndarray, i: int) -> np.ndarray:
        other = x[1 - i].copy()
        other[2] += np.clip(rng.normal(0.0, sigma_th), -3 * sigma_th, 3 * sigma_th)
        other[3] = max(other[3] + np.clip(rng.normal(0.0, sigma_v), -3 * sigma_v, 3 * sigma_v),
                       0.0)
        return with_margin(np.array([[*other, r]]), margin, x[i], r)

    tried = 0
    while tried < 300:
        x = np.array([[-rng.uniform(0.2, 1.2), rng.normal(0.0, 0.1), rng.normal(0.0, 0.3),
                       rng.uniform(0.0, LIMITS.v_max)],
                      [rng.normal(0.0, 0.2), -rng.uniform(0.2, 1.2),
                       math.pi / 2 + rng.normal(0.0, 0.5), rng.uniform(0.0, LIMITS.v_max)]])
        if not all(inv.holds_after(x[i], braking_control(float(x[i, 3]), dt, LIMITS.a_max),
                                   np.array([[*x[1 - i], r + 2 * margin]]), roles[i])
                   for i in range(2)):
            continue  # already too late to brake
        tried += 1
        for _ in range(40):
            u = []
            for i in range(2):
                pick = _random_control(rng)
                ok = inv.holds_after(x[i], pick, seen(x, i), roles[i])
                u.append(pick if ok else braking_control(float(x[i, 3]), dt, LIMITS.a_max))
            x = euler_step(x, np.array(u), dt)
            x[:, 3] = np.clip(x[:, 3], 0.0, LIMITS.v_max)
            assert np.linalg.norm(x[0, :2] - x[1, :2]) >= 2 * r
