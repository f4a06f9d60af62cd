"""A decision function of your own, at all three levels of model (issue 10).

    python examples/custom_rule.py            # 10 runs x 12 000 s, about a minute or two
    python examples/custom_rule.py --quick    # 4 runs x 6 000 s

The rule below leaves with probability sqrt(surplus) * (1 - T) - steeper than the paper's
(R - T)(1 - T) for small surpluses. It is registered once under a name; ``controller.rule``
then picks it at every level: the DES and the ODE call the function, the embodied kernels
tabulate it exactly on every share their histories can show (lmms.rule.share_grid) and look
it up, so nothing is recompiled. The script prints each level's settled red share per phase
of the paper's schedule (shortened to three phases) and the target.
"""

from __future__ import annotations

import sys

import numpy as np

from lmms import Scenario, metrics, rule
from lmms.models.des import simulate_des
from lmms.models.ode import simulate_ode
from lmms.runner import simulate


def sqrt_surplus(robot_share, target_share):
    """Leave with probability sqrt(R - T) (1 - T) when R > T, else 0 (numpy arrays in, out)."""
    r = np.asarray(robot_share, dtype=float)
    t = np.asarray(target_share, dtype=float)
    return np.where(r > t, np.sqrt(np.clip(r - t, 0.0, 1.0)) * (1.0 - t), 0.0)


def main() -> None:
    quick = "--quick" in sys.argv
    rule.register_rule("sqrt-surplus", sqrt_surplus)
    sc = Scenario.paper(history=10)
    sc.controller.rule = "sqrt-surplus"
    duration = 6000.0 if quick else 12000.0
    sc.run.duration = duration
    sc.run.runs = 4 if quick else 10
    for ev, t in zip(sc.schedule.events, (duration / 3, 2 * duration / 3), strict=True):
        ev.time = t
    results = {"embodied": simulate(sc, progress=False), "des": simulate_des(sc),
               "ode": simulate_ode(sc)}
    print(f"rule {sc.controller.rule!r}, H = 10: settled red share per phase (last quarter)")
    targets = [tg[0] for _, _, tg in metrics.phases(sc)]
    print("target   " + "  ".join(f"{x:.3f}" for x in targets))
    for name, res in results.items():
        st = metrics.phase_stats(res)
        print(f"{name:9s}" + "  ".join(f"{s['robot_fraction_mean']['red']:.3f}" for s in st)
              + f"   ({metrics.switches_per_robot_hour(res):.1f} switches per robot-hour)")


if __name__ == "__main__":
    main()
