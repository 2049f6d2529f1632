"""Dependencies run one way (DESIGN.md): ``mpc_smg`` imports neither ``distill`` nor ``tuning``;
their controllers and commands are found through entry points, and light modules stay light."""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _distill_models import write_random_model

from mpc_smg.control.controllers import (
    CONTROLLERS,
    EXPERTS,
    MpcCbfParams,
    SmgCbfParams,
    controller_for_model,
    make_controller,
    params_type,
)
from mpc_smg.errors import ParamsError
from mpc_smg.reports.episodes import model_for

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str) -> dict[str, set[str]]:
    """Every module each file of ``package`` imports, at any depth (function bodies too)."""
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names.add(node.module)
        found[str(path.relative_to(ROOT))] = names
    return found


def test_mpc_smg_imports_neither_distill_nor_tuning():
    bad = {f: sorted(n for n in names if n.split(".")[0] in ("distill", "tuning"))
           for f, names in _imports("mpc_smg").items()}
    assert not {f: n for f, n in bad.items() if n}


@pytest.mark.parametrize("package", ["distill", "tuning"])
def test_plugins_import_the_cli_helpers_not_the_cli(package):
    """``mpc_smg.cli`` loads the plugins' commands; a plugin importing it back would be a cycle."""
    bad = [f for f, names in _imports(package).items() if "mpc_smg.cli" in names]
    assert not bad


def _fresh(code: str) -> list[str]:
    """The heavy modules loaded by ``code`` in a fresh interpreter."""
    probe = textwrap.dedent(code) + textwrap.dedent("""
        heavy = ("casadi", "torch", "matplotlib", "do_mpc", "optuna", "dask", "pyarrow")
        print(sorted(m for m in heavy if m in sys.modules))
    """)
    res = subprocess.run([sys.executable, "-c", "import sys\n" + probe], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    return ast.literal_eval(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("module", ["mpc_smg.control.controllers",
                                    "mpc_smg.control.controllers.base", "mpc_smg.control.nlp",
                                    "mpc_smg.cli", "mpc_smg.sweep.cli", "mpc_smg.sensing",
                                    "tuning", "tuning.cli", "distill.cli", "distill.plugin"])
def test_light_modules_import_no_solver_torch_or_matplotlib(module):
    assert _fresh(f"import {module}") == []


def test_the_registry_names_every_controller_without_importing_one():
    code = """
        from mpc_smg.control.controllers import CONTROLLERS
        names = list(CONTROLLERS)
        assert names[:2] == ["mpc-cbf", "smg-cbf"] and {"livenet", "barriernet"} <= set(names)
        assert "distill.runtime" not in sys.modules and "mpc_smg.control.ocp" not in sys.modules
    """
    assert _fresh(code) == []


def test_the_distilled_runtime_imports_neither_casadi_nor_torch():
    assert _fresh("import distill.runtime") == []


def test_controllers_come_from_entry_points_with_their_parameter_models():
    assert {"mpc-cbf", "smg-cbf", "livenet", "barriernet"} <= set(CONTROLLERS)
    assert EXPERTS == ("mpc-cbf", "smg-cbf")
    assert params_type("mpc-cbf") is MpcCbfParams and params_type("smg-cbf") is SmgCbfParams
    from distill.runtime import BarrierNetParams, LiveNetParams

    assert params_type("livenet") is LiveNetParams
    assert params_type("barriernet") is BarrierNetParams
    with pytest.raises(ParamsError, match=r"unknown controller 'nope'; choose one of mpc-cbf"):
        make_controller("nope")
    with pytest.raises(ParamsError, match="mpc-cbf runs no model file"):
        make_controller("mpc-cbf", model="m.npz")


def test_a_model_file_is_claimed_by_the_plugin_of_its_kind(tmp_path):
    model = write_random_model(tmp_path / "b.npz", kind="barriernet")
    assert controller_for_model(model) == "barriernet"
    assert controller_for_model(model, prefer=["mpc-cbf", "livenet"]) == "barriernet"
    assert model_for(model, ["smg-cbf", "barriernet"]) == {"barriernet": model}
    with pytest.raises(ParamsError, match="a barriernet model, but barriernet is not among"):
        model_for(model, ["smg-cbf", "livenet"])
    ctrl = make_controller("barriernet", model=model)
    assert ctrl.name == "barriernet"
