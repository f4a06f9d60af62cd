"""Input that cannot break lmms (issue 12, item 4): hypothesis feeds random and mutated
scenario TOML and random command lines, and every one must either be accepted or refused with
a :class:`~lmms.scenario.ScenarioError` / exit status 2 and ONE line: never another exception,
a traceback, or a file written for a refused command.

The command lines run in this process (``lmms.cli.main``) with the simulators stubbed at their
entry points (:func:`lmms.runner.simulate_batch` after the resource guard, the DES and the
ODE): everything up to the first simulated tick is the real code: parsing, validation, the
output checks and the memory guard. Real simulations from the command line are in
test_cli.py; one subprocess check here runs the real entry point end to end.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lmms import runner
from lmms.cli import build_parser, main
from lmms.models import des, ode
from lmms.resources import check_fits
from lmms.result import Result
from lmms.scenario import (
    AddRobots,
    FailRobots,
    ModelConfig,
    ProportionChange,
    Scenario,
    ScenarioError,
    SetPuckCount,
    apply_overrides,
    dumps_toml,
    from_dict,
    load_scenario,
    loads_toml,
    validate,
)

ROOT = Path(__file__).resolve().parents[1]
FUZZ = settings(max_examples=250, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])


def _events_scenario() -> Scenario:
    sc = Scenario.paper(12)
    sc.run.duration = 3000.0
    sc.schedule.events = [ProportionChange(500.0, [0.6, 0.4]),
                          FailRobots(1000.0, count=3, task="green", mode="remove"),
                          AddRobots(1500.0, 4, task="red"), SetPuckCount(2000.0, 70)]
    sc.model = ModelConfig(interval_mean=7.0, pucks_mean=1.2)
    return validate(sc)


BASES = [dumps_toml(Scenario.paper()), (ROOT / "examples" / "failure.toml").read_text("utf-8"),
         dumps_toml(_events_scenario())]


def one_line(text: str) -> bool:
    """True when ``text`` (a message) is exactly one non-empty line by every line-break rule
    Python knows (``str.splitlines``: also \\r, \\v, \\f, \\x1c-\\x1e, \\x85, U+2028/9)."""
    lines = text.strip("\n").splitlines()
    return len(lines) == 1 and lines[0].strip() != ""


def accepted_or_refused(load) -> Scenario | None:
    """Call ``load()``: a valid scenario must survive a TOML round trip; a refusal must be a
    one-line ScenarioError. Any other exception fails the test (it propagates)."""
    try:
        sc = load()
    except ScenarioError as err:
        assert one_line(str(err)), repr(str(err))
        return None
    assert isinstance(sc, Scenario)
    assert loads_toml(dumps_toml(sc)) == sc
    return sc


# -- scenario text ----------------------------------------------------------------------------

_VALUES = st.one_of(
    st.integers(-(2**70), 2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda x: "nan" if math.isnan(x) else ("inf" if x == math.inf else
                                              "-inf" if x == -math.inf else repr(x))),
    st.sampled_from([
        "nan", "-nan", "+inf", "-inf", "1e308", "1e309", "-0.0", "0", "-1", "1", "2", "0.5",
        "true", "false", '""', '" "', '"red"', '"random"', '"stop"', "'remove'", "[]",
        "[1, 2]", "[0.3, 0.7]", "[0.5, 0.5, 0.0]", "[1.0, -0.0]", '["a", "b"]', '["a", "a"]',
        '["", "b"]', "[[1]]", "{}", "{ count = 5 }", "{ count = 0 }", "{ fraction = 0.5 }",
        "{ fraction = 2.0 }", "{ fraction = 0.5, count = 1 }", '{ count = 2, task = "blue" }',
        '{ count = 1, mode = "explode" }', "{ count = 100000 }", "1979-05-27T07:32:00Z",
        "07:32:00", "1979-05-27", "0x7fffffff", "0o777", "0b1", "1_000", "9" * 40,
        '"""a\nb"""', '"a\\u2028b"', '"\\u0000"', '"\\ud800"', "'\\x'", '"é😀"', "[1, \"a\"]",
    ]),
    st.text(max_size=12).map(json.dumps),
)
_KEYS = st.one_of(
    st.sampled_from(["count", "area", "puck_history", "time", "fail", "add", "pucks",
                     "puck_fractions", "duration", "runs", "names", "interval_mean", "x",
                     '"a.b"', '"a\\nb"', '"\\u2028"', "é", '"\\u0085"', "count.x", "1"]),
    st.text(min_size=1, max_size=8).map(json.dumps),
)
_LINES = st.one_of(
    st.sampled_from(["[robots]", "[nope]", "[[schedule.events]]", "[schedule]", "[model]",
                     "[run", "= 3", "time = 5.0", "events = []", "[robots.extra]",
                     "[[robots]]", "schedule = 3", "[tasks]\nnames = [\"a\"]", "\x00", "\ufeff",
                     "[[schedule.events]]\ntime = 10.0\nadd = { count = 2 }",
                     "[[schedule.events]]\ntime = 1e9\npucks = { count = 5 }"]),
    st.text(max_size=30),
)


@st.composite
def mutated_text(draw) -> str:
    """A base scenario text with 1-5 random edits: deleted, duplicated or inserted lines,
    values and keys replaced, section headers renamed."""
    lines = draw(st.sampled_from(BASES)).split("\n")
    for _ in range(draw(st.integers(1, 5))):
        i = draw(st.integers(0, max(0, len(lines) - 1)))
        op = draw(st.sampled_from(["delete", "value", "value", "value", "key", "key",
                                   "insert", "dup", "header"]))
        line = lines[i] if lines else ""
        if op == "delete" and lines:
            del lines[i]
        elif op == "value" and " = " in line:
            lines[i] = line.split(" = ", 1)[0] + " = " + draw(_VALUES)
        elif op == "key" and " = " in line:
            lines[i] = draw(_KEYS) + " = " + line.split(" = ", 1)[1]
        elif op == "insert":
            lines.insert(i, draw(_LINES))
        elif op == "dup" and lines:
            lines.insert(i, line)
        elif op == "header" and line.startswith("["):
            lines[i] = "[" + draw(st.sampled_from(["arena", "robot", "run.x", "model",
                                                   "schedule.events", "é", '"a b"'])) + "]"
    return "\n".join(lines)


@FUZZ
@given(mutated_text())
def test_mutated_scenario_text_is_accepted_or_refused_in_one_line(text):
    accepted_or_refused(lambda: loads_toml(text, "fuzz.toml"))


@FUZZ
@given(mutated_text(), st.lists(st.tuples(st.integers(0, 10**6), st.binary(max_size=8)),
                                max_size=3), st.booleans())
def test_mutated_scenario_files_with_binary_bytes(tmp_path_factory, text, splices, bom):
    raw = bytearray(("\ufeff" if bom else "").encode() + text.encode("utf-8", "surrogatepass"))
    for pos, chunk in splices:
        p = pos % (len(raw) + 1)
        raw[p:p] = chunk
    f = tmp_path_factory.mktemp("toml") / "fuzz.toml"
    f.write_bytes(bytes(raw))
    accepted_or_refused(lambda: load_scenario(f))


_PLAIN = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**66), 2**66),
              st.floats(allow_nan=True), st.text(max_size=6)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)


@FUZZ
@given(st.dictionaries(st.sampled_from(["arena", "robots", "pucks", "tasks", "sensors",
                                        "controller", "schedule", "run", "model", "other"]),
                       st.one_of(_PLAIN, st.dictionaries(
                           st.sampled_from(["count", "area", "events", "names", "runs",
                                            "interval_mean", "duration", "x"]), _PLAIN,
                           max_size=3)),
                       max_size=4))
def test_random_plain_data_is_accepted_or_refused_in_one_line(d):
    accepted_or_refused(lambda: from_dict(d))


@FUZZ
@given(st.lists(st.one_of(
    st.tuples(st.sampled_from(["robots.count", "run.runs", "run.duration", "tasks.names",
                               "run.backend", "schedule.events", "model.pucks_mean",
                               "arena.area", "robots", "nope.x", "run.", ".x", "run.dt",
                               "controller.grasp_any_type"]),
              _VALUES).map(lambda kv: f"{kv[0]}={kv[1]}"),
    st.text(max_size=10)), max_size=3))
def test_random_overrides_are_accepted_or_refused_in_one_line(items):
    accepted_or_refused(lambda: apply_overrides(Scenario.paper(), items))


# -- command lines ------------------------------------------------------------------------------


class Reached(BaseException):
    """Raised by the stubbed simulators: the command got through every check to the work."""


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    """Every subcommand of the ``lmms`` parser, from the parser itself (so new ones are
    fuzzed without editing this file)."""
    ap = build_parser()
    action = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


SUBCOMMANDS = _subcommands()

#: Option values that keep a command small when it is valid (workers: no process pools).
_SMALL = {"runs": ["1", "2"], "duration": ["150", "10", "300"], "workers": ["1"],
          "threads": ["1", "2"], "robots": ["20", "5", "20,30"], "histories": ["10", "1:3"],
          "calibration_runs": ["1"], "calibration_duration": ["20"], "des_runs": ["1"],
          "points": ["2", "3"], "history": ["1", "10"], "seed": ["0", "7"]}
_BAD_INT = ["-1", "0", "x", "", "1.5", "1e3", "99999999999999999999", "-2147483649", " 7",
            "0x10", "٣"]
_BAD_FLOAT = ["nan", "inf", "-inf", "-1", "0", "1e400", "1e-300", "abc", "", "-0", "1_0",
              "5e-324"]
_BAD_TEXT = ["", ",", "0", "-5", "a,b", "20,20", "1:0", "5:1", "1:200:0", "1e9",
             "20,99999999999", "nan", "1,2,3,4,5,6,7,8,9,10,11,12", "é", "\x00", "1:5:-1"]
_JUNK = ["--nope", "-z", "---", "-", "--runs=", "--seed=-1", "--history=abc", "é", "--=",
         "-h-", "--set", "x=1"]


class Files:
    """Paths the fuzzed commands may name: valid and broken scenarios and result directories,
    binary files, directories, missing paths (all under one temporary folder)."""

    def __init__(self, root: Path):
        self.root = root
        small = Scenario.paper()
        small.run.duration = 60.0
        small.run.runs = 1
        small.schedule.events = []
        f = {}
        f["scenario"] = root / "small.toml"
        f["scenario"].write_text(dumps_toml(small))
        f["events"] = root / "events.toml"
        f["events"].write_text(dumps_toml(_events_scenario()))
        f["broken"] = root / "broken.toml"
        f["broken"].write_text("[robots]\ncount = 'many'\n")
        f["syntax"] = root / "syntax.toml"
        f["syntax"].write_text("[robots\ncount = 3\n")
        f["binary"] = root / "binary.toml"
        f["binary"].write_bytes(b"\xff\xfe\x00\x81[run]\x00")
        f["empty"] = root / "empty.toml"
        f["empty"].write_text("")
        f["dir"] = root / "a-dir"
        f["dir"].mkdir()
        f["result"] = root / "result"
        _result(small).save(f["result"])
        for name, damage in (("bad-meta", ("meta.json", b"{nope")),
                             ("bad-csv", ("timeseries.csv", b"run,time\n1,2,3\n")),
                             ("bad-csv-bytes", ("switches.csv", b"\xff\xfe\x00")),
                             ("bad-scenario", ("scenario.toml", b"[robots]\ncount = -1\n"))):
            d = root / name
            _result(small).save(d)
            (d / damage[0]).write_bytes(damage[1])
        f["no-csv"] = root / "no-csv"
        _result(small).save(f["no-csv"])
        (f["no-csv"] / "observations.csv").unlink()
        f["missing"] = root / "missing" / "nothing.toml"
        self.inputs = [*f.values(), f["result"], f["scenario"]]
        self.count = 0

    def fresh_out(self) -> Path:
        """A new output path that does not exist yet."""
        self.count += 1
        return self.root / "out" / f"o{self.count}"

    def outs(self) -> list[Path]:
        """Output paths: a fresh one (most often), an existing file, a directory, a path
        under a file, a result directory."""
        return [self.fresh_out()] * 4 + [self.root / "small.toml", self.root / "a-dir",
                                         self.root / "small.toml" / "x", self.root / "result"]


def _result(sc: Scenario) -> Result:
    """A small synthetic Result of ``sc`` (1 run), to give ``lmms plot`` something to read."""
    s, w, k = int(sc.run.duration / sc.run.sample_interval) + 1, 1, sc.n_tasks
    return Result(scenario=sc, times=np.arange(s) * sc.run.sample_interval,
                  robot_fraction=np.full((1, s, k), 0.5), puck_fraction=np.full((1, s, k), 0.5),
                  alive=np.full((1, s), sc.robots.count), collected=np.zeros((1, s, k), int),
                  window_starts=np.zeros(w), switches=np.zeros((1, w), int),
                  observations=np.ones(1, int), pucks_seen=np.ones(1, int),
                  robots_seen=np.ones(1, int), meta={"level": "embodied"})


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The fuzzing folder (also the working directory, so default output directories land
    in it) with the simulators stubbed: a command that passes every check raises
    :class:`Reached` at the first simulation instead of running it."""
    root = tmp_path_factory.mktemp("cli-fuzz")
    fs = Files(root)

    def batch(sc, histories, **kw):
        check_fits(sc, histories, runner.choose_driver(sc, len(histories) * sc.run.runs))
        raise Reached

    def level(*a, **kw):
        raise Reached

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "simulate_batch", batch)
        mp.setattr(des, "simulate_des", level)
        mp.setattr(ode, "simulate_ode", level)
        mp.chdir(root)
        yield fs


def _values(action: argparse.Action, files: Files, bad: bool):
    """Values for one option or positional: a small valid one, or (``bad``) one of the
    wrong type or out of range (options without small valid values always get those)."""
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        good = [str(c) for c in action.choices if str(c) != "gpu"]  # no CUDA probing
        return st.sampled_from(["nope", "", "CPU", "gpu"] if bad else good)
    if action.dest == "out":
        return st.sampled_from(files.outs())
    if action.type is Path:
        return st.sampled_from(files.inputs)
    if action.dest == "overrides":
        return st.one_of(st.sampled_from(["robots.count=5", "run.duration=10.0", "x",
                                          "run.runs=1", "pucks.count=1e999",
                                          "controller.puck_history=100000000",
                                          "tasks.names=['a','a']", "run.backend=tpu",
                                          "run.threads=99999999999", "run.dt=1e-9",
                                          "robots.count=100000", "arena.area=1e30",
                                          "arena.area=40.0", "pucks.count=5",
                                          "run.sample_interval=5.0", "run.driver=robot"]),
                         st.text(max_size=8))
    small = _SMALL.get(action.dest, [])
    wrong = {int: _BAD_INT, float: _BAD_FLOAT}.get(action.type, _BAD_TEXT)
    return st.sampled_from(wrong if bad or not small else small)


@st.composite
def command_line(draw, name: str, files: Files) -> list[str]:
    """A random argument list for subcommand ``name``: each of its options with probability
    1/3 (a small valid value, or a wrong one a quarter of the time), its positionals often,
    a junk token rarely; the size caps (``_SMALL``) go first where an option exists, so a
    valid command stays small."""
    parser = SUBCOMMANDS[name]
    argv: list[str] = []
    drawn = set()
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction) or not a.option_strings:
            continue
        if not a.required and draw(st.integers(0, 2)):  # each option with probability 1/3
            continue
        drawn.add(a.dest)
        flag = draw(st.sampled_from(a.option_strings))
        if a.nargs == 0:
            argv.append(flag)
        else:
            bad = draw(st.integers(0, 3)) == 0  # a quarter of the values are wrong
            argv += [flag, str(draw(_values(a, files, bad)))]
    for a in parser._actions:
        if not a.option_strings and draw(st.integers(0, 3)):
            n = 1 if a.nargs in (None, "?") else draw(st.integers(1, 2))
            argv += [str(draw(_values(a, files, True))) for _ in range(n)]
    if draw(st.integers(0, 5)) == 0:
        argv.insert(draw(st.integers(0, len(argv))), draw(st.sampled_from(_JUNK)))
    caps = []
    for a in parser._actions:
        if a.option_strings and a.dest in _SMALL and a.dest not in drawn:
            caps += [a.option_strings[-1], _SMALL[a.dest][0]]
    return [name, *caps, *argv]


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root`` with its size and modification time (ns)."""
    out = {}
    for dirpath, _dirs, names in os.walk(root):
        for n in names:
            p = os.path.join(dirpath, n)
            st_ = os.stat(p)
            out[p] = (st_.st_size, st_.st_mtime_ns)
        out[dirpath] = (-1, 0)
    return out


def run_cli(argv: list[str]) -> tuple[object, str, str]:
    """``lmms.cli.main(argv)`` in this process: (exit status or "reached", stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc: object = main(argv)
        except SystemExit as e:  # argparse: --help, --version, usage errors
            rc = 0 if e.code is None else e.code
        except Reached:
            rc = "reached"
    return rc, out.getvalue(), err.getvalue()


def check_command(argv: list[str], files: Files) -> object:
    """Run one command line; a refusal (2) must be one line with no traceback and leave the
    fuzzing folder as it was; anything else must be 0 or reach a simulation."""
    before = _snapshot(files.root)
    rc, out, err = run_cli(argv)
    assert "Traceback" not in err, (argv, err)
    assert rc in (0, 2, "reached"), (argv, rc, err)
    if rc == 2:
        assert one_line(err), (argv, err)
        assert ": error: " in err, (argv, err)
        assert _snapshot(files.root) == before, (argv, "wrote files on exit 2")
    return rc


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_random_command_lines_exit_0_or_2_with_one_line(files, name):
    outcomes = []

    @settings(max_examples=60, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def fuzz(data):
        argv = data.draw(command_line(name, files))
        outcomes.append(check_command(argv, files))

    fuzz()
    assert 2 in outcomes  # the generator does reach the refusals


@pytest.mark.parametrize("argv", [
    [], ["nope"], ["--nope"], ["run", "--runs"], ["run", "--runs", "x"],
    ["run", "--duration", "nan"], ["run", "--history", "100000000"],
    ["run", "--set", "run.threads=99999999999"], ["run", "--set", "run.dt=1e-7"],
    ["run", "--set", "run.duration=1e12", "--set", "run.sample_interval=1e11",
     "--set", "run.switch_window=1e11"],
    ["scale", "--robots", "20,20"], ["scale", "--robots", "2000000000"],
    ["reproduce", "--histories", "10,100000000"], ["run", "--set", "arena.area=1e308"],
    ["reproduce", "--duration", "inf"], ["plot", "missing"], ["calibrate", "--out", "a-dir"],
    ["tradeoff", "--ratios", "nan"], ["compare", "--robots", "0"],
    ["plot", "bad-meta"], ["plot", "bad-csv-bytes"],
    ["scale", "--robots", "20", "--out", "small.toml"],
    ["compare", "--out", "small.toml/x"], ["tradeoff", "--out", "small.toml"],
])
def test_known_mistakes_exit_2_with_one_line(files, argv):
    assert check_command(argv, files) == 2, argv


@pytest.mark.parametrize("argv", [["--version"], ["run", "--help"], ["plot", "result"]])
def test_help_version_and_a_plot_exit_0(files, argv):
    assert check_command(argv, files) == 0


def test_the_real_command_refuses_an_oversized_world_in_one_line(tmp_path):
    """End to end, in a subprocess: the resource guard before any allocation."""
    p = subprocess.run([sys.executable, "-m", "lmms.cli", "run", "--history", "100000000",
                        "--duration", "600", "--quiet", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 2 and one_line(p.stderr) and "Traceback" not in p.stderr, p.stderr
    assert list(tmp_path.iterdir()) == []
