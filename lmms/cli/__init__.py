"""Command line: ``lmms run``, ``render``, ``reproduce``, ``scale``, ``sweep``, ``plot``,
``calibrate``, ``compare`` and ``tradeoff``, one module each (``add_parser`` registers the
subcommand, ``command`` runs it); :mod:`lmms.cli.common` holds what they share. Bad input
exits with status 2 and one line."""

from __future__ import annotations

import argparse

from lmms.cli import calibrate, compare, plot, render, reproduce, run, scale, sweep, tradeoff
from lmms.cli.common import Parser, run_guarded
from lmms.process import set_taichi_environment
from lmms.version import __version__

#: The subcommands' modules, in the order ``lmms --help`` lists them.
COMMANDS = (run, render, reproduce, scale, sweep, plot, calibrate, compare, tradeoff)


def build_parser() -> argparse.ArgumentParser:
    """The ``lmms`` argument parser."""
    ap = Parser(prog="lmms", description="Simulate large-scale minimalist multi-robot systems "
                "(Jones & Mataric 2003 division of labour).")
    ap.add_argument("--version", action="version", version=f"lmms {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    for mod in COMMANDS:
        mod.add_parser(sub)
    return ap


def run_command(args) -> int | None:
    """Run the subcommand ``args.command`` names and return its exit status (2 with one line
    on stderr for bad input); ``None`` when it names none."""
    handlers = {mod.NAME: mod.command for mod in COMMANDS}
    fn = handlers.get(getattr(args, "command", None))
    return None if fn is None else run_guarded(fn, args)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lmms`` console script (and of ``python -m lmms.cli``)."""
    set_taichi_environment()  # before anything imports Taichi
    args = build_parser().parse_args(argv)
    rc = run_command(args)
    return 2 if rc is None else rc


__all__ = ["COMMANDS", "build_parser", "main", "run_command"]
