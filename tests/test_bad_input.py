"""Every bad input of issue 16, one row each: exit status 2, one line on stderr that names the
problem, and nothing written beside the inputs (no folder, no hidden staging folder).

In process (Typer's ``CliRunner`` on the full ``smg`` app), so the whole table takes seconds:
each case fails before any episode runs.
"""

from __future__ import annotations

import errno
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from _cli import smg

from distill.runtime import default_model_path
from mpc_smg.scenario import load_scenario
from mpc_smg.scenarios import doorway

Setup = Callable[[Path], None]


def _write(name: str, text: str | bytes) -> Setup:
    def setup(root: Path) -> None:
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8")
    return setup


def _scenario(name: str, **overrides: object) -> Setup:
    """A doorway file with top-level fields replaced (written as YAML, unvalidated)."""
    import yaml

    data = doorway().model_dump(mode="json")
    data.update(overrides)
    return _write(name, yaml.safe_dump(data, sort_keys=False))


def _many_robots(root: Path) -> None:
    import yaml

    data = doorway().model_dump(mode="json")
    robot = data["agents"][0]
    data["agents"] = [dict(robot, start=dict(robot["start"], x=-1.0 + 0.25 * i, y=-3.0, v=0.0))
                      for i in range(1000)]
    (root / "many.yaml").write_text(yaml.safe_dump(data), encoding="utf-8")


def _tampered_model(root: Path) -> None:
    """The shipped LiveNet with a header number changed (its checksum no longer matches)."""
    with np.load(default_model_path("livenet"), allow_pickle=False) as data:
        content = {k: data[k] for k in data.files}
    meta = json.loads(str(content["meta"]))
    meta["qp"]["liveness_margin"] = -50.0
    content["meta"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez_compressed(root / "tampered.npz", **content)


def _params_folder(root: Path) -> None:
    (root / "tuned").mkdir()
    (root / "tuned" / "not-a-configuration.json").write_text('{"horizon": 8}', encoding="utf-8")


NOT_UTF8 = b"\xff\xfe\x00horizon: 8\n"
NO_PATH = ("obstacles:\n  - {circle: {center: [1, 0], radius: 0.5}}\n"
           "  - {segment: {start: [0.5, -2], end: [0.5, 2]}}\n"
           "agents:\n  - {start: {x: 0, y: 0}, goal: [1.7, 0]}\n")


@dataclass(frozen=True)
class Case:
    name: str
    args: list[str]
    words: str
    """Must be in the error line."""
    setup: tuple[Setup, ...] = ()
    read_only: bool = False
    """``ro/`` below the test folder behaves as a read-only file system."""


CASES = [
    # 2. tracebacks on ordinary mistakes
    Case("run --out names a file", ["run", "doorway", "--out", "afile"],
         "--out: afile exists and is a file, not a folder", (_write("afile", "x"),)),
    Case("oracle --out names a file", ["oracle", "doorway", "--out", "afile"],
         "--out: afile exists and is a file, not a folder", (_write("afile", "x"),)),
    Case("tune --out names a file", ["tune", "doorway", "--out", "afile"],
         "--out: afile exists and is a file, not a folder", (_write("afile", "x"),)),
    Case("dataset --out names a file", ["dataset", "--suite", "doorway-28", "--out", "afile"],
         "--out: afile exists and is a file, not a folder", (_write("afile", "x"),)),
    Case("run --out on a read-only disk", ["run", "doorway", "--out", "ro/run"],
         "Read-only file system", read_only=True),
    Case("table --out on a read-only disk", ["table", "--out", "ro/table"],
         "Read-only file system", read_only=True),
    Case("oracle --out on a read-only disk", ["oracle", "doorway", "--out", "ro/o"],
         "Read-only file system", read_only=True),
    Case("tune --out on a read-only disk", ["tune", "doorway", "--out", "ro/tune"],
         "Read-only file system", read_only=True),
    Case("dataset --out on a read-only disk", ["dataset", "--suite", "doorway-28", "--out",
                                               "ro/data"], "Read-only file system",
         read_only=True),
    Case("run --params not UTF-8", ["run", "doorway", "--params", "p.yaml"],
         "p.yaml: not a valid YAML file (not UTF-8 text)", (_write("p.yaml", NOT_UTF8),)),
    Case("tune --base not UTF-8", ["tune", "doorway", "--base", "p.yaml", "--out", "t"],
         "p.yaml: not a valid YAML file (not UTF-8 text)", (_write("p.yaml", NOT_UTF8),)),
    Case("tune --space not UTF-8", ["tune", "doorway", "--space", "s.yaml", "--out", "t"],
         "--space: s.yaml: not a valid YAML file (not UTF-8 text)",
         (_write("s.yaml", NOT_UTF8),)),
    # 3. model files
    Case("--model names a folder", ["run", "doorway", "--controller", "livenet", "--model",
                                    "models", "--out", "r"], "models: is a folder",
         (_write("models/readme.txt", "x"),)),
    Case("a model header changed", ["run", "doorway", "--controller", "livenet", "--model",
                                    "tampered.npz", "--out", "r"],
         "checksum mismatch in the header", (_tampered_model,)),
    # 4. absurd scenarios
    Case("1000 robots", ["run", "many.yaml", "--out", "r"], "agents: 1000 robots; at most 16",
         (_many_robots,)),
    Case("duration 1e12", ["run", "long.yaml", "--out", "r"], "duration: 1e+12 s",
         (_scenario("long.yaml", duration=1e12),)),
    Case("duration shorter than dt", ["run", "short.yaml", "--out", "r"],
         "duration: 0.1 s is shorter than one step", (_scenario("short.yaml", duration=0.1),)),
    Case("coordinates of 1e300", ["run", "far.yaml", "--out", "r"],
         "agents[0].start: a coordinate is beyond 1000 m",
         (_write("far.yaml", "agents:\n  - {start: {x: 1e300, y: 0}, goal: [1, 0]}\n"),)),
    Case("a scene wider than the limit", ["run", "wide.yaml", "--out", "r"],
         "must fit in a 20 m square",
         (_write("wide.yaml", "agents:\n  - {start: {x: 0, y: 0}, goal: [30, 0]}\n"),)),
    Case("duplicate YAML keys", ["run", "dup.yaml", "--out", "r"], "duplicate key 'dt'",
         (_write("dup.yaml", "dt: 0.2\ndt: 0.1\nagents:\n  - {start: {x: 0, y: 0}, "
                             "goal: [1, 0]}\n"),)),
    Case("no path: run", ["run", "nopath.yaml", "--out", "r"],
         "nopath.yaml: agents[0]: no collision-free path from (0.000, 0.000) to (1.700, 0.000)",
         (_write("nopath.yaml", NO_PATH),)),
    Case("no path: oracle", ["oracle", "nopath.yaml", "--out", "r"],
         "nopath.yaml: agents[0]: no collision-free path", (_write("nopath.yaml", NO_PATH),)),
    # 7. silent mismatches and Typer's own checks
    Case("dataset --params names nothing", ["dataset", "--suite", "doorway-28", "--params",
                                            "tuned", "--out", "d"],
         "--params: tuned has no parameter file for any of the 28 configurations",
         (_params_folder,)),
    Case("suite --params names nothing", ["suite", "doorway-28", "--params", "tuned", "--out",
                                          "s"], "--params: tuned has no parameter file",
         (_params_folder,)),
    Case("bench expert --backends nonsense", ["bench", "expert", "--backends", "nonsense"],
         "--backends: unknown back-end 'nonsense'"),
    Case("table --runs -1", ["table", "--runs", "-1"], "Invalid value for '--runs'"),
    Case("table --runs abc", ["table", "--runs", "abc"], "Invalid value for '--runs'"),
    Case("tune --workers 0", ["tune", "doorway", "--workers", "0"], "--workers"),
    Case("bench expert --horizon 1", ["bench", "expert", "--horizon", "1"],
         "Invalid value for '--horizon'"),
    Case("an extra argument", ["run", "doorway", "extra"], "unexpected extra argument"),
    Case("a missing argument", ["suite"], "Missing argument"),
    Case("an unknown command", ["nope"], "No such command 'nope'"),
]


def _read_only(monkeypatch: pytest.MonkeyPatch, root: Path) -> None:
    """Creating anything below ``root/ro`` fails as on a read-only file system (as root, the
    permission bits of a folder would not stop the tests)."""
    ro = root / "ro"
    real_mkdir = Path.mkdir

    def mkdir(self: Path, *args: object, **kwargs: object) -> None:
        if self.absolute().is_relative_to(ro.absolute()) or self == Path("ro"):
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        real_mkdir(self, *args, **kwargs)  # type: ignore[arg-type]

    import tempfile

    real_mkdtemp = tempfile.mkdtemp

    def mkdtemp(*args: object, **kwargs: object) -> str:
        where = Path(str(kwargs.get("dir", ".")))
        if where.absolute().is_relative_to(ro.absolute()):
            raise OSError(errno.EROFS, "Read-only file system", str(where))
        return real_mkdtemp(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "mkdir", mkdir)
    monkeypatch.setattr(tempfile, "mkdtemp", mkdtemp)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_bad_input_is_one_line_exit_2_and_nothing_written(
        case: Case, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for setup in case.setup:
        setup(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    if case.read_only:
        _read_only(monkeypatch, tmp_path)
    res = smg(*case.args)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2, (res.exit_code, res.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert case.words in lines[0], lines[0]
    assert "Traceback" not in res.stderr and "Errno" not in lines[0]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_exponent_floats_are_numbers(tmp_path: Path) -> None:
    path = tmp_path / "expo.yaml"
    path.write_text("dt: 1e-1\nduration: 2E+0\nagents:\n  - {start: {x: 0, y: 0}, "
                    "goal: [0.3, 0]}\n", encoding="utf-8")
    scen = load_scenario(path)
    assert scen.dt == 0.1 and scen.duration == 2.0 and scen.n_steps == 20


def test_the_shipped_models_checksum_their_header() -> None:
    """The header text's SHA-256 is stored beside it (the tampered case above fails on it)."""
    with np.load(default_model_path("livenet"), allow_pickle=False) as data:
        header, stored = str(data["meta"]), str(data["meta.sha256"])
    assert hashlib.sha256(header.encode()).hexdigest() == stored
