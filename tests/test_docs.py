"""The documentation cannot go stale: every ``lmms`` command in the README and the docs site is
parsed by the real argument parsers, and every Python block of them runs.

Commands: a line of a shell code block (```bash, ```console, ``` ...) that runs ``lmms`` is
parsed in full (unknown flags, missing or malformed arguments fail); a usage synopsis
(``lmms run [SCENARIO.toml] [--history H] ...``) and an inline ``lmms ...`` code span must
name a subcommand that exists and only flags that it has, spelled out exactly.

Python blocks: each ```python block runs in a fresh namespace in a temporary directory. An
HTML comment on the line before the block may say ``<!-- test: slow; needs pandas, xarray;
replace "a" "b" -->``: mark it slow, skip it when a module is missing, and run it with ``a``
replaced by ``b`` (``\\n`` a new line; ``{root}`` the repository's root, for a block that
reads the repository's files, e.g. ``examples/``), to run it at a small size.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import re
import shlex
import sys
from pathlib import Path

import pytest

from lmms.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _load_hooks():
    """docs/hooks.py (the generator of the reference pages), loaded by path as MkDocs does."""
    spec = importlib.util.spec_from_file_location("lmms_docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


subparsers = _load_hooks().subparsers
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

_FENCE = re.compile(r"^(\s*)```(\S*)\s*$")
_INLINE = re.compile(r"`(lmms [^`]+)`")
_FLAG = re.compile(r"(?<![\w-])(--?[A-Za-z][\w-]*)")
_SHELL = {"", "bash", "sh", "console", "shell", "text"}
_SPLIT = re.compile(r"\s*(?:&&|\|\||;|\|)\s*")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def code_blocks(path: Path) -> list[tuple[str, int, str, str]]:
    """``(language, first line number, code, directive)`` for each fenced block of ``path``;
    ``directive`` is the text of a ``<!-- test: ... -->`` comment just before it."""
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        lang, start = m.group(2), i + 1
        j = start
        while j < len(lines) and not re.match(r"^\s*```\s*$", lines[j]):
            j += 1
        prev = lines[i - 1].strip() if i else ""
        d = re.fullmatch(r"<!--\s*test:(.*)-->", prev)
        out.append((lang, start + 1, "\n".join(lines[start:j]), d.group(1).strip() if d else ""))
        i = j + 1
    return out


def _strip_comment(line: str) -> str:
    return re.sub(r"(^|\s)#(?![\w-]*\]).*$", "", line)


def commands() -> list[tuple[str, str, str]]:
    """``(where, kind, text)`` for every ``lmms`` command of the README and the docs: kind
    ``full`` (a command line, parsed in full) or ``flags`` (a synopsis or an inline span:
    only its subcommand and flag names are checked)."""
    found = []
    for path in DOC_FILES:
        text = path.read_text(encoding="utf-8")
        blocks = code_blocks(path)
        for lang, line, code, _ in blocks:
            if lang not in _SHELL:
                continue
            logical: list[tuple[int, str]] = []
            for k, raw in enumerate(code.splitlines()):
                if logical and (logical[-1][1].endswith("\\") or (
                        raw.startswith((" ", "\t")) and raw.strip().startswith(("[", "(")))):
                    n, prev = logical[-1]
                    logical[-1] = (n, prev.rstrip("\\").rstrip() + " " + raw.strip())
                else:
                    logical.append((line + k, raw.strip()))
            for n, cmd in logical:
                cmd = _strip_comment(cmd.removeprefix("$ ")).strip()
                if cmd.startswith("lmms ") and ("[" in cmd or "..." in cmd):
                    found.append((f"{_rel(path)}:{n}", "flags", cmd))  # a usage synopsis
                    continue
                for part in _SPLIT.split(cmd):
                    if part.startswith("lmms ") or part == "lmms":
                        found.append((f"{_rel(path)}:{n}", "full", part))
        # inline code spans outside code blocks
        prose = text
        for _, _, code, _ in blocks:
            prose = prose.replace(code, "")
        for m in _INLINE.finditer(prose):
            n = text.count("\n", 0, text.find(m.group(0))) + 1
            found.append((f"{_rel(path)}:{n}", "flags", m.group(1).replace("\n", " ")))
    return found


def _option_strings(p: argparse.ArgumentParser) -> set[str]:
    return {s for a in p._actions for s in a.option_strings}


def check_command(kind: str, text: str) -> str | None:
    """Why ``text`` is not a valid ``lmms`` command (``None`` when it is)."""
    parser = build_parser()
    subs = subparsers(parser)
    try:
        argv = shlex.split(text)[1:]
    except ValueError as err:
        return f"cannot be split into words: {err}"
    if not argv:
        return "no subcommand"
    if argv[0].startswith("-"):
        bad = [a for a in argv if a.startswith("-") and a not in _option_strings(parser)]
        return f"unknown option(s) {bad}" if bad else None
    name = argv[0]
    if name not in subs:
        return f"no subcommand {name!r} (have {sorted(subs)})"
    known = _option_strings(subs[name])
    flags = [f.split("=")[0] for f in _FLAG.findall(" ".join(argv[1:]))] if kind == "flags" \
        else [a.split("=")[0] for a in argv[1:] if a.startswith("-") and len(a) > 1
              and not re.fullmatch(r"-[\d.]+", a)]
    unknown = [f for f in flags if f not in known]
    if unknown:
        return f"lmms {name} has no option(s) {unknown}"
    if kind == "full":
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                parser.parse_args(argv)
            except SystemExit as exc:
                if exc.code:
                    return err.getvalue().strip() or f"exit {exc.code}"
    return None


COMMANDS = commands()


def test_docs_have_commands():
    """The collector finds the commands (a broken collector would pass every check)."""
    assert len([c for c in COMMANDS if c[1] == "full"]) > 30
    assert {c[2].split()[1] for c in COMMANDS} >= set(subparsers())
    # a synopsis is checked whole, alternatives (a | b) and continuation lines included
    assert any("--gif" in t and "--at" in t and "--fps" in t for _, k, t in COMMANDS
               if k == "flags")


@pytest.mark.parametrize(("where", "kind", "text"), COMMANDS,
                         ids=[f"{w} {t[:60]}" for w, _, t in COMMANDS])
def test_documented_command_parses(where, kind, text):
    problem = check_command(kind, text)
    assert problem is None, f"{where}: `{text}`: {problem}"


def test_checker_refuses_what_it_should():
    """The checks themselves: a bogus flag, a missing argument and a bad value fail."""
    assert check_command("full", "lmms run --runs 2 --out results/x") is None
    assert "no option" in check_command("full", "lmms run --bogus-flag 3")
    assert "no option" in check_command("flags", "lmms scale [--robots N] [--bogus]")
    assert "no option" in check_command("full", "lmms run --hist 30")  # no abbreviations
    assert check_command("full", "lmms sweep") is not None  # SWEEP.toml missing
    assert check_command("full", "lmms run --runs many") is not None
    assert "no subcommand" in check_command("full", "lmms frobnicate")


# -- Python blocks -------------------------------------------------------------------------


def _directive(text: str) -> tuple[bool, list[str], list[tuple[str, str]]]:
    slow, needs, replaces = False, [], []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        if part == "slow":
            slow = True
        elif part.startswith("needs "):
            needs += [m.strip() for m in part[6:].split(",")]
        elif part.startswith("replace "):
            a, b = re.fullmatch(r'replace\s+"((?:[^"\\]|\\.)*)"\s+"((?:[^"\\]|\\.)*)"',
                                part).groups()
            replaces.append((a.replace("\\n", "\n"), b.replace("\\n", "\n")))
        else:
            raise ValueError(f"unknown test directive {part!r}")
    return slow, needs, replaces


def python_blocks() -> list:
    params = []
    for path in DOC_FILES:
        for lang, line, code, directive in code_blocks(path):
            if lang != "python":
                continue
            slow, needs, replaces = _directive(directive)
            where = f"{_rel(path)}:{line}"
            marks = [pytest.mark.slow] if slow else []
            params.append(pytest.param(where, code, needs, replaces, id=where, marks=marks))
    return params


@pytest.mark.parametrize(("where", "code", "needs", "replaces"), python_blocks())
def test_python_block_runs(where, code, needs, replaces, tmp_path, monkeypatch):
    for mod in needs:
        if importlib.util.find_spec(mod) is None:
            pytest.skip(f"{mod} is not installed")
    for a, b in replaces:
        assert a in code, f"{where}: the test directive replaces {a!r}, not in the block"
        code = code.replace(a, b.replace("{root}", str(ROOT)))
    monkeypatch.chdir(tmp_path)
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(code, where, "exec"), {"__name__": "__docs__"})  # noqa: S102


def test_every_python_block_is_collected():
    """Blocks are found in the docs and in the README (so none is silently left out)."""
    where = [p.values[0] for p in python_blocks()]
    assert any(w.startswith("README.md") for w in where)
    assert len(where) >= 4
