"""The NLP back-end registry: one module per back-end, loaded when it is checked or made, and a
clear :class:`SolverUnavailable` for an unknown or unavailable one."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from mpc_smg.control import nlp
from mpc_smg.control.nlp import BACKENDS, backend_availability, check_backend
from mpc_smg.errors import SolverUnavailable


def test_every_back_end_has_its_module_and_loads_here():
    assert list(BACKENDS) == ["ipopt", "fatrop", "sqp-qrqp", "do-mpc"]
    assert nlp.DEFAULT_BACKEND in BACKENDS
    assert backend_availability() == dict.fromkeys(BACKENDS)
    for name in BACKENDS:
        assert check_backend(name) == name


def test_unknown_back_end_names_the_choices():
    with pytest.raises(SolverUnavailable, match=r"unknown NLP back-end 'nope'; choose one of "
                                                r"ipopt, fatrop, sqp-qrqp, do-mpc"):
        check_backend("nope")


def test_a_back_end_whose_module_cannot_be_imported_says_what_to_install(monkeypatch):
    for module in ("mpc_smg.control.nlp.fatrop", "mpc_smg.control.nlp.nlpsol"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi -> ImportError
    with pytest.raises(SolverUnavailable, match=r"backend 'fatrop' is unavailable: cannot "
                                                r"import casadi \(pip install casadi\)"):
        check_backend("fatrop")
    assert backend_availability()["fatrop"] == "cannot import casadi (pip install casadi)"


def test_do_mpc_missing_is_reported_without_importing_it(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "do_mpc" else real(name, *a))
    with pytest.raises(SolverUnavailable, match=r"backend 'do-mpc' is unavailable: do-mpc is "
                                                r"not installed \(pip install 'do-mpc>=5.0'\)"):
        check_backend("do-mpc")


def test_a_casadi_build_without_the_plugin_is_reported(monkeypatch):
    import casadi

    monkeypatch.setattr(casadi, "has_nlpsol", lambda plugin: plugin != "fatrop")
    reason = backend_availability()["fatrop"]
    assert reason is not None and "no nlpsol plugin 'fatrop'" in reason
    assert "pip install" in reason
    assert backend_availability()["ipopt"] is None
