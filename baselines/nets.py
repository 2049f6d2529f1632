"""Torch building blocks of the learned baselines (training only; the run time is numpy)."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import numpy as np
import torch
from torch import nn

__all__ = ["export_mlp", "mlp"]


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Linear layers of ``sizes`` with ReLU between them (none after the last): the torch twin
    of :class:`baselines.mlp.MLP`."""
    layers: list[nn.Module] = []
    for k, (a, b) in enumerate(pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def export_mlp(net: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(W, b)`` pairs, ``W`` of shape (in, out), for :class:`baselines.mlp.MLP`."""
    with torch.no_grad():
        return [(m.weight.T.numpy().astype(float).copy(), m.bias.numpy().astype(float).copy())
                for m in net if isinstance(m, nn.Linear)]
