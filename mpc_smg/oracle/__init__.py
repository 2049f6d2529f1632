"""The centralized optimum ("oracle"): what is physically possible with the same model, limits
and clearance, when one planner knows everything and drives every robot.

See ``docs/oracle.md`` for the yardstick and how to read the gap to it.
"""

from __future__ import annotations

from mpc_smg.oracle.bounds import min_steps_1d
from mpc_smg.oracle.nlp import JointProblem
from mpc_smg.oracle.plan import Plan, ReplayController, resimulate
from mpc_smg.oracle.result import OracleResult, Status
from mpc_smg.oracle.row import oracle_row, solve_oracle
from mpc_smg.oracle.search import Attempt, OracleSettings

__all__ = [
    "Attempt",
    "JointProblem",
    "OracleResult",
    "OracleSettings",
    "Plan",
    "ReplayController",
    "Status",
    "min_steps_1d",
    "oracle_row",
    "resimulate",
    "solve_oracle",
]
