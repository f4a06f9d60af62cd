"""The ODE level's entry point, :func:`simulate_ode`: the options checked, the model run and
its step series turned into a :class:`~lmms.result.Result` at the sample times (one code
path for every method and number of tasks)."""

from __future__ import annotations

import time

import numpy as np

from lmms.models.common import (
    ObservationModel,
    puck_fractions_at,
    sample_times,
    single_threaded_blas,
    window_starts,
)
from lmms.models.ode.chain_k import run_chain_k
from lmms.models.ode.events import Mark, alive_at, expected_totals, share_at
from lmms.models.ode.options import check_ode_scenario, check_rate_events, resolve_options
from lmms.models.ode.rate import rate, rate_k
from lmms.models.ode.run import run_chain
from lmms.models.ode.tasks import MeanFieldK
from lmms.result import Result
from lmms.scenario import Scenario


def simulate_ode(sc: Scenario, *, obs_model: ObservationModel | None = None,
                 method: str = "mean-field", closure: str | None = None,
                 coupling: str | None = None) -> Result:
    """Expected time course of the division of labour for scenario ``sc`` (one "run"); the
    models are derived in docs/explanation/mean-field.md.

    ``obs_model``: observation statistics (default :meth:`ObservationModel.from_scenario`,
    the same as the DES); only the means matter (``interval_cv`` is ignored).
    ``method`` (:data:`~lmms.models.ode.options.METHODS`): ``"mean-field"`` (the master
    equation over one robot's task and history contents; default, it agrees better with the
    DES) or ``"rate"`` (the rate equation with binomially sampled, window-averaged
    histories). ``closure`` and ``coupling`` (mean-field only; ``None``: the default for the
    number of tasks, :func:`~lmms.models.ode.options.resolve_options`): two tasks take
    ``closure="slots"`` (the expected colour of every ring-buffer slot) and ``coupling="lna"``
    (the spread of the others' red count from the chain's linear-noise estimate) or
    ``"fixed"`` (a total fixed at ``N n``); K > 2 tasks the own-count chain's ``"urn"`` and
    ``"fixed"``. Any other value is refused with one line, at every K.

    Returns a :class:`Result` with ``R = 1``: ``robot_fraction`` the expected shares (of the
    alive robots), ``switches`` the expected number of switches per window (all alive
    robots; comparable with the paper's Fig. 2), ``observations`` / ``pucks_seen`` /
    ``robots_seen`` the expected totals, ``collected`` zeros, ``alive`` the expected alive
    count (``int64`` while every count is certain). ``meta``: ``level="ode"``, ``method``
    (``"mean-field-own"`` / ``"rate-marginal"`` for K > 2), ``wall_seconds``,
    ``observation_model`` (of the initial swarm); mean-field: ``closure``, ``coupling``;
    mean-field with the slot closure also ``others_kappa`` (the spread used; 0 for the
    fixed total; per task at K > 2) and ``others_drift_inflation`` (the robot history's extra
    spread used, 1 for none), at K = 2 ``others_kappa_lna`` (the linear-noise estimate, or
    None: the fixed coupling, or its response runs left out because the settle run decays
    too slowly for it to be kept, :data:`~lmms.models.ode.lna.LNA_SKIP_DECAY`) and
    ``others_settle_decay`` (that decay per span of the two histories; None for the fixed
    coupling).

    Agreement with the DES on the paper scenario (20 robots, 30 000 s; DES 30 runs, seed 7;
    mean-field with the default ``coupling="lna"``, in brackets ``"fixed"``):

    ======  ==========================  =========================================
    H       RMS of mean red share       switches per robot-hour
            mean-field / rate           DES / mean-field (fixed) / rate
    ======  ==========================  =========================================
    10      0.015 / 0.022               12.9 / 12.8 (12.1) / 20.9
    30      0.017 / 0.101               5.56 / 5.62 (4.96) / 9.91
    100     0.052 / 0.249               2.76 / 2.58 (2.58) / 4.35
    ======  ==========================  =========================================

    (The DES mean of 30 runs has a standard error of 0.014-0.022, so an RMS near that is
    agreement within noise. At H = 100 the linear-noise spread is above binomial and the
    fixed total is kept.) Cost: ``benchmarks/bench_models.py`` (ODE and DES side by side).
    """
    check_ode_scenario(sc)
    closure, coupling = resolve_options(sc, method, closure, coupling)
    if method == "rate":
        check_rate_events(sc)
    om = obs_model or ObservationModel.from_scenario(sc)
    t_wall = time.perf_counter()
    k = sc.n_tasks
    marks: list[Mark] = []
    meta: dict = {"method": method}
    if k == 2 and method == "mean-field":
        with single_threaded_blas():
            tg, ng, cg, marks, kappa = run_chain(sc, om, coupling)
        xg = np.stack([ng, 1.0 - ng], axis=1)
        meta.update(closure=closure, coupling=coupling, others_kappa=kappa[0],
                    others_kappa_lna=kappa[1], others_drift_inflation=kappa[2],
                    others_settle_decay=kappa[3])
    elif k == 2:
        tg, ng, cg = rate(sc, om)
        xg = np.stack([ng, 1.0 - ng], axis=1)
    elif method == "mean-field" and closure == "slots":
        with single_threaded_blas():
            tg, xg, cg, marks, spread = run_chain_k(sc, om, coupling)
        meta.update(method="mean-field-own", closure=closure, coupling=coupling,
                    others_kappa=spread[0], others_drift_inflation=spread[1])
    elif method == "mean-field":
        with single_threaded_blas():
            tg, xg, cg = MeanFieldK(sc, om).run()
        meta.update(method="mean-field-own", closure=closure, coupling=coupling)
    else:
        tg, xg, cg = rate_k(sc, om)
        meta.update(method="rate-marginal")
    return _result(sc, om, tg, xg, cg, marks, meta, t_wall)


def _result(sc: Scenario, om: ObservationModel, tg: np.ndarray, xg: np.ndarray,
            cg: np.ndarray, marks: list[Mark], meta: dict, t_wall: float) -> Result:
    """The :class:`Result` of a model's step series: times ``tg`` (s), shares ``xg`` ``(T,
    K)``, cumulative expected switches ``cg``, the swarm events' marks; shares at the sample
    times (piecewise between events), switches per window, the expected alive count and
    totals."""
    times = sample_times(sc)
    wst = window_starts(sc)
    n, k = sc.robots.count, sc.n_tasks
    frac = np.empty((1, len(times), k))
    frac[0, :, 0] = share_at(times, tg, xg[:, 0], marks)
    if k == 2:
        frac[0, :, 0] = np.clip(frac[0, :, 0], 0.0, 1.0)
        frac[0, :, 1] = 1.0 - frac[0, :, 0]
    else:
        frac[0, :, 0] = share_at(times, tg, xg[:, 0], marks, [m.shares[0] for m in marks])
        for j in range(1, k):
            frac[0, :, j] = share_at(times, tg, xg[:, j], marks, [m.shares[j] for m in marks])
        np.clip(frac, 0.0, 1.0, out=frac)
    edges = np.append(wst, wst[-1] + sc.run.switch_window) if len(wst) else np.zeros(1)
    cum = np.interp(edges, tg, cg)
    switches = np.diff(cum)[None, :] if len(wst) else np.zeros((1, 0))
    if marks:
        alive = alive_at(times, n, marks)
        frac[0, alive[0] <= 0, :] = 0.0      # no robot: shares 0, as embodied
        n_obs, n_pucks, n_robots = expected_totals(sc, om, marks)
    else:
        alive = np.full((1, len(times)), n, dtype=np.int64)
        n_obs = n * sc.run.duration / om.interval_mean
        n_pucks = n_obs * om.pucks_mean
        n_robots = n_obs * (om.robots_mean if n > 1 else 0.0)
    return Result(
        scenario=sc, times=times, robot_fraction=frac,
        puck_fraction=puck_fractions_at(sc, times)[None].copy(), alive=alive,
        collected=np.zeros((1, len(times), k)), window_starts=wst, switches=switches,
        observations=np.array([n_obs]), pucks_seen=np.array([n_pucks]),
        robots_seen=np.array([n_robots]),
        meta={"level": "ode", "seed": None, **meta,
              "wall_seconds": time.perf_counter() - t_wall,
              "observation_model": om.as_dict()})
