"""Robot-ticks per second and memory of the robot-parallel driver at 10^3 ... 10^6 robots.

One environment per size, constant density (the paper's 20 robots and 50 pucks per 315 m^2:
N robots, 2.5 N pucks, 15.75 N m^2), history length 100 (puck = robot), full sensing and
controller, dt = 0.1 s. Per size: build the world, place it (reset; timed, it is the slow
part at 10^6), compile, give every robot a uniform random odometer reading in [0, 2 m) so
that observations are spread over the ticks as in a settled run (after a reset every
odometer is 0 and the whole swarm would observe in the same tick ~7 s later), warm up a few
ticks, then time ``--repeats`` x ``--ticks`` ticks and take the median. Memory: the world's
Taichi fields (``World.nbytes``) and the growth of the process's peak resident set
(``resource.getrusage``'s ``ru_maxrss``) over placing and running that size (sizes run in
ascending order, so each delta is that size's extra peak). Prints one line per size and the
issue's targets, and writes JSON (default ``benchmarks/results/bench_scale.json``). Not part
of the test run.

    python benchmarks/bench_scale.py [--robots 1000,2000,5000,10000,100000,1000000]
        [--runs 1] [--history 100] [--ticks 10] [--repeats 3] [--warmup 5] [--threads 0]
        [--driver robot] [--profile] [--out FILE]

``--runs 1,2`` also times two runs (environments) in one world per size below 200 000
robots (robot-ticks counted over both); ``--profile`` prints each parallel loop's share of a
tick (Taichi's kernel profiler).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

#: The issue's targets.
TARGET_RATE_1E6 = 1e7  # robot-ticks per second at N = 10^6
TARGET_COST_RATIO = 2.0  # ns per robot-tick at 10^6 over that at 10^4
TARGET_BYTES_H100 = 1024  # bytes per robot at history length 100


def maxrss_bytes() -> int:
    """Peak resident set size of this process so far, bytes (Linux reports KiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) * (1 if sys.platform == "darwin" else 1024)


def print_profile(n: int, ticks: int) -> None:
    """Each profiled task's (kernel's parallel loop's) share of the timed ticks, biggest
    first, from Taichi's kernel profiler."""

    from taichi.lang import impl

    rows = {}
    for r in impl.get_runtime().prog.get_kernel_profiler_records():
        rows.setdefault(r.name, [0.0, 0])
        rows[r.name][0] += r.kernel_time
        rows[r.name][1] += 1
    total = sum(v[0] for v in rows.values())
    print(f"profile N={n}: {total / ticks:.3f} ms per tick in {len(rows)} tasks, "
          f"{sum(v[1] for v in rows.values()) / ticks:.1f} launches per tick")
    for name, (ms, cnt) in sorted(rows.items(), key=lambda kv: -kv[1][0]):
        if ms / total >= 0.005 or cnt >= ticks / 2:
            print(f"  {100 * ms / total:5.1f} %  {ms / ticks:8.3f} ms/tick  x{cnt / ticks:4.1f}  "
                  f"{name}")


def bench_one(n: int, runs: int, args) -> dict:
    import numpy as np

    from lmms.kernels.world import World
    from lmms.studies.scale import scale_scenario

    sc = scale_scenario(n, "constant-density", history=args.history, duration=3000.0,
                        runs=runs, threads=args.threads)
    rss0 = maxrss_bytes()
    t0 = time.perf_counter()
    w = World(sc, runs, seed=0, driver=args.driver, specialize=not args.shared)
    try:
        t1 = time.perf_counter()
        w.reset()
        t2 = time.perf_counter()
        w.compile()
        t3 = time.perf_counter()
        g = np.random.default_rng(1)
        w.load_state({"odo": g.uniform(0.0, sc.controller.observation_distance,
                                       (runs, n)).astype(np.float32)})
        w.advance(args.warmup)
        t4 = time.perf_counter()
        rates = []
        if args.profile:
            import taichi as ti
            ti.profiler.clear_kernel_profiler_info()
        for _ in range(args.repeats):
            a = time.perf_counter()
            w.advance(args.ticks)
            rates.append(runs * n * args.ticks / (time.perf_counter() - a))
        if args.profile:
            print_profile(n, args.repeats * args.ticks)
        nbytes = w.nbytes()
        m = w.metrics()
        obs_per_tick = float(m["obs"].sum()) / (args.warmup + args.ticks * args.repeats) / runs
    finally:
        w.close()
    rate = statistics.median(rates)
    return {
        "robots": n, "runs": runs, "pucks": sc.pucks.count, "area_m2": sc.arena.area,
        "robot_grid_cells": w.RG * w.RG, "puck_grid_cells": w.G * w.G,
        "build_seconds": t1 - t0, "reset_seconds": t2 - t1, "compile_seconds": t3 - t2,
        "warmup_seconds": t4 - t3,
        "robot_ticks_per_second_median": rate,
        "robot_ticks_per_second_all": rates,
        "ns_per_robot_tick": 1e9 / rate,
        "observations_per_tick": obs_per_tick,
        "nbytes": nbytes, "bytes_per_robot": nbytes / (n * runs),
        "maxrss_delta_bytes": maxrss_bytes() - rss0, "maxrss_bytes": maxrss_bytes(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="1000,2000,5000,10000,100000,1000000")
    ap.add_argument("--runs", default="1",
                    help="comma-separated runs (environments of one world) per size, e.g. 1,2; "
                         "sizes from 200 000 robots up always run once")
    ap.add_argument("--history", type=int, default=100)
    ap.add_argument("--ticks", type=int, default=10, help="ticks per timed repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=5, help="ticks after compile, untimed")
    ap.add_argument("--threads", type=int, default=0, help="0: all cores")
    ap.add_argument("--driver", choices=("robot", "env"), default="robot")
    ap.add_argument("--profile", action="store_true",
                    help="Taichi's kernel profiler: print each parallel loop's share of the "
                         "timed ticks (slows every launch; rates then mean little)")
    ap.add_argument("--shared", action="store_true",
                    help="time the shared kernels (numbers read at run time, size classes) "
                    "instead of the specialised ones long runs get (lmms.runner."
                    "SPECIALIZE_MIN_ROBOT_TICKS)")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "bench_scale.json")
    args = ap.parse_args()

    from lmms import __version__
    from lmms.kernels.runtime import ensure_init
    from lmms.studies.scale import parse_robots, runs_for

    sizes = parse_robots(args.robots)
    # (the keyword only when asked for: the same script then times older checkouts too)
    ensure_init("cpu", args.threads, **({"profile": True} if args.profile else {}))
    t_all = time.perf_counter()
    out = {
        "benchmark": "bench_scale", "version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, "
                   f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB",
        "threads": args.threads or os.cpu_count(), "driver": args.driver,
        "history": args.history, "density": "20 robots, 50 pucks per 315 m^2",
        "dt": 0.1, "ticks_per_repeat": args.ticks, "repeats": args.repeats,
        "warmup_ticks": args.warmup, "sizes": [],
    }
    runs_list = sorted({int(v) for v in args.runs.split(",") if v.strip()})
    plan = [(n, r) for n in sizes for r in sorted({runs_for(n, r) for r in runs_list})]
    for n, runs in plan:
        r = bench_one(n, runs, args)
        out["sizes"].append(r)
        print(f"N={n:>8,} x{runs}: {r['robot_ticks_per_second_median']:>12,.0f} robot-ticks/s "
              f"({r['ns_per_robot_tick']:6.0f} ns/robot-tick), {r['bytes_per_robot']:5.0f} "
              f"B/robot of fields, peak RSS +{r['maxrss_delta_bytes'] / 2**20:7.0f} MiB; "
              f"reset {r['reset_seconds']:.1f} s, compile {r['compile_seconds']:.1f} s",
              flush=True)
    out["total_seconds"] = time.perf_counter() - t_all
    by_n = {r["robots"]: r for r in out["sizes"] if r["runs"] == 1}
    targets = {}
    if 10**6 in by_n:
        v = by_n[10**6]["robot_ticks_per_second_median"]
        targets["rate_1e6"] = {"want": f">= {TARGET_RATE_1E6:.0e} robot-ticks/s", "got": v,
                               "met": v >= TARGET_RATE_1E6}
    if 10**6 in by_n and 10**4 in by_n:
        v = by_n[10**6]["ns_per_robot_tick"] / by_n[10**4]["ns_per_robot_tick"]
        targets["cost_ratio_1e6_1e4"] = {"want": f"<= {TARGET_COST_RATIO:g}", "got": v,
                                         "met": v <= TARGET_COST_RATIO}
    if args.history == 100:
        v = max(r["bytes_per_robot"] for r in out["sizes"])
        targets["bytes_per_robot_h100"] = {"want": f"<= {TARGET_BYTES_H100}", "got": v,
                                           "met": v <= TARGET_BYTES_H100}
    out["targets"] = targets
    for k, t in targets.items():
        print(f"target {k}: want {t['want']}, got {t['got']:,.3g}: "
              f"{'met' if t['met'] else 'NOT met'}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"-> {args.out} ({out['total_seconds']:.0f} s in all)")


if __name__ == "__main__":
    main()
