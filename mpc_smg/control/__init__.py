"""Control: everything that turns an observation into an input.

* :mod:`~mpc_smg.control.controllers`: controllers by name (the experts here, plugins' through
  entry points), what they see and return;
* :mod:`~mpc_smg.control.ocp`: the receding-horizon optimal control problem, in CasADi;
* :mod:`~mpc_smg.control.nlp`: the NLP back-ends that solve it, one module each;
* :mod:`~mpc_smg.control.safety`: the safety core (braking invariant, per-step QP, shield)
  shared by the experts, training and the distilled runtime;
* :mod:`~mpc_smg.control.make_way`: a robot parked at its goal on a waiting robot's way steps
  aside and returns (SMG-CBF);
* :mod:`~mpc_smg.control.turn_first`: a robot at rest whose target lies well off its heading
  turns on the spot first (SMG-CBF).

It reads :mod:`mpc_smg.model` and is read by :mod:`mpc_smg.sim`. This package imports nothing
itself, so that ``import mpc_smg.control.safety`` costs neither CasADi nor the registry.
"""

__all__: list[str] = []
