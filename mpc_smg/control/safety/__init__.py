"""The safety core shared by the experts, training and the distilled runtime.

* :mod:`~mpc_smg.control.safety.tolerances`: the hard margin and the one feasibility tolerance;
* :mod:`~mpc_smg.control.safety.invariant`: the braking invariant (box face and check face), with
  what it guarantees and assumes;
* :mod:`~mpc_smg.control.safety.rows`: the QP rows (HOCBF, liveness, saturation) and the penalty
  map, in plain arithmetic for numpy and torch;
* :mod:`~mpc_smg.control.safety.qp`: the per-step QP, its exact solver and the qpsolvers back-ends;
* :mod:`~mpc_smg.control.safety.shield`: the ordered stages, their fallback codes, ``SafetySpec``
  and the loop that accepts a stage's answer only if the invariant holds;
* :mod:`~mpc_smg.control.safety.filter`: the experts' backup safety filter;
* :mod:`~mpc_smg.control.safety.sensing`: the margin for noisy, delayed observations.

See docs/safety.md.
"""

from mpc_smg.control.safety.filter import filter_qp
from mpc_smg.control.safety.invariant import (
    BRAKING_LINE_FRACTIONS,
    BrakingInvariant,
    brake_safe_start,
    braking_paths_clear,
    control_bounds,
    free_distance_ahead,
    is_leader,
    leader_capsule,
    leader_path,
)
from mpc_smg.control.safety.qp import (
    DEFAULT_QP_SOLVER,
    QP_SOLVER_OPTIONS,
    QP_SOLVERS,
    QpAnswer,
    StepQp,
    check_solver,
    solve,
    solve_exact,
    step_qp,
)
from mpc_smg.control.safety.rows import hocbf_rows, liveness_rows, penalty, saturate_rows
from mpc_smg.control.safety.sensing import (
    SENSING_Z,
    Spread,
    observation_spread,
    sensing_margin,
    with_margin,
)
from mpc_smg.control.safety.shield import (
    DEFAULT_STAGES,
    STAGES,
    Fallback,
    SafetySpec,
    Stage,
    first_safe,
    stage_box,
    stage_keep,
    stage_rows,
    stage_saturates,
)
from mpc_smg.control.safety.tolerances import (
    FEASIBILITY_TOL,
    HARD_MARGIN,
    SAME_QP_TOL,
    row_violation,
    same_numbers,
)

__all__ = [
    "BRAKING_LINE_FRACTIONS",
    "DEFAULT_QP_SOLVER",
    "DEFAULT_STAGES",
    "FEASIBILITY_TOL",
    "HARD_MARGIN",
    "QP_SOLVERS",
    "QP_SOLVER_OPTIONS",
    "SAME_QP_TOL",
    "SENSING_Z",
    "STAGES",
    "BrakingInvariant",
    "Fallback",
    "QpAnswer",
    "SafetySpec",
    "Spread",
    "Stage",
    "StepQp",
    "brake_safe_start",
    "braking_paths_clear",
    "check_solver",
    "control_bounds",
    "filter_qp",
    "first_safe",
    "free_distance_ahead",
    "hocbf_rows",
    "is_leader",
    "leader_capsule",
    "leader_path",
    "liveness_rows",
    "observation_spread",
    "penalty",
    "row_violation",
    "same_numbers",
    "saturate_rows",
    "sensing_margin",
    "solve",
    "solve_exact",
    "stage_box",
    "stage_keep",
    "stage_rows",
    "stage_saturates",
    "step_qp",
    "with_margin",
]
