"""Robot-ticks per second of the robot-parallel driver in a rectangle with and without
obstacles (issue 29: obstacles are found through a grid, so their number should not add to a
robot-tick's cost; the target is at least 0.75 x the empty rectangle's rate).

One environment each, the paper's density (N robots, 2.5 N pucks, a square of 15.75 N m^2),
history length 100, dt = 0.1 s; the obstacles: half discs of 0.5 m radius, half walls 3 m
long and 0.1 m thick at random places and angles (seeded). Both worlds are built, placed and
compiled first; every robot gets a uniform odometer reading in [0, 2 m) (observations spread
over the ticks as in a settled run); then ``--repeats`` rounds, each timing ``--ticks`` ticks
of one world and then of the other (interleaved, so load on a shared machine hits both), and
the median per world. Prints both rates and their ratio; writes JSON (default
``benchmarks/results/bench_arena.json``). Not part of the test run.

    python benchmarks/bench_arena.py [--robots 100000] [--obstacles 1000] [--ticks 20]
        [--repeats 5] [--warmup 5] [--threads 0] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

#: the issue's target: rate with obstacles over rate without
TARGET_RATIO = 0.75


def scenario(n: int, obstacles: int, seed: int = 29):
    """The rectangle of ``n`` robots at the paper's density, with ``obstacles`` of them."""
    import numpy as np

    from lmms.scenario import Scenario, from_dict, to_dict

    side = math.sqrt(15.75 * n)
    d = to_dict(Scenario.paper(history=100))
    d["robots"]["count"] = n
    d["pucks"]["count"] = int(2.5 * n)
    d["run"]["duration"] = 100.0
    d["schedule"]["events"] = []
    g = np.random.default_rng(seed)
    obs = []
    half = 0.5 * side - 3.0
    for k in range(obstacles):
        x, y = g.uniform(-half, half, 2)
        if k % 2 == 0:
            obs.append({"kind": "disc", "x": float(x), "y": float(y), "radius": 0.5})
        else:
            a = g.uniform(0.0, math.pi)
            dx, dy = 1.5 * math.cos(a), 1.5 * math.sin(a)
            obs.append({"kind": "wall", "start": [float(x - dx), float(y - dy)],
                        "end": [float(x + dx), float(y + dy)], "thickness": 0.1})
    d["arena"].update(shape="rectangle", width=side, height=side, obstacles=obs)
    return from_dict(d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=100_000)
    ap.add_argument("--obstacles", type=int, default=1000)
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="CPU threads (0: all cores)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_arena.json"))
    args = ap.parse_args()

    import numpy as np

    from lmms.kernels import runtime
    from lmms.kernels.world import World

    threads = args.threads or os.cpu_count() or 1
    runtime.ensure_init("cpu", threads)
    worlds = {}
    for name, k in (("empty", 0), ("obstacles", args.obstacles)):
        t0 = time.perf_counter()
        sc = scenario(args.robots, k)
        w = World(sc, 1, seed=1, driver="robot", grid_serial=False)
        w.reset()
        st = w.state()
        st["odo"][0, :args.robots] = np.random.default_rng(7).uniform(0.0, 2.0, args.robots)
        w.load_state(st)
        w.compile()
        w.advance(args.warmup)
        worlds[name] = w
        print(f"{name}: built, placed, compiled and warmed up in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    times = {name: [] for name in worlds}
    for _ in range(args.repeats):
        for name, w in worlds.items():
            t0 = time.perf_counter()
            w.advance(args.ticks)
            times[name].append(time.perf_counter() - t0)
    rates = {name: args.robots * args.ticks / statistics.median(t) for name, t in times.items()}
    ratio = rates["obstacles"] / rates["empty"]
    for name, r in rates.items():
        print(f"{name:>9}: {r:,.0f} robot-ticks/s (median of {args.repeats} x {args.ticks} "
              "ticks)")
    print(f"ratio {ratio:.3f} (target >= {TARGET_RATIO})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "robots": args.robots, "obstacles": args.obstacles, "ticks": args.ticks,
        "repeats": args.repeats, "threads": threads, "machine": platform.node(),
        "rates": rates, "ratio": ratio, "seconds": times,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
