"""Wall time of the stochastic (SimPy DES) and macroscopic (ODE) models.

Issue targets (2-core machine): DES, paper setup, one run of 30 000 s in <= 0.5 s; DES,
1 000 robots (arena and pucks scaled with N) x 30 000 s in <= 15 s; ODE < 1 s. Prints the
medians and writes benchmarks/results/bench_models.json. Not part of the test run.

    python benchmarks/bench_models.py [--repeats 3]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "bench_models.json")
    args = ap.parse_args()

    from lmms.models.des import simulate_des
    from lmms.models.ode import simulate_ode
    from lmms.scenario import Scenario

    rows = {}
    for h in (10, 100):
        sc = Scenario.paper(history=h)
        rows[f"des_paper_H{h}_one_run_s"] = _median_time(
            lambda sc=sc: simulate_des(sc, runs=1, seed=1), args.repeats)
    big = Scenario.paper(history=30)
    big.robots.count, big.pucks.count, big.arena.area = 1000, 2500, 315.0 * 50
    rows["des_1000_robots_one_run_s"] = _median_time(
        lambda: simulate_des(big, runs=1, seed=1), 1)
    for h in (10, 30, 100):
        for method in ("mean-field", "rate"):
            sc = Scenario.paper(history=h)
            rows[f"ode_{method}_H{h}_s"] = _median_time(
                lambda sc=sc, m=method: simulate_ode(sc, method=m), args.repeats)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2) + "\n")
    for k, v in rows.items():
        print(f"{k:32s} {v:8.3f}")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
