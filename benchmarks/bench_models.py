"""Wall time of the macroscopic (ODE) and the stochastic (SimPy DES) models, side by side.

For each history length H (puck = robot history) and number of tasks K: one
``simulate_ode`` run and one ``simulate_des`` run of the same scenario, in one process, one
after the other (so that a busy machine slows both alike: read the ratio). K = 2 is the
paper's scenario (20 robots, 30 000 s, shares 0.3 / 0.8 / 0.5); K > 2 scales
examples/three_tasks.toml (10 robots and 25 pucks per task at the paper's density, 16 000 s,
one change of the puck shares halfway). Also the DES with 1000 robots (arena and pucks scaled
with N) as before. Prints a table and writes benchmarks/results/bench_models.json. Not part of
the test run.

    python benchmarks/bench_models.py [--histories 10,30,100,200] [--tasks 2,3,5] [--repeats 1]
                                      [--variants]

``--variants`` also times, at K = 2, the mean-field chain with ``coupling="fixed"`` (no
linear-noise estimate: faster, and it switches 6 % / 12 % less at H = 10 / 30) and the rate
equation (``method="rate"``: fast, and far from the DES at H >= 30), the faster options and
what they give up.
"""

import argparse
import json
import statistics
import time
from pathlib import Path


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def scenario(h: int, k: int):
    """The benchmark scenario for history length ``h`` and ``k`` tasks (module docstring)."""
    from lmms.scenario import ProportionChange, Scenario

    sc = Scenario.paper(history=h)
    if k == 2:
        return sc
    sc.tasks.names = [f"t{i}" for i in range(k)]
    sc.tasks.colours = []
    sc.robots.count, sc.pucks.count, sc.arena.area = 10 * k, 25 * k, 157.5 * k
    sc.robots.initial_fractions = [1.0 / k] * k
    first = [float(x) for x in range(1, k + 1)]
    sc.tasks.initial_puck_fractions = [x / sum(first) for x in first]
    sc.schedule.events = [ProportionChange(8000.0, sc.tasks.initial_puck_fractions[::-1])]
    sc.run.duration = 16000.0
    return sc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--histories", default="10,30,100,200")
    ap.add_argument("--tasks", default="2,3,5")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--skip-big", action="store_true", help="leave out the 1000-robot DES")
    ap.add_argument("--variants", action="store_true",
                    help="K = 2: also coupling='fixed' and method='rate'")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "bench_models.json")
    args = ap.parse_args()

    from lmms.models.des import simulate_des
    from lmms.models.ode import simulate_ode

    rows = {}
    extra = "" if not args.variants else f" {'fixed s':>8} {'rate s':>8}"
    print(f"{'K':>2} {'H':>4} {'ODE s':>8} {'DES s':>8} {'ODE/DES':>8}{extra}", flush=True)
    for k in (int(x) for x in args.tasks.split(",")):
        for h in (int(x) for x in args.histories.split(",")):
            sc = scenario(h, k)
            t_ode = _median_time(lambda sc=sc: simulate_ode(sc), args.repeats)
            t_des = _median_time(lambda sc=sc: simulate_des(sc, runs=1, seed=1), args.repeats)
            row = {"ode_s": t_ode, "des_one_run_s": t_des, "ode_over_des": t_ode / t_des}
            line = f"{k:>2} {h:>4} {t_ode:8.2f} {t_des:8.2f} {t_ode / t_des:8.2f}"
            if args.variants and k == 2:
                row["ode_fixed_s"] = _median_time(
                    lambda sc=sc: simulate_ode(sc, coupling="fixed"), args.repeats)
                row["ode_rate_s"] = _median_time(
                    lambda sc=sc: simulate_ode(sc, method="rate"), args.repeats)
                line += f" {row['ode_fixed_s']:8.2f} {row['ode_rate_s']:8.2f}"
            rows[f"K{k}_H{h}"] = row
            print(line, flush=True)
    if not args.skip_big:
        big = scenario(30, 2)
        big.robots.count, big.pucks.count, big.arena.area = 1000, 2500, 315.0 * 50
        rows["des_1000_robots_one_run_s"] = _median_time(
            lambda: simulate_des(big, runs=1, seed=1), 1)
        print(f"DES, 1000 robots, one run: {rows['des_1000_robots_one_run_s']:.2f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
