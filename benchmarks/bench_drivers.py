"""Where the robot-parallel driver overtakes the env-parallel one: the table behind
``lmms.runner.AUTO_ROBOT_DRIVER_N`` (issue 17).

For each swarm size N and run count R, both drivers simulate the same constant-density
scenario (the paper's 20 robots and 50 pucks per 315 m^2, history 30) through
:func:`lmms.runner.simulate`, exactly as ``lmms run``/``lmms scale`` would (all cores: with
R >= 2 runs and enough work the runs are split over single-threaded worker processes, with
either driver). The figure compared is robot-ticks per second of *stepping*
(``Result.meta["robot_ticks_per_second"]``, compile and start-up excluded); the wall time,
which includes them, is printed beside it. Drivers alternate within each repeat, so a busy
machine slows both alike; the median of ``--repeats`` is reported. With R >= 2 the robot
driver is also run with its split over worker processes forced on and off ("split" and "one"
columns: wall seconds, start-up included), the table behind
``lmms.runner.SPLIT_MIN_ROBOT_TICKS``. Prints a table and writes
JSON (default ``benchmarks/results/bench_drivers.json``). Not part of the test run.

    python benchmarks/bench_drivers.py [--robots 500,1000,1500,2000,3000] [--runs 1,2]
        [--duration 100] [--repeats 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")


def measure(n: int, runs: int, driver: str, duration: float, split: bool | None = None
            ) -> dict:
    """One simulation of ``runs`` runs of an ``n``-robot swarm with ``driver``; its rates.
    ``split`` True / False forces the robot driver's split over worker processes on / off
    (by setting ``runner.SPLIT_MIN_ROBOT_TICKS`` for this call); None keeps the runner's
    own choice."""
    from lmms import runner
    from lmms.studies.scale import scale_scenario

    saved = runner.SPLIT_MIN_ROBOT_TICKS
    if split is not None:
        runner.SPLIT_MIN_ROBOT_TICKS = 0 if split else 1 << 62

    sc = scale_scenario(n, "constant-density", history=30, duration=duration, runs=runs,
                        driver=driver)
    t = time.perf_counter()
    try:
        res = runner.simulate(sc, runs=runs, seed=0, threads=0, progress=False)
    finally:
        runner.SPLIT_MIN_ROBOT_TICKS = saved
    return {"wall_s": time.perf_counter() - t,
            "robot_ticks_per_s": float(res.meta["robot_ticks_per_second"]),
            "processes": int(res.meta["processes"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="500,1000,1500,2000,3000")
    ap.add_argument("--runs", default="1,2")
    ap.add_argument("--duration", type=float, default=100.0, help="simulated s per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", default="env,robot,split,one",
                    help="which of env, robot (the runner's choice), split, one to run")
    ap.add_argument("--out", default="benchmarks/results/bench_drivers.json")
    args = ap.parse_args()
    sizes = [int(x) for x in args.robots.split(",")]
    run_counts = [int(x) for x in args.runs.split(",")]
    rows = []
    print(f"{'robots':>7} {'runs':>4} | {'env Mrt/s':>9} {'robot Mrt/s':>11} {'robot/env':>9} | "
          f"{'env wall':>8} {'robot wall':>10} | procs env/robot | "
          f"{'split wall':>10} {'one wall':>8}", flush=True)
    for n in sizes:
        for r in run_counts:
            variants = {"env": ("env", None), "robot": ("robot", None)}
            if r >= 2:
                variants.update({"split": ("robot", True), "one": ("robot", False)})
            variants = {k: v for k, v in variants.items() if k in args.variants.split(",")}
            got: dict[str, list[dict]] = {v: [] for v in variants}
            for _ in range(args.repeats):
                for v, (d, split) in variants.items():
                    got[v].append(measure(n, r, d, args.duration, split))
            med = {d: {k: statistics.median(x[k] for x in got[d])
                       for k in ("wall_s", "robot_ticks_per_s")} for d in got}
            flat = {f"{d}_{k}": v for d in med for k, v in med[d].items()}
            row = {"robots": n, "runs": r, **flat, "samples": got,
                   **{f"{v}_processes": got[v][0]["processes"] for v in got}}
            rows.append(row)
            nan = {"robot_ticks_per_s": float("nan"), "wall_s": float("nan")}
            env, rob = med.get("env", nan), med.get("robot", nan)
            ratio = rob["robot_ticks_per_s"] / env["robot_ticks_per_s"]
            print(f"{n:>7} {r:>4} | {env['robot_ticks_per_s'] / 1e6:>9.2f} "
                  f"{rob['robot_ticks_per_s'] / 1e6:>11.2f} {ratio:>9.2f} | "
                  f"{env['wall_s']:>7.1f}s {rob['wall_s']:>9.1f}s | "
                  f"{row.get('env_processes', '-')}/{row.get('robot_processes', '-')} | "
                  + (f"{med['split']['wall_s']:>9.1f}s {med['one']['wall_s']:>7.1f}s"
                     if "split" in med else ""), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"),
                               "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                           "load": os.getloadavg()},
                               "duration": args.duration, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
