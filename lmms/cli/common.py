"""What every ``lmms`` subcommand shares: the parser class, the common flags, default output
directories, input checks and the error-to-exit-status wrapper (bad input: one line on
stderr, status 2). The environment Taichi reads is set by :func:`lmms.cli.main`
(:func:`lmms.runner.set_taichi_environment`)."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from lmms.checkpoint import CHECKPOINT_DIR
from lmms.scenario import Scenario, ScenarioError, one_line

#: ``--threads`` of the commands that run the embodied model through the runner.
THREADS_HELP = ("CPU cores to use (default: all): many small runs are split over that many "
                "worker processes, one large swarm uses Taichi threads; results do not depend "
                "on it")
#: ``--threads`` of ``lmms calibrate`` and ``lmms compare``.
TAICHI_THREADS_HELP = ("CPU threads for Taichi (default: all cores); results do not depend "
                       "on it")


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit status 2 (no usage dump)."""

    def error(self, message: str):  # one line, status 2, no usage dump
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def add_common(p: argparse.ArgumentParser, *, threads_help: str = THREADS_HELP,
               out: bool = True) -> None:
    """Add ``--seed``, ``--threads``, ``--out`` (unless ``out`` is false) and ``--quiet``."""
    p.add_argument("--seed", type=int, help="master seed (default: the scenario's, 0)")
    p.add_argument("--threads", type=int, help=threads_help)
    if out:
        p.add_argument("--out", type=Path, help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")


def add_overrides(p: argparse.ArgumentParser) -> None:
    """Add ``--set SECTION.KEY=VALUE`` (repeatable) as ``args.overrides``."""
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a scenario field (repeatable)")


def add_reliability(p: argparse.ArgumentParser, *, every_default: float | None) -> None:
    """Add ``--checkpoint-every``, ``--resume`` and ``--force``."""
    default = ("off" if every_default is None
               else f"{every_default:g} s; 0 turns checkpoints off")
    p.add_argument("--checkpoint-every", type=float, default=every_default, metavar="SECONDS",
                   help="write a checkpoint every this many simulated seconds into "
                        f"OUT/{CHECKPOINT_DIR} (default: {default})")
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="continue the killed command whose output directory is DIR from its "
                        "last checkpoint; the result is the one an uninterrupted run gives")
    p.add_argument("--force", action="store_true",
                   help="write into an existing output directory (its old result files are "
                        "replaced)")


def check_out(out: Path, force: bool) -> Path:
    """Refuse, before anything runs, an output path that cannot take a result: an existing
    file, a directory that already holds something (unless ``force``), or a place that cannot
    be created or written. Nothing is created here. With ``force``, an old checkpoint folder
    in ``out`` is removed (the new run starts over)."""
    from lmms import checkpoint

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ScenarioError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            if (out / CHECKPOINT_DIR).is_dir():
                raise ScenarioError(f"--out {out}: holds an unfinished run; continue it with "
                                    f"--resume {out}, or start over with --force")
            raise ScenarioError(f"--out {out}: already exists and is not empty; give --force "
                                "to overwrite its result files, or another --out")
        checkpoint.remove(out / CHECKPOINT_DIR)
    return check_out_dir(out)


def resume_manifest(directory: Path, command: str, args,
                    defaults: dict[str, object] | None = None, name: str = "manifest.json"
                    ) -> dict:
    """The checkpoint file ``name`` (a simulation's manifest, or a study's ``study.json``) of
    ``command``'s output directory ``directory`` (``--resume``), after checking that no
    setting was given besides ``--threads``, ``--quiet`` and the executor's flags
    (``--executor``, ``--scheduler``, ``--workers``) (a flag counts as given when it
    differs from its default in ``defaults``, else from unset): a resumed command keeps the
    settings it started with."""
    from lmms import checkpoint

    defaults = defaults or {}
    for dest, value in vars(args).items():
        # where and how it runs is not a setting of the study: a resume may change it
        if dest in ("command", "resume", "threads", "quiet", "executor", "scheduler",
                    "workers"):
            continue
        if value == defaults.get(dest) or value in (None, False, [], ()):
            continue
        flag = "the scenario file" if dest == "scenario" else "--" + dest.replace("_", "-")
        raise ScenarioError(f"--resume takes the settings of the run it continues; drop "
                            f"{flag}")
    d = Path(directory)
    man = checkpoint.read_json(d / CHECKPOINT_DIR / name)
    if man is None:
        raise ScenarioError(f"--resume {d}: no checkpoint there (no {CHECKPOINT_DIR}/"
                            f"{name}); nothing to resume")
    if (man.get("extra") or man).get("command") != command:
        raise ScenarioError(f"--resume {d}: the checkpoint there is not of `lmms {command}`")
    return man


def add_executor(p: argparse.ArgumentParser, *, workers: bool = True) -> None:
    """Add ``--executor local|dask``, ``--scheduler ADDRESS`` and (unless ``workers`` is
    false: the command has its own) ``--workers N``, the flags of a study whose pieces can
    run on a Dask cluster (:func:`lmms.studies.sweep.run_pieces`)."""
    from lmms.studies.sweep import DASK_HINT, EXECUTORS

    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="local (default): this machine; dask: run the study's pieces as tasks "
                        f"on a Dask cluster (needs {DASK_HINT}); the results are the same")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (default with "
                        "--executor dask: a LocalCluster here)")
    if workers:
        p.add_argument("--workers", type=int,
                       help="with --executor dask and no --scheduler: the LocalCluster's "
                            "single-threaded worker processes (default: all cores)")


def check_executor_flags(args, checkpoints_are_local: str | None = None) -> None:
    """Fail (ScenarioError, one line) before anything runs unless the executor flags of
    :func:`add_executor` combine with the others: Dask must be installed for ``--executor
    dask``, ``--scheduler`` needs it and excludes ``--workers``; a study with ``--threads``
    (``args.threads``) takes ``--workers`` only with Dask and ``--threads`` only locally
    (each Dask task runs single-threaded); ``checkpoints_are_local``: the message refusing
    ``--checkpoint-every`` with Dask (a study whose unit of resume there is a piece)."""
    from lmms.studies.sweep import check_executor

    check_executor(args.executor, args.scheduler, args.workers)
    threads = getattr(args, "threads", None)
    if hasattr(args, "threads") and args.executor == "local" and args.workers is not None:
        raise ScenarioError("--workers sizes the Dask LocalCluster of --executor dask; "
                            "locally, --threads sets the cores")
    if args.executor == "dask" and threads is not None:
        raise ScenarioError("--threads is for --executor local: each Dask task runs "
                            "single-threaded (--workers sizes a LocalCluster)")
    if (args.executor == "dask" and checkpoints_are_local is not None
            and getattr(args, "checkpoint_every", None)):
        raise ScenarioError(checkpoints_are_local)


def executor_note(args) -> str:
    """What a study's first progress line adds about where it runs: ``" on the Dask
    scheduler ADDRESS"`` or ``" on a Dask LocalCluster of N worker(s)"`` with ``--executor
    dask``, else nothing."""
    if args.executor != "dask":
        return ""
    if args.scheduler:
        return f" on the Dask scheduler {args.scheduler}"
    return f" on a Dask LocalCluster of {args.workers or os.cpu_count() or 1} worker(s)"


def flag_overrides(args) -> list[str]:
    """The ``section.key=value`` overrides that the common scenario flags stand for
    (``--history`` both history lengths, ``--runs``, ``--seed``, ``--threads``; a flag a
    command lacks or that is unset adds nothing), then the ``--set`` items in order."""
    items = []
    history = getattr(args, "history", None)
    if history is not None:
        items += [f"controller.puck_history={history}", f"controller.robot_history={history}"]
    for flag, key in (("runs", "run.runs"), ("seed", "run.seed"), ("threads", "run.threads")):
        value = getattr(args, flag, None)
        if value is not None:
            items.append(f"{key}={value}")
    return items + list(getattr(args, "overrides", []))


def default_out(prefix: str) -> Path:
    """``lmms-results/<prefix>-<YYYYmmdd-HHMMSS>``: the output directory when ``--out`` is
    not given."""
    return Path("lmms-results") / f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_out_dir(path: Path, flag: str = "--out") -> Path:
    """Fail (ScenarioError) unless ``path`` is a directory or can be created as one and
    written to, so that a command finds out before it simulates; creates nothing. Returns
    ``path``. (The path checks of :func:`check_out`, for commands whose output directory may
    already hold files, such as ``lmms tradeoff``.)"""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ScenarioError(f"{flag} {path}: exists and is not a directory")
    probe = path
    while not probe.exists():  # the nearest existing ancestor must be a writable directory
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ScenarioError(f"{flag} {path}: {probe} is not a directory")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise ScenarioError(f"{flag} {path}: {probe} is not writable")
    return path


def finite_arg(name: str, value: float | None) -> None:
    """Fail (ScenarioError) unless the option ``name``'s ``value`` is ``None`` or finite."""
    if value is not None and not math.isfinite(value):
        raise ScenarioError(f"{name} must be a finite number of seconds, got {value!r}")


def drop_late_events(sc: Scenario, duration: float) -> list[str]:
    """Drop, in place, ``sc``'s schedule events at or after ``duration`` (> 0) seconds;
    return the note telling the user so (none when nothing is dropped)."""
    dropped = [e for e in sc.schedule.events if e.time >= duration]
    if not (dropped and duration > 0):
        return []
    sc.schedule.events = [e for e in sc.schedule.events if e.time < duration]
    return ["schedule events at " + ", ".join(f"{e.time:g} s" for e in dropped)
            + f" fall at or after --duration {duration:g} s and are dropped"]


def say_on_stderr(quiet: bool):
    """A progress-message callable that prints to stderr, or ``None`` when ``quiet``."""
    return None if quiet else (lambda msg: print(msg, file=sys.stderr))


def run_guarded(fn, args) -> int:
    """Run one subcommand and return its exit status: bad input (a scenario error, a missing,
    unreadable or unwritable path: any ``OSError``) prints one line on stderr and gives 2,
    Ctrl-C gives 130."""
    try:
        return fn(args)
    except ScenarioError as err:
        print(f"lmms: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a missing, unreadable or unwritable path (or disk full)
        print(f"lmms: error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lmms: interrupted", file=sys.stderr)
        return 130
