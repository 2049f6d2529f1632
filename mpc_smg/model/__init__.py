"""The robot and world model every controller shares: the unicycle with a double-integrator
speed (:mod:`~mpc_smg.model.dynamics`), static obstacles as capsules
(:mod:`~mpc_smg.model.geometry`), the collision barriers written once for floats, numpy, torch
and CasADi (:mod:`~mpc_smg.model.barriers`), who goes first at a conflict
(:mod:`~mpc_smg.model.liveness`) and the preferred paths (:mod:`~mpc_smg.model.paths`).

It sits between the scenario and the control layer: it reads scenarios and knows nothing of
controllers. Import the submodules themselves; this package imports nothing, so that a user of
one part (the distilled runtime reads ``dynamics`` and ``geometry``) pays for no other.
"""

__all__: list[str] = []
