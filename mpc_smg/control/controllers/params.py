"""Expert parameters: typed, frozen, validated once, serialisable to YAML/JSON.

The tuner writes exactly these objects to files and ``smg run --params FILE`` reads them back, so
every default lives here and nowhere else.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mpc_smg.errors import ParamsError
from mpc_smg.yamlio import read_yaml

__all__ = ["MpcCbfParams", "load_params", "parse_params", "save_params"]

P = TypeVar("P", bound=BaseModel)


class MpcCbfParams(BaseModel):
    """MPC-CBF (Zeng et al. 2021) with a slacked decay condition and hard clearance rows."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    kind: Literal["mpc-cbf"] = "mpc-cbf"
    horizon: int = Field(10, ge=2, le=60)
    """Plan steps (of the scenario's dt); 10 = 2 s look-ahead."""
    q_position: float = Field(10.0, gt=0, allow_inf_nan=False)
    """Weight on |p_k - r_k|^2, the distance to the reference point on the preferred path."""
    q_speed: float = Field(2.0, ge=0, allow_inf_nan=False)
    """Weight on (v_k - v_ref,k)^2; v_ref is the fastest speed that can still stop at the goal."""
    q_heading: float = Field(0.05, ge=0, allow_inf_nan=False)
    """Weight on |h(theta_k) - t_k|^2, the heading against the direction from the robot to the
    reference point, for a robot at rest only: it lets it turn when moving along its heading is
    blocked (see :mod:`mpc_smg.control.ocp`)."""
    q_terminal: float = Field(20.0, ge=0, allow_inf_nan=False)
    """Extra weight on the last plan position."""
    r_omega: float = Field(0.1, ge=0, allow_inf_nan=False)
    r_accel: float = Field(1.0, ge=0, allow_inf_nan=False)
    rd_omega: float = Field(1.0, ge=0, allow_inf_nan=False)
    """Weight on the input rate (omega_k - omega_{k-1})^2, for smooth turning."""
    rd_accel: float = Field(10.0, ge=0, allow_inf_nan=False)
    gamma_obstacle: float = Field(0.6, gt=0, le=1, allow_inf_nan=False)
    """Discrete CBF decay rate for static obstacles: b(x_{k+1}) >= (1 - gamma) b(x_k)."""
    gamma_robot: float = Field(0.5, gt=0, le=1, allow_inf_nan=False)
    """Decay rate for the other robots (predicted at constant velocity)."""
    slack_l1: float = Field(1.0e3, gt=0, allow_inf_nan=False)
    """Linear penalty on the decay-condition slack (exact penalty: unused when feasible)."""
    slack_l2: float = Field(1.0e4, ge=0, allow_inf_nan=False)
    obstacle_buffer: float = Field(0.01, ge=0, le=0.2, allow_inf_nan=False)
    """Extra clearance (m) in the slacked obstacle decay rows: how far robots keep from walls
    when nothing forces them closer (the hard rows keep only
    ``mpc_smg.control.safety.tolerances.HARD_MARGIN``)."""
    robot_buffer: float = Field(0.02, ge=0, le=0.2, allow_inf_nan=False)
    """Extra clearance (m) in the slacked robot decay rows (the hard rows keep
    ``mpc_smg.control.safety.tolerances.HARD_MARGIN``)."""
    hard_robot_steps: int = Field(5, ge=0, le=60)
    """Plan steps 2..1+n where robot clearance is a hard row; the decay row is always slacked."""
    max_obstacles: int = Field(12, ge=1, le=200)
    """Static capsules kept in the NLP: the nearest ones (after merging circle chains)."""
    filter_p1: float = Field(1.0, gt=0, allow_inf_nan=False)
    """Class-K gains of the backup CBF-QP safety filter."""
    filter_p2: float = Field(1.0, gt=0, allow_inf_nan=False)


def _fmt(err: Mapping[str, Any]) -> str:
    loc = ".".join(str(x) for x in err["loc"]) or "params"
    if err["type"] == "extra_forbidden":
        return f"{loc}: unknown parameter"
    return f"{loc}: {err['msg'].lower()} (got {err.get('input')!r})"


def parse_params(model: type[P], data: Any, source: str = "params") -> P:
    if not isinstance(data, dict):
        raise ParamsError(f"{source}: expected a mapping of parameters, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ParamsError(f"{source}: {_fmt(exc.errors()[0])}") from exc


def load_params(path: str | Path, model: type[P]) -> P:
    """Read a YAML or JSON parameter file (JSON is YAML) into ``model``."""
    return parse_params(model, read_yaml(path, ParamsError), source=str(path))


def save_params(params: BaseModel, path: str | Path) -> Path:
    """Write ``params`` as JSON (``.json``) or YAML, atomically."""
    path = Path(path)
    data = params.model_dump(mode="json")
    text = json.dumps(data, indent=2) if path.suffix == ".json" else yaml.safe_dump(
        data, sort_keys=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
