"""The learned and classic baselines of the paper's Table 1 as plugins of ``mpc_smg``: MACBF
(:mod:`baselines.macbf`), PIC (:mod:`baselines.pic`) and ORCA (:mod:`baselines.orca`), with their
trainers (``smg baselines train``). ``mpc_smg`` never imports this package: its controllers and
commands are entry points in ``pyproject.toml``."""

__all__: list[str] = []
