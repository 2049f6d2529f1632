"""Reports built from the toolbox's own runs: one module (or a few) per report, each importing
its heavy dependencies itself, so that importing this package costs nothing.

- :mod:`mpc_smg.reports.table` and :mod:`mpc_smg.reports.suite` (on
  :mod:`mpc_smg.reports.episodes`): ``smg table`` (the paper's Table 1 with the oracle row) and
  ``smg suite`` (one row per configuration of a perturbation suite).
- :mod:`mpc_smg.reports.solvers` (with ``nlp_bench``, ``qp_bench``, ``qp_native``,
  ``report_md`` and the command in ``solvers_cli``): ``smg report solvers``, which NLP and QP
  back-ends to use, measured on a scenario.
"""

__all__ = ["PAPER_ORDER"]

PAPER_ORDER = ("mpc-cbf", "macbf", "pic", "barriernet", "smg-cbf", "livenet", "orca", "oracle")
"""The rows of the paper's Table 1 in its order, then ORCA (not in the paper) and the oracle:
the order of ``smg table``'s rows and of its default controllers."""
