"""Reports built from the toolbox's own runs: one module (or a few) per report, each importing
its heavy dependencies itself, so that importing this package costs nothing.

- :mod:`mpc_smg.reports.table` and :mod:`mpc_smg.reports.suite` (on
  :mod:`mpc_smg.reports.episodes`): ``smg table`` (the paper's Table 1 with the oracle row) and
  ``smg suite`` (one row per configuration of a perturbation suite).
- :mod:`mpc_smg.reports.solvers` (with ``nlp_bench``, ``qp_bench``, ``qp_native``,
  ``report_md`` and the command in ``solvers_cli``): ``smg report solvers``, which NLP and QP
  back-ends to use, measured on a scenario.
"""

__all__: list[str] = []
