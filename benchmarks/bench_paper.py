"""Env-ticks per second of the env-parallel driver on the paper setup.

E = 120 environments (4 history lengths x 30 runs, as `lmms reproduce` batches them),
N = 20 robots, P = 50 pucks, dt = 0.1 s, full sensing and controller. Two figures:

- ``world``: one World in this process (Taichi threads = ``--threads``), stepping only;
- ``batch``: the runner's ``simulate_batch`` as ``lmms reproduce`` calls it (the environments
  split over ``--threads`` spawned single-threaded worker processes), ``--batch-seconds`` of
  simulated time, stepping time as the runner reports it (compile and start-up excluded).

Prints the figures and writes them as JSON (default benchmarks/results/bench_paper.json).
Not part of the test run.

    python benchmarks/bench_paper.py [--ticks 3000] [--repeats 3] [--threads 0]
                                     [--batch-seconds 3000] [--out FILE]
"""

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000, help="ticks per timed repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="0: all cores")
    ap.add_argument("--envs", type=int, default=120)
    ap.add_argument("--batch-seconds", type=float, default=3000.0,
                    help="simulated seconds of the batch measurement (0: skip it)")
    ap.add_argument("--shared", action="store_true",
                    help="time the shared kernels (numbers read at run time, size classes) "
                    "instead of the specialised ones long runs get (lmms.runner."
                    "SPECIALIZE_MIN_ROBOT_TICKS)")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "bench_paper.json")
    args = ap.parse_args()

    import numpy as np

    from lmms import __version__
    from lmms.kernels.runtime import ensure_init
    from lmms.kernels.world import World
    from lmms.scenario import Scenario

    ensure_init("cpu", args.threads)
    sc = Scenario.paper(history=10)
    hist = np.repeat([10, 30, 50, 100], args.envs // 4 + 1)[: args.envs]
    w = World(sc, args.envs, seed=0, puck_histories=hist, robot_histories=hist,
              specialize=not args.shared)
    w.reset()
    t0 = time.perf_counter()
    w.advance(1)
    compile_s = time.perf_counter() - t0
    w.advance(2000)  # leave the initial transient (empty histories)
    rates = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        w.advance(args.ticks)
        dt = time.perf_counter() - t0
        rates.append(args.envs * args.ticks / dt)
    w.close()
    med = statistics.median(rates)
    batch = None
    if args.batch_seconds > 0:
        from lmms.runner import simulate_batch

        bs = Scenario.paper(history=10)
        bs.run.duration = args.batch_seconds
        bs.schedule.events = []
        bs.run.runs = args.envs // 4
        bs.run.threads = args.threads
        res = simulate_batch(bs, [(h, h) for h in (10, 30, 50, 100)], progress=False)
        batch = {k: res[0].meta[k] for k in ("env_ticks_per_second", "step_seconds",
                                              "wall_seconds", "processes", "threads")}
    out = {
        "benchmark": "bench_paper",
        "version": __version__,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "threads": args.threads or os.cpu_count(),
        "envs": args.envs, "robots": sc.robots.count, "pucks": sc.pucks.count,
        "dt": sc.run.dt, "ticks_per_repeat": args.ticks,
        "env_ticks_per_second_median": med,
        "env_ticks_per_second_all": rates,
        "robot_ticks_per_second_median": med * sc.robots.count,
        "ns_per_robot_tick": 1e9 / (med * sc.robots.count),
        "first_launch_seconds": compile_s,
        "paper_study_seconds_estimate": 120 * 300000 / med,
        "batch": batch,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{med:,.0f} env-ticks/s (median of {args.repeats}; {out['ns_per_robot_tick']:.0f} "
          f"ns per robot-tick; paper study ~{out['paper_study_seconds_estimate']:.0f} s) "
          f"-> {args.out}")
    if batch is not None:
        print(f"batch: {batch['env_ticks_per_second']:,.0f} env-ticks/s in "
              f"{batch['processes']} process(es) (paper study stepping "
              f"~{120 * 300000 / batch['env_ticks_per_second']:.0f} s)")


if __name__ == "__main__":
    main()
