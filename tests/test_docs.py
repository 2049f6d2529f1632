"""Every ``smg`` command shown in README.md and docs/*.md matches the CLI, so the docs cannot
drift from it. The commands are read from the Markdown itself (code blocks and inline code), so
a page or a command added later is covered without touching this file:

* a synopsis (``smg run SCENARIO [--params FILE]``, with placeholders, ``[...]`` or ``|``) or a
  mention in the text (inline code): its command exists, every option it names exists, and an
  option shown as ``[--opt VALUE]`` with a plain value shows the option's real default (unless
  the command computes it: a default of None);
* a concrete command of a code block: it parses (options, types, ranges, arguments) exactly as
  ``smg`` would parse it, without running (a shell variable ``$x`` stands for ``0``);
* a concrete command followed in its block by the ``error: ...`` line it prints, and that needs
  no file of its own: it is run, and prints exactly that line with exit status 2;
* the listing commands (``smg --help``, ``smg scenarios``, ``smg X --help``) are run.

Running every concrete command to completion takes hours (``smg table --runs 50``, ``smg
retrain``); the episodes they run are tested elsewhere.
"""

from __future__ import annotations

import functools
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer
from _cli import smg

from mpc_smg.cli import smg_app

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(\.[a-z]+)?$|^<.*>$|\.\.\.")


@dataclass(frozen=True)
class Shown:
    """One command as a page shows it."""

    page: str
    line: int
    text: str
    error: str | None = None
    """The ``error: ...`` line the page shows it printing, if any."""
    inline: bool = False
    """Shown in the text (inline code), not in a code block."""

    @property
    def tokens(self) -> list[str]:
        text = re.sub(r"\$\{?[A-Za-z_][A-Za-z0-9_]*\}?", "0", self.text.replace("\\|", "|"))
        return shlex.split(text)[1:]

    @property
    def synopsis(self) -> bool:
        return self.inline or any(c in self.text for c in "[]|") or any(
            PLACEHOLDER.search(t) for t in self.tokens)

    def __str__(self) -> str:
        return f"{self.page}:{self.line}: {self.text}"


def _commands_in(page: Path) -> list[Shown]:
    found: list[Shown] = []
    lines = page.read_text(encoding="utf-8").splitlines()
    in_code, pending = False, ""
    for n, line in enumerate(lines, 1):
        if line.lstrip().startswith("```"):
            in_code, pending = not in_code, ""
            continue
        if in_code:
            text = (pending + line.strip()) if pending else line.strip()
            if text.endswith("\\"):
                pending = text[:-1] + " "
                continue
            pending = ""
            for part in re.split(r"&&|;", text):
                part = re.sub(r"\s+#.*$", "", part).strip().removeprefix("$ ").rstrip("&").strip()
                if part.startswith("smg ") or part == "smg":
                    nxt = lines[n].strip() if n < len(lines) else ""
                    found.append(Shown(page.name, n, part,
                                       nxt if nxt.startswith("error: ") else None))
        else:
            for span in re.findall(r"`(smg(?: [^`]*)?)`", line):
                if not span.startswith("smg ="):  # the console-script line of pyproject
                    found.append(Shown(page.name, n, span, inline=True))
    return found


SHOWN = [c for page in PAGES for c in _commands_in(page)]


@functools.cache
def _root() -> typer.main.TyperGroup:
    return typer.main.get_command(smg_app())


def _resolve(tokens: list[str]) -> tuple[list[str], object, list[str]]:
    """(command path, click command, remaining tokens) of ``smg TOKENS``."""
    cmd, path = _root(), ["smg"]
    while hasattr(cmd, "get_command") and tokens and not tokens[0].startswith("-"):
        sub = cmd.get_command(None, tokens[0])  # type: ignore[attr-defined]
        if sub is None:
            break
        cmd, path, tokens = sub, [*path, tokens[0]], tokens[1:]
    return path, cmd, tokens


def _options(cmd: object) -> dict[str, object]:
    return {opt: p for p in cmd.params  # type: ignore[attr-defined]
            for opt in (*p.opts, *p.secondary_opts)}


def test_the_pages_show_commands() -> None:
    pages = {c.page for c in SHOWN}
    assert {"README.md", "getting-started.md"} <= pages
    assert len(SHOWN) > 50


@pytest.mark.parametrize("shown", [c for c in SHOWN if c.synopsis], ids=str)
def test_every_synopsis_names_real_commands_options_and_defaults(shown: Shown) -> None:
    tokens = shown.tokens
    heads = tokens[0].split("|") if tokens and "|" in tokens[0] else [None]
    for head in heads:
        toks = [head, *tokens[1:]] if head else tokens
        path, cmd, rest = _resolve(toks)
        if hasattr(cmd, "get_command") and rest and not rest[0].startswith("-"):
            assert PLACEHOLDER.search(rest[0]), f"{shown}: no such command {rest[0]!r}"
            continue
        options = _options(cmd)
        for i, tok in enumerate(rest):
            for name in re.findall(r"--[a-z][a-z0-9-]*(?:\(s\))?", tok):
                if name == "--help":
                    continue
                names = {name.replace("(s)", ""), name.replace("(s)", "s")}
                assert names & set(options), f"{shown}: {' '.join(path)} has no option {name}"
                value = rest[i + 1].rstrip("]") if i + 1 < len(rest) else ""
                shown_default = (tok.startswith("[") and not tok.endswith("]")
                                 and rest[i + 1].endswith("]") and not PLACEHOLDER.search(value)
                                 and "|" not in value)
                real = options[next(iter(names & set(options)))].default  # type: ignore
                if shown_default and real is not None:
                    assert str(real) == value, (f"{shown}: {name} is shown with default "
                                                f"{value!r}; the CLI's is {real!r}")


@pytest.mark.parametrize("shown", [c for c in SHOWN if not c.synopsis and not c.error],
                         ids=str)
def test_every_concrete_command_parses(shown: Shown) -> None:
    path, cmd, rest = _resolve(shown.tokens)
    if "--help" in rest:
        return
    if hasattr(cmd, "get_command"):
        assert not rest, f"{shown}: no such command {rest[0]!r}"
        return
    parent = _root().make_context("smg", [], resilient_parsing=True)
    cmd.make_context(path[-1], rest, parent=parent)  # type: ignore[attr-defined]


def _needs_a_file(shown: Shown) -> bool:
    return any(t.endswith((".yaml", ".json", ".npz")) or "/" in t for t in shown.tokens)


ERRORS = [c for c in SHOWN if c.error and not _needs_a_file(c)]


@pytest.mark.parametrize("shown", ERRORS, ids=str)
def test_every_error_example_prints_what_the_page_shows(shown: Shown) -> None:
    res = smg(*shown.tokens)
    assert res.exit_code == 2, shown
    assert res.stderr.strip() == shown.error, shown


def test_there_are_error_examples_that_run() -> None:
    assert len(ERRORS) >= 3


LISTINGS = sorted({tuple(c.tokens) for c in SHOWN
                   if not c.synopsis and (c.tokens in (["--help"], ["scenarios"])
                                          or c.tokens[-1:] == ["--help"])})


@pytest.mark.parametrize("tokens", LISTINGS, ids=" ".join)
def test_listing_commands_run(tokens: tuple[str, ...]) -> None:
    res = smg(*tokens)
    assert res.exit_code == 0, res.stderr
    assert res.stdout.strip()
