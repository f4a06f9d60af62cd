r"""Macroscopic models: the expected share of robots on each task, without simulating robots.

After Lerman, Jones, Galstyan & Mataric (IJRR 2006), for the well-mixed world of
:mod:`lmms.models.des` (same :class:`~lmms.models.common.ObservationModel`: a robot observes
every ``tau = interval_mean`` seconds on average, sees Poisson(``mu_p``) pucks and
Poisson(``mu_r``) other robots per observation, colours i.i.d. with the current shares).

Derivation
----------
Let ``n(t)`` be the expected share of the ``N`` robots foraging red. A robot observes at rate
``eps = 1/tau``; after an observation a red robot leaves red with probability ``f_RG(h)`` and a
green one leaves green with ``f_GR(h)``, both given by the rule of Eq. 1-2 (:mod:`lmms.rule`) for
its history contents ``h``. Hence, exactly,

    dn/dt = eps * [ (1 - n) <f_GR>_green  -  n <f_RG>_red ],

where ``<.>_red`` averages over the histories *of the robots currently on red*, and the expected
number of switches per second is ``N eps [(1 - n) <f_GR>_green + n <f_RG>_red]``. The two
methods differ in how they close these averages.

``method="rate"`` - the rate equation of Lerman et al.
    Each decision is taken as if the histories were drawn afresh: the puck history holds ``L_p``
    entries, each red with probability ``pbar(t)``, the mean red *puck* share over the window the
    history spans, ``[t - T_p, t]`` with ``T_p = H_p tau / mu_p`` (H_p entries at mu_p per
    observation); the robot history holds ``L_r`` entries, each red with the mean red *robot*
    share ``rbar(t)`` over ``[t - T_r, t]``, ``T_r = H_r tau / mu_r``. A robot never sees itself,
    so a red robot sees red with ``(N rbar - 1)/(N - 1)`` and a green one with
    ``N rbar/(N - 1)`` (clipped to [0, 1]). Then

        <f_RG> = sum_{k_r, k_p} Bin(k_r; L_r, r_red) Bin(k_p; L_p, pbar) f_RG(k_r/L_r, k_p/L_p)

    and likewise ``<f_GR>`` (with the own-colour shares ``1 - k/L``). At the start the histories
    fill up: ``L = min(H, mu t / tau)`` (expected entries seen so far), the windows are
    ``[0, t]`` until they reach ``T``, and a non-integer ``L`` is handled by linear
    interpolation between ``floor(L)`` and ``ceil(L)``. ``rbar`` needs ``n`` in the past - a
    delay equation. The state is augmented with ``C(t) = int_0^t n``, so that
    ``rbar = (C(t) - C(t - T_r)) / T_r``, and integrated by the method of steps: ``solve_ivp``
    (RK45) on consecutive segments no longer than ``T_r``, the delayed ``C`` read from the
    dense output of the segments already solved. A third state integrates the switch flux.

    Approximations: a robot's state and history are treated as independent, and successive
    decisions as independent draws. In the DES a robot's consecutive decisions share almost the
    whole history, and a robot that has just switched holds a history that argued for the
    switch, i.e. against switching back. The rate equation therefore over-predicts switching
    (DESIGN.md: ~2x) and the overshoot after a change. Also: boxcar windows, binomial contents
    of fixed length (the number of entries in a window is really random), self-exclusion only in
    the mean.

``method="mean-field"`` - master equation for one robot (default)
    Keeps exactly the correlation the rate equation drops. The state of one robot is
    ``(s, k_p, k_r)``: task, red entries in the puck history (0..H_p), red entries in the robot
    history (0..H_r); ``P[s, k_p, k_r](t)`` is its distribution (``2 (H_p+1)(H_r+1)`` numbers;
    all robots are exchangeable, so it is also the population's). One observation maps ``P`` by

    1. puck pushes: ``m ~ Poisson(mu_p)`` entries, each red w.p. ``p(t)`` (current schedule);
    2. robot pushes: ``m ~ Poisson(mu_r)`` entries, each red w.p. ``(N n - 1 + kappa (1 -
       n))/(N - 1)`` for a red robot and ``(N n - kappa n)/(N - 1)`` for a green one, ``n =
       sum P[red]`` (``kappa``: the spread of the others' red count, approximation (b)) - the
       model is nonlinear through this mean-field coupling;
    3. the decision: mass ``P[s, k_p, k_r] f_s(k_r, k_p)`` moves to the other task (the switch
       count of the step is ``N`` times the total moved).

    A push into a full ring buffer of ``H`` entries holding ``k`` red adds an entry red w.p.
    ``q`` and drops the *oldest*. A chain over ``k`` alone cannot know the oldest entry's
    colour; the closure (``closure=``, :data:`CLOSURES`):

    - ``"slots"`` (default; issue 11). Besides ``P`` the chain carries, per history, the
      expected colour of every ring-buffer slot, ``V[s, k, i] = E[slot i red; task s, count
      k]`` (slot 0 the newest; marginal over the other history's count: ``2 (H+1) H``
      numbers). A push drops slot ``H - 1``, red w.p. ``d = V[s, k, H-1] / P[s, k]``, and
      shifts the slots; given the dropped colour ``x`` the kept slots' means become ``m_i +
      (d - x) delta_i``, ``delta_i = m_i (1 - m_i) / sum_j m_j (1 - m_j)`` (the first-order
      conditioning of independent slots with means ``m_i`` on their count: the closure). That
      keeps every slot's expectation exact over the two branches, so without decisions the
      mean content is a ring buffer's, a boxcar over the last ``H`` pushes (to ~1e-4 of an
      entry: ``d`` is clipped to [0, 1] where the closure's slot means leave it, near the
      all-red and all-green cells). A decision moves each cell's slot profile with its mass
      (slot colours taken independent of the other history's count given ``(s, k)``).
      Schedule changes need no special treatment: the slots pushed before a change carry the
      old share. Why it matters for switching: a robot in a cell where the rule tells it to
      leave got there through its recent entries; a ring buffer drops the older, calmer ones
      first and keeps the new ones ``H`` pushes, so the excursion persists and the robot
      leaves; the urn drops a random entry, as likely a new one, so the excursion erodes at
      once and the robot often stays. The slot profile of a (task, count) cell carries this:
      the robots still on a task in a leave-favouring cell are mostly ones that arrived
      recently, so their oldest slots are calm. Measured, switches per robot-hour of one robot
      in a steady well-mixed world (plain model, paper rates, 30 % red pucks, robot share
      fixed): ring-buffer Monte Carlo / slot chain / urn chain 12.25 / 12.11 / 10.13 for H =
      10, 4.92 / 4.85 / 4.01 for H = 30, 1.71 / 1.69 / 1.39 for H = 100; the DES with
      *random-replacement* histories instead of ring buffers drops from 12.9 / 5.59 / 2.74 to
      10.3 / 4.27 / 1.65 (paper scenario; the urn chain: 9.98 / 4.09 / 2.17), which is how the
      diagnosis was checked. The Poisson(``mu``) pushes of one observation are taken as
      ``K = ceil(mu)`` sub-steps of none, one or two successive pushes, with the Poisson
      probability of none and the mean ``mu / K`` (:func:`_slot_pushes`; the count's variance
      is ~0.8 ``mu``); ``_mean_field(..., exact_poisson=True)`` mixes ``m = 0..M`` successive
      pushes with the Poisson weights instead, ~3x slower, with 0.2 / 0.5 / 1.3 % fewer
      switches at H = 30 / 10 / 100 and shares within 0.01. With the task-conditional repeat chain
      each new entry repeats the newest slot's colour w.p. ``c' =`` :func:`urn_repeat` ``(c)``
      (its content then spreads like the DES's ring buffer, within 1 %, as the urn's does).
    - ``"urn"`` (the chain before issue 11, for comparison): the content is treated as
      exchangeable, the dropped entry red w.p. ``k/H``. One push is the tridiagonal ``A(q) =
      A0 + q A1``; ``Poisson(mu)`` pushes are ``M(q) = sum_m pi_m A(q)^m``, a polynomial in
      ``q`` whose coefficients are computed once (:func:`_push_poly`). ``Bin(H, q)`` is
      stationary, but each entry lives a geometric number of pushes instead of exactly ``H``,
      so the mean after a change relaxes exponentially; a *FIFO-aware drift* corrects the
      mean: the oldest entry is red w.p. ``q_old`` (the share a span ago), so ``P(dropped red |
      k) = d_k = rho k / (rho k + H - k)`` (:func:`_drop_red`, ``rho`` the odds ratio of
      ``q_old`` to the window mean), applied as a first-order split before the urn push
      (mass moves ``k -> k -+ 1`` w.p. ``mu |d_k - k/H|``; ``exact_pushes=True`` puts ``d_k``
      in every push, the reference). The order of the entries is lost: the urn chain switches
      15-25 % less than the ring buffers it stands for (above); with the robot coupling of
      (b) below the paper scenario's urn chain is 20-25 % under the DES.

    Time: the chain advances in fixed steps of ``tau``, all robots observing together - an exact
    discrete-time Markov chain per observation, and the same as forward Euler with step ``tau``
    of the continuous-time master equation ``dP/dt = eps (T - I) P``. In the DES the observation
    clocks drift apart (gamma intervals), which spreads a schedule change over a few ``tau``:
    negligible next to the relaxation times (hundreds of seconds). Outputs at the sample times
    and window edges are linear interpolations between steps.

    Approximations: (a) the history closure: the slot closure carries one first moment per
    slot and cell, not the order of the entries; it is exact for H = 1 (tests/test_des.py
    checks the fixed point and switch rate against the DES) and in the steady well-mixed
    world above leaves 1-2 % of the ring buffers' switching rate (the urn: 15-25 %);
    (b) mean-field closure: robot colours use the expected share ``n`` rather than the
    fluctuating ``N``-robot one and robots are independent given ``n``. Two finite-``N``
    terms are carried (``coupling="lna"``, the default with the slot closure; issue 11):
    *the observer's own task*: for exchangeable robots ``E[R | red] = N n + Var(R) / (N
    n)``, so a red observer sees ``N n - 1 + kappa (1 - n)`` red others and a green one ``N
    n - kappa n``, ``kappa = Var(R) / (N n (1 - n))``; and *the others' drift*: the robot
    history's entries are correlated through the red count's autocovariance over the
    history's span, which spreads its count by :meth:`_Lna.drift_inflation` (folded with
    the calibrated spatial correlation into the repeat chain, ``c = chain_repeat(F_sp F_drift,
    H)``). Both come from the chain itself, a linear-noise estimate (:func:`lna_kappa`):
    each robot's task autocorrelation and its response to the field, ``Var(R) = N n (1 - n)
    mean(S / |1 - chi|^2)``. It matches the DES (20 robots, constant shares, H = 10: 0.59
    against 0.54 +- 0.02, ``tests/test_ode.py``; in the compare runs 0.50 / 0.45 / 0.29 at
    H = 10 / 30 / 100 against the DES's 0.50 / 0.47 / 0.33 in their first phase): the robots
    regulate their count (``kappa < 1``), so a robot's task says less about the others' than
    the fixed total ``N n`` (``kappa = 0``, ``coupling="fixed"``, the chain before) and more
    than independence (``kappa = 1``). ``kappa`` and the drift are estimated once, for the
    initial swarm at the initial shares, and kept through the schedule's events (the DES's
    ``kappa`` changes by phase within a few hundredths). Where it is
    above 1 (the plain model at H >= 50: 1.16 at 50, 2.24 at 100, where the DES runs
    oscillate) the red count has an amplified collective mode whose covariance with a
    robot's task changes sign over a period, which a per-task offset cannot carry (measured,
    plain H = 100: kappa 0.5 / 1 / 2.24 move the RMS against the DES from 0.052 to 0.083 /
    0.11 / 0.18): the chain then keeps the fixed total, without the drift term
    (``meta["others_kappa"]`` is the value used, ``"others_kappa_lna"`` the estimate).
    Measured against the DES (switches per robot-hour): paper scenario, plain, 30 runs, H =
    10 / 30: 12.80 / 5.62 vs 12.89 / 5.56 (fixed total 12.06 / 4.96); steady, calibrated, H
    = 30: 20 robots 3.10 vs 3.36 (fixed 2.74), 200 robots 3.36 vs 3.61. What is left (5-8 %
    under the DES, calibrated): about 3-4 points from the repeat chain's handling (without
    the repeats 2.27 vs 2.39 with 20 robots, 2.50 vs 2.58 with 200), and with 20 robots
    finite-N terms beyond these two (the others' count is correlated with the observer's
    history, not only with its task).
    (c) filling: while a history is not full every robot is taken to hold the expected number
    of entries ``min(H, round(j mu))`` after ``j`` observations (the DES spreads it, Poisson);
    (d) the sub-steps' count of pushes (above); Poisson tails below 1e-10 are cut (weights
    renormalised) and grid cells with less than 1e-13 of the mass at the edge of the occupied
    window are dropped (mass renormalised); on grids of more than 1000 cells per task (H ~ 30
    and up) the chain runs in float32 and drops cells below 1e-9 (results move by ~1e-6).

    Cost: the grid is kept only where it carries mass (a window around the occupied ``k``
    values, ~70 x 70 for H = 100), numpy's OpenBLAS is held to one thread for the small
    products (:func:`~lmms.models.common.single_threaded_blas`). The slot closure costs
    ``2 K`` pushes of ~40 array operations per history and observation (``2 (H+1) H`` slot
    numbers per history besides the grid): 6-10x the urn closure's few matrix products;
    the linear-noise estimate of (b) adds a float64 run over 5 history spans and three
    response runs of a few hundred (H = 10-30) to ~2000 (H = 100) observations: 1.5-3x the
    run itself (numbers in ``simulate_ode``'s docstring).

Schedule events (mean-field method)
    ``puck_fractions`` events change the puck share ``p(t)`` as before. The swarm events act on
    the state distribution between two steps: after the last step at or before the event's
    :func:`~lmms.models.common.event_apply_time` (the embodied tick), so a sample at that
    instant still has the state before it, as at the other levels.

    - *Cohorts.* The chain's history-length bookkeeping (approximation (c)) assumes that all
      robots have seen the same number of entries. New robots start with empty histories, so
      the state is a set of cohorts - the initial robots, then one per ``add`` event - each a
      distribution over ``(s, k_p, k_r)`` with its own fill level (expected entries seen since
      it joined) and an expected number of robots. All cohorts observe the same world: the
      robot colours come from the red share of *all* alive robots, ``n = sum_c N_c n_c /
      sum_c N_c``. This is exact bookkeeping for approximation (c), not a new approximation.
    - ``fail`` (uniform among the alive robots, of ``task`` if given): without a task every
      state loses the same fraction of its mass (each cohort's ``N_c`` shrinks, its
      distribution is unchanged); with one, the task's states of every cohort lose the
      fraction ``F / (N n_task)`` of their mass, ``F`` the expected number of failures.
      "stop" and "remove" are the same here: a stopped robot is dark to every camera.
    - ``add``: a new cohort of ``count`` robots with all its mass at ``k_p = k_r = 0``, on
      ``task`` (or split 1/K per task for ``"random"``, the embodied level's uniform draw).
    - ``pucks``: the new puck count (shares kept).

    After each, the entry rates are rescaled to the new densities
    (:func:`~lmms.models.common.density_scaled`): ``mu_p`` with the puck count, ``mu_r`` with
    ``N - 1`` other alive robots, and the push operators, Poisson weights and history spans
    with them. Entries already in a history keep their colour (the robots that failed remain
    in their peers' robot histories until pushed out, as in the DES and the embodied world):
    the slot closure carries them in the slots as they are (a new cohort's slots start
    empty, a failure takes the same fraction of a cell's slot profile as of its mass); the
    urn closure's FIFO-aware drift uses the current span (a history spanning an event has a
    span in between: small, transient).

    The alive count ``N`` is the *expected* number of alive robots. The embodied and DES counts
    are integers: ``alive - how_many(alive)`` for a failure of all robots, which is certain
    as long as no earlier failure was restricted to a task, and the ODE reproduces it exactly
    then (``Result.alive`` is ``int64`` when every count is a whole number). A failure of one
    task takes a random number of robots (however many are on it then): the ODE takes
    ``F = E[how_many(X)]`` with ``X ~ Binomial(N, n_task)``, the number on that task under the
    mean-field closure (robots independent given the share; ``F = N n_task`` exactly for
    ``fraction = 1``), and a non-integer ``N`` interpolates between its two neighbouring
    integers (:func:`expected_failures`). ``Result.robot_fraction`` is the red share of the
    expected alive robots, comparable with the mean over runs of the other levels' share over
    their alive robots (``lmms compare``), and both shares are 0 while no robot is alive.
    The expected switch count and sightings use the expected alive count.

    What this gives up: the share is an expectation over a swarm whose size may be random
    (after a task failure), so runs with few robots left (where the share of one robot is
    large) are averaged as if the swarm had its expected size; and the observation interval is
    kept (the embodied robots avoid each other less in a thinner swarm).

    ``method="rate"`` refuses swarm events: it draws every robot's histories afresh from one
    window-averaged share and cannot hold robots whose histories have different ages.

Task-conditional model
    With ``[model]`` ``pucks_other_rate``, ``pucks_own_extra``, ``robots_own_bias``
    (:mod:`lmms.models.common`), each task's rows get their own puck operator: the entries per
    observation and the recorded red share of a robot on that task at each step's puck share
    (for the urn closure also its own FIFO span and drift), and the robot shares seen weight
    the own task by the bias. Correlated entries: the slot closure repeats the newest slot
    w.p. ``c'`` (above), the urn closure pushes clumps of one colour (:func:`_clump_push`),
    both with ``c' =`` :func:`urn_repeat` ``(c)`` (the robot history's ``c`` includes the
    others' drift, approximation (b)). The K-task chain takes the own type's
    recorded share and the biased robot shares the same way (one entry rate for all tasks,
    urn clumps). Without those fields the chain is exactly the plain one.

Noisy sensing
    ``sensors.camera_detect_probability`` thins the counts through the observation model
    (:mod:`lmms.models.common`); ``sensors.camera_misclassify_probability`` ``m`` maps every
    red share a robot records - pucks, and the beacons seen by a red and by a green robot -
    through ``q -> q (1 - m) + (1 - q) m`` (:func:`~lmms.models.common.observed_share`), in
    both methods; the slots and the urn's FIFO-aware drop hold the mapped shares of the past.

More than two tasks
    ``tasks.names`` with K > 2: the state above grows as H^(2(K-1)), so ``method="mean-field"``
    is an own-count chain (per task s, the robots on s over their own colour's puck and
    robot counts) with a split closure for where a leaver goes and with which counts
    (:class:`_MeanFieldK`, section "K > 2 tasks: the mean-field chain over the own type's
    counts" below), and ``method="rate"`` the rate equation with per-type binomial marginals
    (:class:`_RateRHSK`). Both refuse swarm events. Task weights and any registered decision
    function (:mod:`lmms.rule`) apply at every K; for K = 2 the tables above take them. The
    own-count chain shares none of the K = 2 push code and keeps the urn closure (without the
    FIFO-aware drift): the slot closure is not carried over, so at K > 2 the ODE still
    switches ~20 % less than the DES (carrying a slot profile of the own colour per task
    would be the way; a leaver's profile on the task it joins needs the split closure too).

Which agrees better with the DES: on the paper scenario (20 robots, 30 000 s, 30 DES runs)
the mean-field method, for every history length (numbers in ``simulate_ode``'s docstring); it
is therefore the default.
"""

from __future__ import annotations

import copy
import math
import time
from bisect import bisect_right
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import gammaln
from scipy.stats import poisson

from lmms import rule
from lmms.models.common import (
    ObservationModel,
    chain_inflation,
    chain_repeat,
    check_scenario,
    density_scaled,
    event_apply_time,
    initial_red_count,
    initial_task_counts,
    misclassify_probability,
    observed_share,
    observed_shares,
    puck_fractions_at,
    red_share_mean,
    rule_kwargs,
    sample_times,
    schedule_phases,
    single_threaded_blas,
    swarm_events,
    window_starts,
)
from lmms.result import Result
from lmms.scenario import (
    EVENT_ACTIONS,
    RANDOM_TASK,
    AddRobots,
    Event,
    FailRobots,
    Scenario,
    SetPuckCount,
)

METHODS = ("mean-field", "rate")
#: History closures of the mean-field chain (module docstring): ``"slots"`` (default) carries
#: the expected colour of every ring-buffer slot, ``"urn"`` drops a random entry (plus the
#: FIFO-aware drift of the mean; the closure before issue 11's switching-rate fix).
CLOSURES = ("slots", "urn")

#: Mass below which a grid cell at the edge of the occupied window is dropped (mean-field).
_TOL = 1e-13
#: On large grids (more than 1000 cells per task) the mean-field model computes in float32 and
#: drops edge cells below this mass instead (its rounding noise is ~1e-9): results move by
#: ~1e-6 and H = 100 runs ~1.5x faster.
_TOL32 = 1e-9
#: Slot closure: the most entries one sub-step pushes on average (:func:`_slot_pushes`).
_SUB_MEAN = 1.0
#: How the chain takes the observer's own task out of the robots it sees
#: (:data:`COUPLINGS`; module docstring, approximation (b)).
COUPLINGS = ("lna", "fixed")
#: Linear-noise estimate of the others' spread: the field perturbation (share of robots) and
#: the response runs' stop rule (the task autocorrelation and the response both below this
#: share of their start / peak) and longest run (observations).
_LNA_DELTA = 1e-3
_LNA_STOP = 0.03
_LNA_MAX = 4000
#: ... and how long the chain settles first, in spans of the two histories together.
_LNA_SETTLE = 5.0


def simulate_ode(sc: Scenario, *, obs_model: ObservationModel | None = None,
                 method: str = "mean-field", closure: str = "slots",
                 coupling: str | None = None) -> Result:
    """Expected time course of the division of labour for scenario ``sc`` (one "run").

    ``obs_model``: observation statistics (default :meth:`ObservationModel.from_scenario`,
    the same as the DES); only the means matter here (``interval_cv`` is ignored).
    ``method``: ``"mean-field"`` (master equation over one robot's task and history contents;
    default, it agrees better with the DES) or ``"rate"`` (the rate equation with binomially
    sampled, window-averaged histories). ``closure`` (mean-field, K = 2): ``"slots"`` (the
    expected colour of every ring-buffer slot; default) or ``"urn"`` (the chain before issue
    11, number for number). ``coupling`` (mean-field, K = 2; :data:`COUPLINGS`): how a
    robot's own task is taken out of the robots it sees - ``"lna"`` (default with the slot
    closure) with the spread of the others' red count and its drift from the chain's
    linear-noise estimate (:func:`lna_kappa`), ``"fixed"`` (default with the urn closure; the
    slot chain before, number for number) with a total fixed at ``N n``. See the module
    docstring (approximation (b)) for the derivations.

    Returns a :class:`Result` with ``R = 1``: ``robot_fraction`` the expected shares (of the
    alive robots), ``switches`` the expected number of switches per window (all alive robots;
    comparable with the paper's Fig. 2), ``observations`` / ``pucks_seen`` / ``robots_seen``
    the expected totals, ``collected`` zeros, ``alive`` the expected alive count (``N`` until a
    ``fail`` or ``add`` event; ``int64`` while every count is certain, see "Schedule events"
    in the module docstring). ``meta``: ``level="ode"``, ``method``, ``wall_seconds``,
    ``observation_model`` (of the initial swarm); mean-field: ``closure``,
    ``others_kappa`` (the spread used; 0 for the fixed total), ``others_kappa_lna`` (the
    linear-noise estimate, or None) and ``others_drift_inflation`` (the robot history's
    extra spread used, 1 for none).

    Measured (2-core dev machine, shared with other jobs; ``simulate_ode(Scenario.paper(H))``,
    30 000 s): slots 2.0 / 3.2 / 10.0 s for H = 10 / 30 / 100 under load 2 (with
    ``coupling="fixed"`` 1.9 / 2.7 / 4.4 s; the linear-noise estimate is the difference), urn
    0.2 / 0.6 / 1.7 s under load 5-7 (0.15 / 0.27 / 0.85 quieter); rate 0.5-1.1 s.

    Agreement with the DES on the paper scenario (20 robots, 30 000 s; DES 30 runs, seed 7;
    slots: the default ``coupling="lna"``, in brackets ``"fixed"``):

    ======  ==================================  =========================================
    H       RMS of mean red share               switches per robot-hour
            slots / urn / rate                  DES / slots (fixed) / urn / rate
    ======  ==================================  =========================================
    10      0.015 / 0.015 / 0.022               12.9 / 12.8 (12.1) / 9.98 / 20.9
    30      0.017 / 0.016 / 0.101               5.56 / 5.62 (4.96) / 4.09 / 9.91
    100     0.052 / 0.052 / 0.249               2.76 / 2.58 (2.58) / 2.18 / 4.35
    ======  ==================================  =========================================

    (The DES mean of 30 runs itself has a standard error of 0.014-0.022, so an RMS near that
    is agreement within noise. At H = 100 the linear-noise spread is above binomial and the
    fixed total is kept, approximation (b).) Steady shares, 500 robots, 30 % red (slots
    measured with the fixed total): DES 0.336 / 0.324 for H = 10 / 30, slots 0.332 /
    0.321, urn 0.339 / 0.327, rate 0.315 / 0.297; at H = 100 the DES's
    division of labour oscillates with a growing amplitude (0.12-0.57 by 30 000 s), the slot
    chain's too (0.20-0.41), the urn's hardly (0.30-0.33).
        """
    check_ode_scenario(sc)
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
    if sc.n_tasks > 2:
        return _simulate_k(sc, obs_model, method)
    if method == "rate" and swarm_events(sc):
        k, ev = swarm_events(sc)[0]
        raise ValueError(
            f"schedule.events[{k}] ({EVENT_ACTIONS[type(ev)]} at t = {ev.time!r} s): "
            "method='rate' draws every robot's histories afresh from the shares and cannot "
            "hold robots with histories of different ages; use method='mean-field'")
    om = obs_model or ObservationModel.from_scenario(sc)
    t_wall = time.perf_counter()
    times = sample_times(sc)
    wst = window_starts(sc)
    n = sc.robots.count
    marks: list[_Mark] = []
    if method == "mean-field":
        with single_threaded_blas():
            tg, ng, cg, marks, kappa = _run_chain(sc, om, closure=closure,
                                                  coupling=coupling)
    else:
        tg, ng, cg = _rate(sc, om)
        kappa = None
    frac_red = np.clip(_red_at(times, tg, ng, marks), 0.0, 1.0)
    edges = np.append(wst, wst[-1] + sc.run.switch_window) if len(wst) else np.zeros(1)
    cum = np.interp(edges, tg, cg)
    switches = np.diff(cum)[None, :] if len(wst) else np.zeros((1, 0))

    s_count = len(times)
    robot_fraction = np.empty((1, s_count, 2))
    robot_fraction[0, :, 0] = frac_red
    robot_fraction[0, :, 1] = 1.0 - frac_red
    if marks:
        alive = _alive_at(times, n, marks)
        robot_fraction[0, alive[0] <= 0, :] = 0.0     # no robot: shares 0, as embodied
        n_obs, n_pucks, n_robots = _expected_totals(sc, om, marks)
    else:
        alive = np.full((1, s_count), n, dtype=np.int64)
        n_obs = n * sc.run.duration / om.interval_mean
        n_pucks = n_obs * om.pucks_mean
        n_robots = n_obs * (om.robots_mean if n > 1 else 0.0)
    return Result(
        scenario=sc,
        times=times,
        robot_fraction=robot_fraction,
        puck_fraction=puck_fractions_at(sc, times)[None].copy(),
        alive=alive,
        collected=np.zeros((1, s_count, 2)),
        window_starts=wst,
        switches=switches,
        observations=np.array([n_obs]),
        pucks_seen=np.array([n_pucks]),
        robots_seen=np.array([n_robots]),
        meta={"level": "ode", "method": method, "seed": None,
              "wall_seconds": time.perf_counter() - t_wall,
              "observation_model": om.as_dict(),
              **({} if kappa is None else {"closure": closure, "others_kappa": kappa[0],
                                           "others_kappa_lna": kappa[1],
                                           "others_drift_inflation": kappa[2]})},
    )


def _red_at(times: np.ndarray, tg: np.ndarray, ng: np.ndarray, marks: list[_Mark]
            ) -> np.ndarray:
    """Red share at the sample ``times`` (s): linear interpolation between the chain's steps
    ``(tg, ng)``, piecewise between swarm events. A sample at an event's time still has the
    state before it (as in the embodied and DES levels); the next segment starts from the
    state just after it (``marks``)."""
    if not marks:
        return np.interp(times, tg, ng)
    out = np.empty(len(times))
    bounds = [-math.inf] + [m.time for m in marks] + [math.inf]
    for k in range(len(marks) + 1):
        sel = (times > bounds[k]) & (times <= bounds[k + 1])
        if not sel.any():
            continue
        j_lo = 0 if k == 0 else marks[k - 1].step + 1
        j_hi = marks[k].step if k < len(marks) else len(tg) - 1
        xs, ys = tg[j_lo:j_hi + 1], ng[j_lo:j_hi + 1]
        if k > 0:
            xs = np.concatenate(([marks[k - 1].time], xs))
            ys = np.concatenate(([marks[k - 1].red], ys))
        out[sel] = np.interp(times[sel], xs, ys)
    return out


def _alive_at(times: np.ndarray, n: int, marks: list[_Mark]) -> np.ndarray:
    """Expected alive robots ``(1, S)`` at the sample ``times``: ``n``, then each event's
    count from the first sample after it. ``int64`` when every count is a whole number (the
    schedule makes the count certain: no earlier failure restricted to a task), else
    ``float64``."""
    vals = [float(n)] + [float(m.alive) for m in marks]
    idx = np.searchsorted([m.time for m in marks], times, side="left")
    alive = np.asarray(vals)[idx][None, :]
    if all(isinstance(m.alive, int) for m in marks):
        return alive.astype(np.int64)
    return alive


def _expected_totals(sc: Scenario, om: ObservationModel, marks: list[_Mark]
                     ) -> tuple[float, float, float]:
    """Expected observations, pucks seen and robots seen over the run: alive robots times
    time over ``interval_mean``, per stretch between swarm events, times that stretch's
    entry rates."""
    n = sc.robots.count
    t = [0.0] + [m.time for m in marks] + [float(sc.run.duration)]
    alive = [float(n)] + [float(m.alive) for m in marks]
    mu_p = [om.pucks_mean] + [m.mu_p for m in marks]
    mu_r = [om.robots_mean if n > 1 else 0.0] + [m.mu_r for m in marks]
    obs = pucks = robots = 0.0
    for k in range(len(alive)):
        o = alive[k] * max(t[k + 1] - t[k], 0.0) / om.interval_mean
        obs += o
        pucks += o * mu_p[k]
        robots += o * mu_r[k]
    return obs, pucks, robots


# --------------------------------------------------------------------------------------------
# shared pieces


def _rule_kw(sc: Scenario) -> tuple[dict, dict]:
    """Rule arguments for a red and a green robot (K = 2): empty for the paper's rule with
    equal weights (the original calls), else :func:`~lmms.models.common.rule_kwargs`."""
    if sc.controller.rule == rule.DEFAULT_RULE and rule.is_uniform(sc.tasks.task_weights()):
        return {}, {}
    return rule_kwargs(sc, 0), rule_kwargs(sc, 1)


def _rule_tables(hr: int, lr: int, hp: int, lp: int, kw: tuple[dict, dict] = ({}, {})
                 ) -> np.ndarray:
    """Switch probabilities ``T[s, k_p, k_r]`` on the ``(H_p+1) x (H_r+1)`` grid for history
    lengths ``lp``, ``lr``: ``s = 0`` a red robot leaving red, ``s = 1`` a green one leaving
    green (from :func:`lmms.rule.switch_probability_counts`, with the rule and weights ``kw``
    of :func:`_rule_kw`); 0 where ``k > L``."""
    kp = np.arange(hp + 1)[:, None]
    kr = np.arange(hr + 1)[None, :]
    valid = (kp <= lp) & (kr <= lr)
    kpv, krv = np.minimum(kp, lp), np.minimum(kr, lr)
    red = rule.switch_probability_counts(krv, lr, kpv, lp, **kw[0])
    green = rule.switch_probability_counts(lr - krv, lr, lp - kpv, lp, **kw[1])
    return np.stack([np.where(valid, red, 0.0), np.where(valid, green, 0.0)])


def _robot_share_seen(nbar: float, n: int) -> tuple[float, float]:
    """Red share of the *other* robots as seen by a red and by a green robot, when the mean red
    share of all ``n`` robots is ``nbar``."""
    if n < 2:
        return 0.0, 0.0
    q_red = (n * nbar - 1.0) / (n - 1)
    q_green = n * nbar / (n - 1)
    return min(max(q_red, 0.0), 1.0), min(max(q_green, 0.0), 1.0)


# --------------------------------------------------------------------------------------------
# mean-field master equation


def _poisson_weights(mu: float, tol: float = 1e-10) -> np.ndarray:
    """``pi_m`` for ``m = 0..M``, the Poisson(mu) pmf cut where the tail is below ``tol``,
    renormalised."""
    if mu <= 0:
        return np.ones(1)
    m_max = max(int(poisson.isf(tol, mu)) + 1, 1)
    w = poisson.pmf(np.arange(m_max + 1), mu)
    return w / w.sum()


def _urn_push(h: int) -> tuple[np.ndarray, np.ndarray]:
    """``A(q) = A0 + q A1``: one push into a full history of ``h`` entries holding ``k`` red
    (``new = A @ old`` over ``k``), the new entry red w.p. ``q``, the dropped one red w.p.
    ``k/h``."""
    k = np.arange(h + 1)
    a0 = np.zeros((h + 1, h + 1))
    a1 = np.zeros((h + 1, h + 1))
    # stay: (1 - k/h)(1 - q) + (k/h) q ; up (k -> k+1): (1 - k/h) q ; down: (k/h)(1 - q)
    a0[k, k] = 1.0 - k / h
    a1[k, k] = 2.0 * k / h - 1.0
    a1[k[1:], k[:-1]] = 1.0 - k[:-1] / h
    a0[k[:-1], k[1:]] = k[1:] / h
    a1[k[:-1], k[1:]] = -k[1:] / h
    return a0, a1


def _clump_push(a0: np.ndarray, a1: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """One *clump* of pushes ``G(q) = G0 + q G1``: a fresh colour (red w.p. ``q``) pushed
    ``L`` times, ``L`` geometric with mean ``1 / (1 - c)`` (``P(L = l) = (1 - c) c^(l-1)``),
    from the single push ``A(q) = a0 + q a1`` (:func:`_urn_push`): ``G0 = sum_l P(l) A(0)^l``,
    ``G1 = sum_l P(l) (A(1)^l - A(0)^l)``; the tail below 1e-10 is cut."""
    up, down = a0 + a1, a0
    pu, pd = up.copy(), down.copy()
    g_up, g_down = np.zeros_like(a0), np.zeros_like(a0)
    wl, total = 1.0 - c, 0.0
    while True:
        g_up += wl * pu
        g_down += wl * pd
        total += wl
        wl *= c
        if wl < 1e-10:
            break
        pu, pd = up @ pu, down @ pd
    return g_down / total, (g_up - g_down) / total


@lru_cache(maxsize=32)
def _push_poly(h: int, mu: float, c: float = 0.0) -> np.ndarray:
    """Coefficients ``C[j]`` with ``M(q) = sum_j q^j C[j]``, where ``M(q) = sum_m pi_m A(q)^m``
    is the transition matrix of Poisson(mu) pushes into a full history (:func:`_urn_push`).
    With a repeat probability ``c > 0`` (task-conditional model: successive entries
    correlated) the pushes come in clumps of one colour (:func:`_clump_push`),
    Poisson(``mu (1 - c)``) clumps of mean size ``1 / (1 - c)``: still ``mu`` entries per
    observation, and the variance of a long history's content grows by ``(1 + c)/(1 - c)``,
    as for the DES's chain of repeats."""
    a0, a1 = _urn_push(h)
    w = _poisson_weights(mu)
    if c > 0.0:
        a0, a1 = _clump_push(a0, a1, c)
        w = _poisson_weights(mu * (1.0 - c))
    b = [np.eye(h + 1)]                      # coefficients of A(q)^m, degree 0..m
    c = [w[0] * b[0]]
    for m in range(1, len(w)):
        nb = [a0 @ b[0]]
        nb += [a0 @ b[j] + a1 @ b[j - 1] for j in range(1, m)]
        nb.append(a1 @ b[m - 1])
        b = nb
        c.append(np.zeros((h + 1, h + 1)))
        for j in range(m + 1):
            c[j] += w[m] * b[j]
    c_arr = np.stack(c)
    c_arr.setflags(write=False)
    return c_arr


def urn_inflation(h: int, mu: float, c: float) -> float:
    """Stationary variance of a full history's red count under the clumped urn pushes of
    :func:`_push_poly` (``h`` entries, ``mu`` per observation, clump parameter ``c``, red
    share 1/2), over the binomial ``h / 4`` (a check of :func:`urn_repeat`)."""
    coef = _push_poly(h, mu, c)
    m = np.tensordot(0.5 ** np.arange(len(coef)), coef, 1)
    a = m - np.eye(h + 1)
    a[-1, :] = 1.0
    b = np.zeros(h + 1)
    b[-1] = 1.0
    v = np.linalg.solve(a, b)
    k = np.arange(h + 1)
    mean = float(v @ k)
    return (float(v @ (k * k)) - mean * mean) / (h / 4.0)


def urn_repeat(c: float) -> float:
    """The clump parameter the urn closure needs for a ring buffer whose entries repeat the
    one before them w.p. ``c`` (the DES's chain): ``2 c / (1 + c)``. Why: the urn drops a
    random entry rather than the oldest, so a clump's copies leave at different times and add
    less spread; with clumps of geometric size ``L`` its stationary variance is about
    ``(E[L^2]/E[L] + 1) / 2 = 1 / (1 - c')`` times binomial, the ring buffer's
    ``E[L^2]/E[L] = (1 + c)/(1 - c)`` (long histories), and the two agree for
    ``c' = 2c / (1 + c)`` (checked with :func:`urn_inflation`: within 2 % for H = 10..100)."""
    return 2.0 * c / (1.0 + c) if c > 0.0 else 0.0


def _odds_ratio(q_old: float, q_bar: float) -> float:
    """Odds of ``q_old`` over odds of ``q_bar`` (both clipped to [1e-12, 1 - 1e-12])."""
    qo = min(max(q_old, 1e-12), 1.0 - 1e-12)
    qb = min(max(q_bar, 1e-12), 1.0 - 1e-12)
    return qo * (1.0 - qb) / ((1.0 - qo) * qb)


def _drop_red(h: int, rho) -> np.ndarray:
    """P(the oldest of ``h`` entries is red | ``k`` of them are red), ``k = 0..h``.

    The oldest entry is red w.p. ``q_old`` (the share when it was pushed), the other ``h - 1``
    are taken as i.i.d. red w.p. ``q_bar`` (the share averaged over the history's span):
    ``P = q_old B(k-1) / (q_old B(k-1) + (1 - q_old) B(k))`` with ``B = Bin(., h-1, q_bar)``,
    which is ``rho k / (rho k + h - k)`` with ``rho`` the odds ratio of ``q_old`` to ``q_bar``
    (:func:`_odds_ratio`; Fisher's noncentral hypergeometric law for one draw). It is ``k/h``
    for ``rho = 1`` (steady shares), and its mean over ``Bin(h, q_bar)`` contents is about
    ``q_old``, so the mean content follows the FIFO window. ``rho`` scalar or ``(S,)``
    (one per robot state) -> ``(h+1,)`` or ``(S, h+1)``.
    """
    k = np.arange(h + 1, dtype=float)
    r = np.asarray(rho, dtype=float)[..., None] * k
    return r / (r + (h - k))


def _push_matrix(h: int, weights: np.ndarray, q_new: float, drop: np.ndarray) -> np.ndarray:
    """``M = sum_m pi_m A^m`` for pushes into a full history, each adding red w.p. ``q_new``
    and dropping red w.p. ``drop[k]`` (Horner's scheme on the tridiagonal ``A``). Used by the
    reference path ``exact_pushes=True``."""
    up = (1.0 - drop) * q_new                # k -> k + 1
    down = drop * (1.0 - q_new)              # k -> k - 1
    stay = 1.0 - up - down
    eye = np.eye(h + 1)
    m = weights[-1] * eye
    for w in weights[-2::-1]:
        new = stay[:, None] * m
        new[1:, :] += up[:-1, None] * m[:-1, :]
        new[:-1, :] += down[1:, None] * m[1:, :]
        new += w * eye
        m = new
    return m


def _drift(w: np.ndarray, e: np.ndarray, axis: int) -> np.ndarray:
    """Move mass along ``axis`` (1 or 2 of ``w[s, k_p, k_r]``) from cell ``k`` to ``k - 1``
    w.p. ``e[s, k]`` where positive, to ``k + 1`` w.p. ``-e[s, k]`` where negative (``e`` is
    ``(S, K)`` over the window's cells on that axis, one sign per row ``s``; ``S`` is 1 or 2).
    Mass leaving the window is dropped (the window has a margin). Rates above 1 are split into
    equal sub-steps."""
    n_sub = max(int(math.ceil(float(np.abs(e).max()))), 1)
    if axis == 1:
        rate = np.abs(e)[:, :, None] / n_sub
    else:
        rate = np.abs(e)[:, None, :] / n_sub
    downs = [bool(x) for x in (e.sum(axis=1) > 0)]
    for _ in range(n_sub):
        mv = w * rate
        w = w - mv
        for s_ in range(w.shape[0]):
            down = downs[s_ if len(downs) > 1 else 0]
            if axis == 1:
                if down:
                    w[s_, :-1, :] += mv[s_, 1:, :]
                else:
                    w[s_, 1:, :] += mv[s_, :-1, :]
            else:
                if down:
                    w[s_, :, :-1] += mv[s_, :, 1:]
                else:
                    w[s_, :, 1:] += mv[s_, :, :-1]
    return w


def _fill_matrix(h: int, d: int, q: float) -> np.ndarray:
    """``d`` pushes into a history that does not drop yet: ``k -> k + Bin(d, q)``."""
    m = np.zeros((h + 1, h + 1))
    pmf = _binom_pmf(d, q)
    for i in range(d + 1):
        m += pmf[i] * np.eye(h + 1, k=-i)
    return m


# -- the slot closure (default): a first moment per ring-buffer slot ---------------------------


def _pad(w: np.ndarray, axis: int, before: int, after: int) -> np.ndarray:
    """``w`` with ``before`` / ``after`` zero cells added on ``axis``."""
    if before == 0 and after == 0:
        return w
    shape = list(w.shape)
    shape[axis] += before + after
    out = np.zeros(shape, dtype=w.dtype)
    idx = [slice(None)] * w.ndim
    idx[axis] = slice(before, before + w.shape[axis])
    out[tuple(idx)] = w
    return out


def _slot_push(w: np.ndarray, v: np.ndarray, m: np.ndarray, axis: int, kk: np.ndarray,
               d_lo: np.ndarray, d_hi: np.ndarray, qs: np.ndarray, rep: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One push under the slot closure (:func:`_slot_pushes`): the joint mass ``w``, slot
    profile ``v`` and this history's marginal mass ``m`` ``(S, n)`` after it."""
    msafe = np.maximum(m, 1e-30)
    d = np.clip(v[:, :, -1] / msafe, d_lo, d_hi)           # the oldest slot is dropped
    if rep > 0.0:   # the new entry repeats the newest w.p. rep
        qz = rep * np.clip(v[:, :, 0] / msafe, 0.0, 1.0) + (1.0 - rep) * qs
    else:
        qz = qs
    qd = qz * d
    up = qz - qd                                           # red in, green out: k -> k + 1
    dn = d - qd                                            # green in, red out: k -> k - 1
    st = 1.0 - up - dn
    if axis == 1:
        nw = st[:, :, None] * w
        nw[:, 1:, :] += up[:, :-1, None] * w[:, :-1, :]
        nw[:, :-1, :] += dn[:, 1:, None] * w[:, 1:, :]
    else:
        nw = st[:, None, :] * w
        nw[:, :, 1:] += up[:, None, :-1] * w[:, :, :-1]
        nw[:, :, :-1] += dn[:, None, 1:] * w[:, :, 1:]
    # the kept slots given the dropped colour x: means m_i + (d - x) delta_i, delta_i =
    # m_i (1 - m_i) / sum_j m_j (1 - m_j) (module docstring); as masses (times the cell's)
    # c0 = v + d u after a green drop, c1 = v - (1 - d) u after a red one
    rest = v[:, :, :-1]
    mi = np.clip(rest / msafe[:, :, None], 0.0, 1.0)
    var = mi - mi * mi
    u = var * (m / np.maximum(var.sum(axis=2), 1e-30))[:, :, None]
    c0 = rest + d[:, :, None] * u
    c1 = c0 - u
    nv = np.empty_like(v)
    nv[:, :, 1:] = qd[:, :, None] * c1 + (st - qd)[:, :, None] * c0
    nv[:, 1:, 1:] += up[:, :-1, None] * c0[:, :-1]
    nv[:, :-1, 1:] += dn[:, 1:, None] * c1[:, 1:]
    um = up * m                                            # the new slot 0: red mass
    nv[:, :, 0] = qd * m
    nv[:, 1:, 0] += um[:, :-1]
    nm = st * m
    nm[:, 1:] += um[:, :-1]
    nm[:, :-1] += (dn * m)[:, 1:]
    return nw, nv, nm


def _slot_pushes(w: np.ndarray, v: np.ndarray, axis: int, lo: int, h: int, q: np.ndarray,
                 mu: np.ndarray, rep: float = 0.0, exact: bool = False
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One observation's pushes into *full* ring buffers of ``h`` entries under the slot
    closure (module docstring): returns the joint mass and the slot profile after them.

    ``w`` ``(S, A, B)``: the joint mass of the rows ``s`` (one per task, ``S`` 1 or 2), this
    history's red count on ``axis`` (1 pucks, 2 robots) over the cells ``lo, lo + 1, ...``
    (already padded by the cells the pushes may reach; mass pushed past them is dropped).
    ``v`` ``(S, n, h)``: the profile ``v[s, k, i] = E[slot i red; task s, count k]`` of this
    history, slot 0 the newest, ``n`` the cells on ``axis``. ``q`` ``(S,)``: red share of a
    new entry per row; ``mu`` ``(S,)``: entries per observation per row; ``rep``: the entry
    repeats the newest one w.p. ``rep`` (else a fresh draw; task-conditional model).

    Each push drops slot ``h - 1``, red w.p. ``d = v[., h-1] / mass`` (the oldest slot's
    expected colour in that cell), and shifts the slots; the kept slots are conditioned on
    the dropped colour (module docstring: every slot's expectation stays exact).

    The Poisson(``mu``) number of pushes: ``exact=True`` mixes the results of ``m = 0..M``
    successive pushes with the Poisson weights (tail below 1e-10 cut). By default ``K =``
    :func:`_substeps` sub-steps of ``lam = mu / K <= 1`` pushes on average, each a mixture of
    no push (w.p. ``exp(-lam)``, as Poisson), one, or two successive pushes (w.p. ``(1 -
    exp(-lam)) r``, ``r`` set so that the mean is ``lam``), the closure applied between them:
    ``2 K`` pushes instead of ``M`` (~3x fewer), the count's mean and the probability of no
    push exact (so ``H = 1`` is exact), its variance ``~0.8 mu`` instead of ``mu``.
    """
    dt = w.dtype
    n = v.shape[1]
    kk = (lo + np.arange(n, dtype=dt))[None, :]
    d_lo = np.maximum(kk - (h - 1), 0.0)                   # a full history must drop red
    d_hi = np.minimum(kk, 1.0)                             # an all-green one cannot
    m = w.sum(axis=3 - axis)
    qs = np.asarray(q, dtype=dt)[:, None]
    mu = np.asarray(mu, dtype=np.float64)
    args = (axis, kk, d_lo, d_hi, qs, rep)
    if exact:   # Poisson weights per row, padded to one length: (S, M + 1)
        ws = [_poisson_weights(float(x)) for x in mu]
        pis = np.zeros((len(ws), max(len(x) for x in ws)))
        for i, x in enumerate(ws):
            pis[i, :len(x)] = x
        pis = pis.astype(dt)
        acc_w = w * pis[:, 0, None, None]
        acc_v = v * pis[:, 0, None, None]
        for pi in pis.T[1:]:
            w, v, m = _slot_push(w, v, m, *args)
            acc_w += pi[:, None, None] * w
            acc_v += pi[:, None, None] * v
        return acc_w, acc_v
    k_sub = _substeps(float(mu.max()))
    lam = mu / k_sub
    p0 = np.exp(-lam)
    # P(2) = (1 - p0) r with r = lam / (1 - p0) - 1: mean lam (0 where no entries come)
    p2 = np.where(lam > 0, lam - (1.0 - p0), 0.0)
    p1 = 1.0 - p0 - p2
    a0, a1, a2 = (x.astype(dt)[:, None] for x in (p0, p1, p2))
    for _ in range(k_sub):
        w1, v1, m1 = _slot_push(w, v, m, *args)
        w2, v2, m2 = _slot_push(w1, v1, m1, *args)
        w = a0[:, :, None] * w + a1[:, :, None] * w1 + a2[:, :, None] * w2
        v = a0[:, :, None] * v + a1[:, :, None] * v1 + a2[:, :, None] * v2
        m = a0 * m + a1 * m1 + a2 * m2
    return w, v


def _substeps(mu: float) -> int:
    """Sub-steps ``K`` for ``mu`` entries per observation: the fewest with ``mu / K`` at most
    :data:`_SUB_MEAN` (at least 1)."""
    return max(int(math.ceil(mu / _SUB_MEAN - 1e-9)), 1)


def _slot_fill(w: np.ndarray, v: np.ndarray, axis: int, count: int, q: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """``count`` pushes into ring buffers that do not drop yet (approximation (c)):
    ``k -> k + Bin(count, q_s)`` per row ``s``; the slots move ``count`` places older and the
    new slots ``0..count-1`` hold ``i / count`` of the mass that got ``i`` red. ``w``, ``v``
    as :func:`_slot_pushes`, padded by ``count`` cells at the top of ``axis``; the last
    ``count`` slots of ``v`` must be empty (the history holds at most ``h - count``)."""
    dt = w.dtype
    m = w.sum(axis=3 - axis)
    nw = np.zeros_like(w)
    nv = np.zeros_like(v)
    n = v.shape[1]
    pmf = np.stack([_binom_pmf(count, float(x)) for x in q]).astype(dt)   # (S, count + 1)
    for i in range(count + 1):
        p = pmf[:, i]
        if axis == 1:
            nw[:, i:, :] += p[:, None, None] * w[:, :n - i, :]
        else:
            nw[:, :, i:] += p[:, None, None] * w[:, :, :n - i]
        nv[:, i:, count:] += p[:, None, None] * v[:, :n - i, :-count]
        nv[:, i:, :count] += (p * (i / count))[:, None, None] * m[:, :n - i, None]
    return nw, nv


def _trim(marg: np.ndarray, tol: float) -> tuple[int, int]:
    """Index range ``[a, b)`` from the first to the last cell of ``marg`` above ``tol``."""
    nz = np.flatnonzero(marg > tol)
    if len(nz) == 0:
        return 0, len(marg)
    return int(nz[0]), int(nz[-1]) + 1


def _schedule_per_step(sc: Scenario, t: np.ndarray, span: float, recorded=None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Red puck share at times ``t``, at ``t - span`` and its mean over ``[t - span, t]``
    (window clipped at 0), vectorised over ``t`` (seconds). ``recorded``: a function of the
    red puck share giving the red share an observer records (task-conditional model); the
    window mean is then that of the recorded share."""
    starts, fracs = schedule_phases(sc)
    red = fracs[:, 0] if recorded is None else np.array([recorded(float(x))
                                                          for x in fracs[:, 0]])
    ends = np.append(starts[1:], np.inf)

    def integral(x: np.ndarray) -> np.ndarray:
        return (np.clip(x[:, None] - starts[None, :], 0.0, ends - starts) * red).sum(axis=1)

    def at(x: np.ndarray) -> np.ndarray:
        return red[np.clip(np.searchsorted(starts, x, side="right") - 1, 0, len(red) - 1)]

    t0 = np.maximum(t - span, 0.0)
    width = t - t0
    mean = np.where(width > 0, (integral(t) - integral(t0)) / np.where(width > 0, width, 1.0),
                    at(t))
    return at(t), at(t0), mean


class _Cohort:
    """Robots that joined together (the initial swarm, or one ``add`` event): their expected
    number ``weight`` and the distribution ``w[s, k_p - pl, k_r - rl]`` of one of them over
    task and history contents (normalised to 1), on the window ``[pl, ph) x [rl, rh)``.

    All robots of a cohort have seen the same expected number of entries: ``e_p`` /
    ``e_r`` expected puck / robot entries at step ``j_base``, growing by ``mu_p`` /
    ``mu_r`` per observation since; ``lp``, ``lr`` the history lengths after the last step
    (``min(H, round(expected entries))``, approximation (c) of the module docstring).
    """

    __slots__ = ("weight", "w", "pl", "ph", "rl", "rh", "e_p", "e_r", "j_base", "lp", "lr",
                 "n_red", "vp", "vr")

    def __init__(self, weight: float, red_share: float, j_base: int, dtype,
                 hp: int = 0, hr: int = 0) -> None:
        self.weight = weight
        self.w = np.array([red_share, 1.0 - red_share], dtype=dtype).reshape(2, 1, 1)
        # slot closure: the slot profiles ``vp[s, k_p - pl, i]``, ``vr[s, k_r - rl, i]``
        # (E[slot i red; task s, count k], slot 0 newest); empty histories hold no red
        self.vp = np.zeros((2, 1, hp), dtype=dtype)
        self.vr = np.zeros((2, 1, hr), dtype=dtype)
        self.pl, self.ph, self.rl, self.rh = 0, 1, 0, 1
        self.e_p = self.e_r = 0.0
        self.j_base = j_base
        self.lp = self.lr = 0
        self.n_red = red_share

    def lengths(self, j: int, hp: int, hr: int, mu_p: float, mu_r: float) -> tuple[int, int]:
        """History lengths after step ``j`` (``mu``: entries per observation since
        ``j_base``)."""
        d = j - self.j_base
        return (min(hp, round(self.e_p + d * mu_p)) if self.lp < hp else hp,
                min(hr, round(self.e_r + d * mu_r)) if self.lr < hr else hr)

    def rebase(self, j: int, mu_p: float, mu_r: float) -> None:
        """The entry rates change after step ``j``: fold the entries so far into the base."""
        d = j - self.j_base
        self.e_p += d * mu_p
        self.e_r += d * mu_r
        self.j_base = j


class _MeanFieldChain:
    """The master equation of one robot's ``(s, k_p, k_r)`` (module docstring), advanced one
    observation (``tau`` seconds) at a time by :meth:`step`, with the schedule's swarm events
    applied between steps by :meth:`apply`.

    State: the cohorts (:class:`_Cohort`; one at the start, one more per ``add`` event), each
    a distribution on its window of the ``(H_p+1) x (H_r+1)`` grid of each task (``s = 0``
    red, ``1`` green; with the slot closure also its slot profiles) and its expected number
    of robots; ``n``, the expected alive count (the
    sum of the cohorts' weights) and ``pucks`` the puck count; ``n_list``, the red share of
    the alive robots after every step so far, and ``csum`` its running sums (``csum[i]`` =
    sum of ``n_list[:i]``, for the robot history's window mean); ``cum``, the expected number
    of switches so far (all alive robots). Arguments as :func:`_mean_field`.
    """

    def __init__(self, sc: Scenario, om: ObservationModel, margin: int, exact_pushes: bool,
                 precise: bool | None, closure: str = "slots",
                 exact_poisson: bool = False) -> None:
        if closure not in CLOSURES:
            raise ValueError(f"closure = {closure!r}: must be one of {', '.join(CLOSURES)}")
        if exact_pushes and closure != "urn":
            raise ValueError("exact_pushes=True is the urn closure's reference path")
        self.slots = closure == "slots"
        self.exact_poisson = exact_poisson
        self.sc, self.om0, self.margin = sc, om, margin
        n = self.n = sc.robots.count
        self.pucks = int(sc.pucks.count)
        hp, hr = self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.trim = (hp + 1) * (hr + 1) > 1000
        large = self.trim if precise is None else not precise
        dtype = self.dtype = np.float32 if large else np.float64
        self.tol = _TOL32 if large else _TOL
        self.exact_pushes = exact_pushes
        self.mis = misclassify_probability(sc)
        self.tau = om.interval_mean
        self.steps = int(math.floor(sc.run.duration / self.tau + 1e-9))
        self.t_grid = np.arange(self.steps + 1) * self.tau
        self.kk_p, self.kk_r = np.arange(hp + 1) / hp, np.arange(hr + 1) / hr
        self.push_cache: dict[tuple, np.ndarray] = {}
        self.table_cache: dict[tuple[int, int], np.ndarray] = {}
        self.rule_kw = _rule_kw(sc)
        self.cond = om.conditional
        # the others' red count given the observer's task (module docstring, (b)): its
        # variance over the binomial's, and a fixed field for the linear-response runs
        self.kappa = 0.0
        self.drift = 1.0
        self.field: float | None = None
        self._set_density(om, 0)
        n_red = self.n_red = initial_red_count(sc) / n
        # every robot starts with empty histories: all mass at k_p = k_r = 0
        self.cohorts = [_Cohort(n, n_red, 0, dtype, hp, hr)]
        self.n_list = [n_red]
        self.csum = [0.0, n_red]
        self.cum = 0.0

    def _set_density(self, om: ObservationModel, j: int) -> None:
        """Entry rates and push operators for the observation model ``om`` (the initial one,
        or one rescaled by :func:`~lmms.models.common.density_scaled`), in force from step
        ``j + 1`` on; the puck shares seen per step are recomputed from there when the puck
        history's span changes."""
        n = self.n
        mu_p = om.pucks_mean
        mu_r = om.robots_mean if n > 1 else 0.0
        old_span_p = getattr(self, "span_p", None)
        self.mu_p, self.mu_r = mu_p, mu_r
        # observations a full history spans (the age of its oldest entry)
        self.span_p = hp_span = self.hp / mu_p if mu_p > 0 else math.inf
        self.span_r = self.hr / mu_r if mu_r > 0 else math.inf
        if old_span_p is None or hp_span != old_span_p:
            # red puck share per step: now, when the oldest entry was pushed, over the span
            q_new, q_old, q_bar = (observed_share(x, self.mis) for x in _schedule_per_step(
                self.sc, self.t_grid[j:], hp_span * self.tau if math.isfinite(hp_span) else 0.0))
            if old_span_p is None:
                self.qp_new, self.qp_old, self.qp_bar = (x.tolist() for x in (q_new, q_old,
                                                                             q_bar))
            else:
                for lst, new in ((self.qp_new, q_new), (self.qp_old, q_old),
                                 (self.qp_bar, q_bar)):
                    lst[j:] = new.tolist()
        self.wp, self.wr = _poisson_weights(mu_p), _poisson_weights(mu_r)
        # cells the window may grow by per push step (at most the Poisson band width)
        self.gp = min(len(self.wp) - 1, self.margin)
        self.gr = min(len(self.wr) - 1, self.margin)
        self.inv = 1.0 / (n - 1) if n > 1 else 0.0
        # push operators: the urn's M(q) as polynomial coefficients, cached per share
        self.push_cache.clear()
        c_r = om.repeat_chain("robots", self.hr) if self.cond else 0.0
        if self.drift > 1.0:   # the others' drift spreads the robot history more
            c_r = chain_repeat(chain_inflation(c_r, self.hr) * self.drift, self.hr)
        self.rep_r = urn_repeat(c_r)
        if self.cond:
            self._set_conditional_pucks(om, j)
        if not self.slots:
            self.cp = _push_poly(self.hp, mu_p)
            cr = _push_poly(self.hr, mu_r, self.rep_r)
            self.cr_flat = cr.reshape(len(cr), -1).astype(self.dtype)
            self.qpow_r = np.arange(len(cr)).astype(self.dtype)

    def _set_conditional_pucks(self, om: ObservationModel, j: int) -> None:
        """Task-conditional model: per task (0 red, 1 green) the puck entries per observation
        at each step's puck share, the red share it records now, a span ago and over the span
        (its own span ``H_p / mu_s``), and its push polynomial. The rate per task is taken at
        the current phase's share (it changes only at puck-share events)."""
        self.om_cur = om
        q_now = float(puck_fractions_at(self.sc, self.t_grid[j:j + 1])[0, 0])
        self.phase_now = q_now
        self.mu_ps, self.cps, self.qps = [], [], []
        self.rep_p = urn_repeat(om.repeat_chain("pucks", self.hp))
        for task in (0, 1):
            def recorded(q: float, task: int = task) -> float:
                m = om.puck_means(np.array([q, 1.0 - q]), task)
                return observed_share(float(m[0] / m.sum()) if m.sum() > 0 else 0.0, self.mis)
            mu = float(om.puck_means(np.array([q_now, 1.0 - q_now]), task).sum())
            span = self.hp / mu * self.tau if mu > 0 else 0.0
            new, old, bar = _schedule_per_step(self.sc, self.t_grid, span, recorded)
            self.mu_ps.append(mu)
            if not self.slots:
                self.cps.append(_push_poly(self.hp, mu, self.rep_p))
            self.qps.append((new.tolist(), old.tolist(), bar.tolist()))

    def step(self, j: int) -> None:
        """Observation ``j`` (``j = 1..steps``, at ``j tau`` seconds): all robots observe."""
        if self.cond and float(puck_fractions_at(self.sc, self.t_grid[j:j + 1])[0, 0]) != \
                self.phase_now:  # a puck-share change: the entry rates per task change
            self._set_conditional_pucks(self.om_cur, j)
        robots = self.robot_pushes(j)
        for c in self.cohorts:
            lp, lr = c.lengths(j, self.hp, self.hr, self.mu_p, self.mu_r)
            self.push_pucks(c, j, lp)
            self.push_robots(c, lr, robots)
            c.lp, c.lr = lp, lr
            self.decide(c)
        self.trim_and_normalise()

    # -- swarm events ------------------------------------------------------------------------

    def apply(self, ev: Event, j: int) -> None:
        """Apply swarm event ``ev`` after step ``j``: see "Schedule events" in the module
        docstring."""
        names = list(self.sc.tasks.names)
        if isinstance(ev, FailRobots):
            share = self.n_red if ev.task is None or names.index(ev.task) == 0 else \
                1.0 - self.n_red
            lost = expected_failures(ev, self.n, share)
            if ev.task is None:
                keep = 1.0 - lost / self.n if self.n > 0 else 0.0
                for c in self.cohorts:
                    c.weight = c.weight * keep
            elif lost > 0:
                s = names.index(ev.task)
                frac = min(lost / (self.n * share), 1.0)
                for c in self.cohorts:
                    m_s = float(c.w[s].sum(dtype=np.float64))
                    c.w[s] *= self.dtype(1.0 - frac)
                    c.vp[s] *= self.dtype(1.0 - frac)
                    c.vr[s] *= self.dtype(1.0 - frac)
                    c.weight = c.weight * (1.0 - frac * m_s)
                    total = float(c.w.sum(dtype=np.float64))
                    if total > 0:
                        c.w = c.w * self.dtype(1.0 / total)
                        c.vp = c.vp * self.dtype(1.0 / total)
                        c.vr = c.vr * self.dtype(1.0 / total)
            self.n = _whole(self.n - lost)
            self.cohorts = [c for c in self.cohorts if c.weight > 1e-12]
        elif isinstance(ev, AddRobots):
            red = 1.0 / len(names) if ev.task == RANDOM_TASK else \
                (1.0 if names.index(ev.task) == 0 else 0.0)
            self.cohorts.append(_Cohort(int(ev.count), red, j, self.dtype, self.hp, self.hr))
            self.n = _whole(self.n + int(ev.count))
        elif isinstance(ev, SetPuckCount):
            self.pucks = int(ev.count)
        else:
            raise TypeError(f"not a swarm event: {ev!r}")
        for c in self.cohorts:
            c.rebase(j, self.mu_p, self.mu_r)
            c.n_red = float(c.w[0].sum(dtype=np.float64)) / float(c.w.sum(dtype=np.float64))
        self._set_density(density_scaled(self.om0, self.sc, self.n, self.pucks), j)
        self.n_red = self._red_share()

    def _red_share(self) -> float:
        """Red share of the alive robots (0 when none is)."""
        if len(self.cohorts) == 1:
            return self.cohorts[0].n_red
        total = sum(c.weight for c in self.cohorts)
        if total <= 0:
            return 0.0
        return sum(c.weight * c.n_red for c in self.cohorts) / total

    # -- operators ---------------------------------------------------------------------------

    def seen(self, x: float) -> tuple[float, float]:
        """Red share recorded for the others by a red / a green robot at mean share ``x`` (of
        the ``n`` alive robots; misreported colours included). The others' red count given
        the observer's task is ``N x - 1 + kappa (1 - x)`` for a red observer and ``N x -
        kappa x`` for a green one, ``kappa`` the variance of the swarm's red count over the
        binomial's (:attr:`kappa`; 0: a total fixed at ``N x``; approximation (b))."""
        n, inv = self.n, self.inv
        if n <= 1:
            return 0.0, 0.0
        kap = self.kappa
        if self.cond:  # own-task robots weighted by robots_own_bias
            b = float(self.om0.robots_own_bias)
            red, green = max(n * x, 0.0), max(n * (1.0 - x), 0.0)
            own_r = b * max(red - 1.0 + kap * (1.0 - x), 0.0)
            oth_r = max(green - kap * (1.0 - x), 0.0)
            own_g = b * max(green - 1.0 + kap * x, 0.0)
            oth_g = max(red - kap * x, 0.0)
            q_red = own_r / (own_r + oth_r) if own_r + oth_r > 0 else 0.0
            q_green = oth_g / (oth_g + own_g) if oth_g + own_g > 0 else 0.0
            return observed_share(q_red, self.mis), observed_share(q_green, self.mis)
        q_red = min(max((n * x - 1.0 + kap * (1.0 - x)) * inv, 0.0), 1.0)
        q_green = min(max((n * x - kap * x) * inv, 0.0), 1.0)
        return observed_share(q_red, self.mis), observed_share(q_green, self.mis)

    def urn_pucks(self, q: float) -> np.ndarray:
        """``M(q)``: Poisson(mu_p) urn pushes into the full puck history, red w.p. ``q``."""
        m = self.push_cache.get(("p", q))
        if m is None:
            m = np.tensordot(q ** np.arange(len(self.cp)), self.cp, 1).astype(self.dtype)
            self.push_cache[("p", q)] = m
        return m

    def urn_robots(self, q_red: float, q_green: float) -> np.ndarray:
        """``(M(q_red), M(q_green))``: Poisson(mu_r) urn pushes into the full robot history
        of a red and of a green robot; the cache is emptied past 64 entries (the shares seen
        drift with ``n``, so old entries are rarely met again)."""
        mr = self.push_cache.get(("r", q_red, q_green))
        if mr is None:
            if len(self.push_cache) > 64:
                self.push_cache.clear()
            dtype = self.dtype
            mr = (np.array([q_red, q_green], dtype=dtype)[:, None] ** self.qpow_r) @ self.cr_flat
            mr = mr.reshape(2, self.hr + 1, self.hr + 1)
            self.push_cache[("r", q_red, q_green)] = mr
        return mr

    def exact(self, h: int, weights: np.ndarray, q_new: float, q_old: float, q_bar: float
              ) -> np.ndarray:
        """Reference path: Poisson pushes with the FIFO-aware drop inside every push."""
        key = (h, q_new, q_old, q_bar)
        m = self.push_cache.get(key)
        if m is None:
            m = self.push_cache[key] = _push_matrix(
                h, weights, q_new, _drop_red(h, _odds_ratio(q_old, q_bar))).astype(self.dtype)
        return m

    def robot_window(self, j: int) -> tuple[float, float]:
        """Red share when the robot history's oldest entry was seen (``span_r`` observations
        before step ``j``) and the mean share over that span; linear interpolation between
        steps."""
        n_list, csum = self.n_list, self.csum
        a = max(j - self.span_r, 0.0)
        i = min(int(a), j - 1)
        f = a - i
        n_old = n_list[i] + f * (n_list[min(i + 1, j - 1)] - n_list[i])
        n_bar = (csum[j] - csum[i] - f * n_list[i]) / (j - a) if j - a > 1e-9 else n_old
        return n_old, n_bar

    # -- the parts of a step -----------------------------------------------------------------

    def push_pucks(self, c: _Cohort, j: int, lp_now: int) -> None:
        """1. Puck pushes, red w.p. the schedule's share: a full history takes Poisson pushes
        with FIFO-aware drops; a filling one the ``d`` entries it gains this step."""
        if self.cond:
            self._push_pucks_conditional(c, j, lp_now)
            return
        hp, w, pl, ph = self.hp, c.w, c.pl, c.ph
        q_p = self.qp_new[j]
        lp_prev = c.lp
        if self.slots:
            self._slot_step(c, 1, lp_prev, lp_now, np.array([q_p, q_p]),
                            np.array([self.mu_p, self.mu_p]), 0.0)
            return
        if lp_prev == hp:
            q_old, q_bar = self.qp_old[j], self.qp_bar[j]
            if self.exact_pushes:
                mp = self.exact(hp, self.wp, q_p, q_old, q_bar)
            else:
                if abs(q_old - q_bar) > 1e-12:
                    drop = _drop_red(hp, _odds_ratio(q_old, q_bar))
                    e = (self.mu_p * (drop - self.kk_p)).astype(self.dtype)
                    w = _drift(w, e[None, pl:ph], axis=1)
                mp = self.urn_pucks(q_p)
            npl, nph = max(pl - self.gp, 0), min(ph + self.gp, hp + 1)
            w = np.matmul(mp[npl:nph, pl:ph], w)
            pl, ph = npl, nph
        elif lp_now > lp_prev:
            d = lp_now - lp_prev
            nph = min(ph + d, hp + 1)
            w = np.matmul(_fill_matrix(hp, d, q_p)[pl:nph, pl:ph].astype(self.dtype), w)
            ph = nph
        c.w, c.pl, c.ph = w, pl, ph

    def _push_pucks_conditional(self, c: _Cohort, j: int, lp_now: int) -> None:
        """:meth:`push_pucks` with each task's own entry rate and recorded red share
        (:meth:`_set_conditional_pucks`): the two task rows of the cohort get their own
        operators (a batched product)."""
        hp, w, pl, ph = self.hp, c.w, c.pl, c.ph
        lp_prev = c.lp
        if self.slots:
            self._slot_step(c, 1, lp_prev, lp_now,
                            np.array([self.qps[0][0][j], self.qps[1][0][j]]),
                            np.array(self.mu_ps), self.rep_p)
            return
        if lp_prev == hp:
            npl, nph = max(pl - self.gp, 0), min(ph + self.gp, hp + 1)
            rows = []
            for task in (0, 1):
                new, old, bar = (x[j] for x in self.qps[task])
                wt = w[task:task + 1]
                if abs(old - bar) > 1e-12:
                    drop = _drop_red(hp, _odds_ratio(old, bar))
                    e = (self.mu_ps[task] * (drop - self.kk_p)).astype(self.dtype)
                    wt = _drift(wt, e[None, pl:ph], axis=1)
                key = ("pc", task, new)
                mp = self.push_cache.get(key)
                if mp is None:
                    mp = np.tensordot(new ** np.arange(len(self.cps[task])), self.cps[task],
                                      1).astype(self.dtype)
                    self.push_cache[key] = mp
                rows.append(np.matmul(mp[npl:nph, pl:ph], wt[0]))
            w = np.stack(rows)
            pl, ph = npl, nph
        elif lp_now > lp_prev:
            d = lp_now - lp_prev
            nph = min(ph + d, hp + 1)
            mf = np.stack([_fill_matrix(hp, d, self.qps[task][0][j])[pl:nph, pl:ph]
                           for task in (0, 1)]).astype(self.dtype)
            w = np.matmul(mf, w)
            ph = nph
        c.w, c.pl, c.ph = w, pl, ph

    def robot_pushes(self, j: int) -> tuple:
        """The robot-push operators of step ``j``, the same for every cohort: the shares
        recorded by a red and a green robot (from the red share after the previous step) and,
        for a full history, the FIFO-aware drift rates (or ``None``) and the push matrices."""
        hr = self.hr
        q_red, q_green = self.seen(self.n_red if self.field is None else self.field)
        if self.slots:
            return q_red, q_green, None, None
        n_old, n_bar = self.robot_window(j)
        o_red, o_green = self.seen(n_old)
        b_red, b_green = self.seen(n_bar)
        e = None
        if self.exact_pushes:
            mr = np.stack([self.exact(hr, self.wr, q_red, o_red, b_red),
                           self.exact(hr, self.wr, q_green, o_green, b_green)])
        else:
            if abs(o_red - b_red) > 1e-12 or abs(o_green - b_green) > 1e-12:
                rho = (_odds_ratio(o_red, b_red), _odds_ratio(o_green, b_green))
                e = (self.mu_r * (_drop_red(hr, rho) - self.kk_r)).astype(self.dtype)
            mr = self.urn_robots(q_red, q_green)
        return q_red, q_green, e, mr

    def push_robots(self, c: _Cohort, lr_now: int, robots: tuple) -> None:
        """2. Robot pushes, red w.p. the share of red among the others, per own state (from
        :meth:`robot_pushes`); as :meth:`push_pucks` otherwise."""
        hr, w, rl, rh = self.hr, c.w, c.rl, c.rh
        q_red, q_green, e, mr = robots
        lr_prev = c.lr
        if self.slots:
            self._slot_step(c, 2, lr_prev, lr_now, np.array([q_red, q_green]),
                            np.array([self.mu_r, self.mu_r]), self.rep_r)
            return
        if lr_prev == hr:
            if e is not None:
                w = _drift(w, e[:, rl:rh], axis=2)
            nrl, nrh = max(rl - self.gr, 0), min(rh + self.gr, hr + 1)
            w = np.matmul(w, mr[:, nrl:nrh, rl:rh].transpose(0, 2, 1))
            rl, rh = nrl, nrh
        elif lr_now > lr_prev:
            d = lr_now - lr_prev
            nrh = min(rh + d, hr + 1)
            mf = np.stack([_fill_matrix(hr, d, q_red),
                           _fill_matrix(hr, d, q_green)]).astype(self.dtype)
            w = np.matmul(w, mf[:, rl:nrh, rl:rh].transpose(0, 2, 1))
            rh = nrh
        c.w, c.rl, c.rh = w, rl, rh

    def _slot_step(self, c: _Cohort, axis: int, l_prev: int, l_now: int, q: np.ndarray,
                   mu: np.ndarray, rep: float) -> None:
        """Slot closure, one history of cohort ``c`` (``axis`` 1 pucks, 2 robots), red share
        ``q`` ``(2,)`` of a new entry and entries per observation ``mu`` ``(2,)`` per task:
        the pushes into a full history (:func:`_slot_pushes`; the window grows by at most
        ``margin`` cells a side), or the ``l_now - l_prev`` entries a filling one gains
        (:func:`_slot_fill`)."""
        h = self.hp if axis == 1 else self.hr
        lo, hi = (c.pl, c.ph) if axis == 1 else (c.rl, c.rh)
        v = c.vp if axis == 1 else c.vr
        if l_prev == h:
            if float(np.max(mu)) <= 0.0:
                return
            reach = len(_poisson_weights(float(np.max(mu)))) - 1 if self.exact_poisson else \
                _substeps(float(np.max(mu)))
            grow = min(reach, self.margin)
            nlo, nhi = max(lo - grow, 0), min(hi + grow, h + 1)
            w = _pad(c.w, axis, lo - nlo, nhi - hi)
            v = _pad(v, 1, lo - nlo, nhi - hi)
            w, v = _slot_pushes(w, v, axis, nlo, h, q, mu, rep, self.exact_poisson)
        elif l_now > l_prev:
            nlo, nhi = lo, min(hi + l_now - l_prev, h + 1)
            w = _pad(c.w, axis, 0, nhi - hi)
            v = _pad(v, 1, 0, nhi - hi)
            w, v = _slot_fill(w, v, axis, l_now - l_prev, q)
        else:
            return
        c.w = w
        if axis == 1:
            c.vp, c.pl, c.ph = v, nlo, nhi
        else:
            c.vr, c.rl, c.rh = v, nlo, nhi

    def decide(self, c: _Cohort) -> None:
        """3. Decisions: mass ``f_s * P`` moves to the other task; the cohort's expected
        robots times the moved mass is its expected number of switches this step."""
        key = (c.lp, c.lr)
        tab = self.table_cache.get(key)
        if tab is None:
            tab = _rule_tables(self.hr, key[1], self.hp, key[0],
                               self.rule_kw).astype(self.dtype)
            self.table_cache[key] = tab
        w = c.w
        out = w * tab[:, c.pl:c.ph, c.rl:c.rh]
        if self.slots:  # the slot profiles move with the mass (the share of each cell moved)
            for v, ax in ((c.vp, 2), (c.vr, 1)):
                mass = w.sum(axis=ax)
                frac = np.divide(out.sum(axis=ax), mass, out=np.zeros_like(mass),
                                 where=mass > 1e-30)
                mv = v * frac[:, :, None]
                v -= mv
                v += mv[::-1]
        w -= out
        w += out[::-1]
        self.cum += c.weight * float(out.sum(dtype=np.float64))

    def trim_and_normalise(self) -> None:
        """4. Trim each cohort's window to where the mass is (large grids only), renormalise,
        record the new red share of the alive robots."""
        for c in self.cohorts:
            w = c.w
            m_sp = w.sum(axis=2)
            if self.trim:
                a0, b0 = _trim(m_sp.sum(axis=0), self.tol)
                c0, d0 = _trim(w.sum(axis=(0, 1)), self.tol)
                if a0 > 0 or b0 < c.ph - c.pl or c0 > 0 or d0 < c.rh - c.rl:
                    w = w[:, a0:b0, c0:d0]
                    if self.slots:
                        c.vp, c.vr = c.vp[:, a0:b0], c.vr[:, c0:d0]
                    pl, rl = c.pl, c.rl
                    c.pl, c.ph, c.rl, c.rh = pl + a0, pl + b0, rl + c0, rl + d0
                    m_sp = w.sum(axis=2)
            total = float(m_sp.sum(dtype=np.float64))
            c.n_red = float(m_sp[0].sum(dtype=np.float64)) / total
            if abs(total - 1.0) > 1e-12:
                w = w * self.dtype(1.0 / total)
                if self.slots:
                    c.vp = c.vp * self.dtype(1.0 / total)
                    c.vr = c.vr * self.dtype(1.0 / total)
            c.w = w
        n_red = self.n_red = self._red_share()
        self.n_list.append(n_red)
        self.csum.append(self.csum[-1] + n_red)


def _whole(x: float) -> float:
    """``x`` as an int when it is one to 1e-9 (expected alive counts stay integers where the
    schedule makes them certain)."""
    r = round(x)
    return int(r) if abs(x - r) < 1e-9 else float(x)


def expected_failures(ev: FailRobots, alive: float, share: float) -> float:
    """Expected number of robots a ``fail`` event takes from ``alive`` (expected) alive
    robots, ``share`` of which forage the event's task (ignored without a task).

    Without a task the eligible robots are all ``alive`` ones, so the count is
    ``ev.how_many(alive)`` exactly when ``alive`` is a whole number (it is, unless an earlier
    failure was restricted to a task). With a task the eligible robots are, under the
    mean-field closure (robots independent given the share), Binomial(``alive``, ``share``),
    and the result is ``E[ev.how_many(X)]`` (``alive * share`` for ``fraction = 1``). A
    non-integer ``alive`` interpolates linearly between its two neighbouring integers (as if
    the count were spread over them with that mean).
    """
    lo = int(math.floor(alive + 1e-9))
    f = alive - lo if alive - lo > 1e-9 else 0.0

    def at(m: int) -> float:
        if m <= 0:
            return 0.0
        if ev.task is None:
            return float(ev.how_many(m))
        k = np.arange(m + 1)
        pmf = _binom_pmf(m, min(max(share, 0.0), 1.0))
        return float(np.dot(pmf, [ev.how_many(int(x)) for x in k]))

    out = at(lo) if f == 0.0 else (1.0 - f) * at(lo) + f * at(lo + 1)
    return _whole(out)


def _mean_field(sc: Scenario, om: ObservationModel, margin: int = 3,
                exact_pushes: bool = False, precise: bool | None = None,
                closure: str = "slots", exact_poisson: bool = False,
                coupling: str | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step the master equation; return step times (s), red share and cumulative switches.

    ``closure``: ``"slots"`` (default: the slot profiles, :func:`_slot_pushes`; with
    ``exact_poisson=True`` the Poisson mixture of pushes instead of the sub-steps, the
    reference the tests compare with) or ``"urn"``. For the urn closure,
    ``exact_pushes=False`` (used): a full history's Poisson pushes are the urn operator
    ``M(q)`` (cached polynomial in ``q``) preceded by a drift that moves the content by
    ``mu (d_k - k/H)``, the expected difference between the FIFO-aware drop probability
    ``d_k`` (:func:`_drop_red`) and the urn's ``k/H`` - a first-order splitting. ``True``: the
    reference, every step builds ``sum_m pi_m A^m`` with ``d_k`` in each push (slow; the tests
    compare the two).

    The distribution is kept as a contiguous window ``w[s, k_p - pl, k_r - rl]`` over the cells
    up to the last cells carrying more than :data:`_TOL` (only when the grid is large);
    each step the window grows by ``margin`` cells per side (at most the Poisson band width)
    and is trimmed again after the decision. ``precise``: float64 and :data:`_TOL` (True) or
    float32 and :data:`_TOL32` (False); default by grid size. The chain itself is
    :class:`_MeanFieldChain`; swarm events are applied as :func:`_run_chain` says (the red
    share returned jumps at them; :func:`simulate_ode` reads the jumps from there).
    """
    tg, ng, cg, _, _ = _run_chain(sc, om, margin, exact_pushes, precise, closure,
                                  exact_poisson, coupling)
    return tg, ng, cg


def _coupling(closure: str, coupling: str | None) -> str:
    """The coupling in force: ``coupling``, or by default ``"lna"`` for the slot closure and
    ``"fixed"`` for the urn (its numbers are pinned as they were); checked."""
    if coupling is None:
        return "lna" if closure == "slots" else "fixed"
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling = {coupling!r}: must be one of {', '.join(COUPLINGS)}")
    return coupling


@dataclass(frozen=True)
class _Lna:
    """The linear-noise estimate of :func:`lna_kappa`: ``kappa``, and ``acf[tau]``, the
    autocovariance of the swarm's red count at a lag of ``tau`` observations over ``N n (1 -
    n)`` (``acf[0] = kappa``; empty when there is no estimate)."""

    kappa: float
    acf: np.ndarray

    def drift_inflation(self, n: float, h: int, mu: float) -> float:
        """How much more the red count of ``h`` robot-history entries (``mu`` per
        observation) spreads than independent entries because the others' red count
        drifts: ``1 + 2 sum_{k<h} (1 - k/h) corr(k)``, ``corr(k) = acf(k / mu) N / (N -
        1)^2`` the correlation of two entries ``k`` apart (share of the ``N - 1`` others;
        linear interpolation between lags)."""
        if len(self.acf) < 2 or h <= 1 or mu <= 0 or n < 2:
            return 1.0
        k = np.arange(1, h, dtype=np.float64)
        lag = np.minimum(k / mu, len(self.acf) - 1.0)
        corr = np.interp(lag, np.arange(len(self.acf)), self.acf) * n / (n - 1.0) ** 2
        return float(1.0 + 2.0 * np.sum((1.0 - k / h) * corr))


def lna_kappa(sc: Scenario, om: ObservationModel, margin: int = 3,
              exact_poisson: bool = False) -> float:
    """Linear-noise estimate of ``kappa = Var(R) / (N n (1 - n))``, the variance of the
    swarm's red count ``R`` over the binomial's (dimensionless), from the slot chain itself
    (module docstring, approximation (b)); 0 where no robot sees another.

    The chain settles with the scenario's initial swarm and puck shares (no events) for
    :data:`_LNA_SETTLE` spans of the two histories (``(H_r / mu_r + H_p / mu_p) tau``
    seconds each), in float64. From there three copies
    step with the field (the red share the robots see) frozen at its value ``n``: one as it
    is, one with the field raised by :data:`_LNA_DELTA` for the first step (the response
    ``chi_k``: change of a robot's chance to be red ``k`` observations later per unit of
    field), one conditioned on being red (the task autocorrelation ``rho_k = (P(red at k |
    red) - P(red at k)) / (1 - n)``), until both have decayed below :data:`_LNA_STOP` of
    their start / peak (at most :data:`_LNA_MAX` observations). Robots independent given
    the field fluctuate as ``xi`` with spectrum ``N n (1 - n) S(w)``, ``S`` the transform of
    ``rho``; each robot responds to the others, ``dR = xi + chi * dR``, so ``kappa =
    mean(S / |1 - chi(w)|^2) / mean(S)`` (the linear-noise, or random-phase,
    approximation). Why: the robots regulate the red count (``kappa < 1``), so a robot's
    own task says less about the others' than a total fixed at ``N n`` does (``kappa =
    0``), and more than independent robots (``kappa = 1``)."""
    return _lna(sc, om, margin, exact_poisson).kappa


def _lna(sc: Scenario, om: ObservationModel, margin: int = 3,
         exact_poisson: bool = False) -> _Lna:
    """:func:`lna_kappa` with the red count's autocovariance (:class:`_Lna`)."""
    none = _Lna(0.0, np.zeros(0))
    n = sc.robots.count
    if n < 2 or om.robots_mean <= 0 or om.pucks_mean <= 0:
        return none
    pre = sc.copy()
    span = (sc.controller.robot_history / om.robots_mean
            + sc.controller.puck_history / om.pucks_mean) * om.interval_mean
    pre.schedule.events = []
    pre.run.duration = max(_LNA_SETTLE * span, 2.0 * om.interval_mean)
    chain = _MeanFieldChain(pre, om, margin, False, True, "slots", exact_poisson)
    for j in range(1, chain.steps + 1):
        chain.step(j)
    n0 = chain.n_red
    if not 1e-6 < n0 < 1.0 - 1e-6:
        return none
    j = chain.steps   # stepping again at the last step: its puck share, full histories
    ref, pert, cond = (copy.deepcopy(chain) for _ in range(3))
    ref.field = cond.field = n0
    pert.field = n0 + _LNA_DELTA
    for c in cond.cohorts:   # condition on being red
        c.w[1] = 0.0
        c.vp[1] = 0.0
        c.vr[1] = 0.0
    cond.trim_and_normalise()
    chi, rho = [], []
    peak = 0.0
    for _ in range(_LNA_MAX):
        for ch in (ref, pert, cond):
            ch.step(j)
        pert.field = n0
        chi.append((pert.n_red - ref.n_red) / _LNA_DELTA)
        rho.append((cond.n_red - ref.n_red) / (1.0 - n0))
        peak = max(peak, abs(chi[-1]))
        if abs(rho[-1]) < _LNA_STOP and abs(chi[-1]) < _LNA_STOP * peak and len(chi) > 10:
            break
    chi_a, rho_a = np.asarray(chi), np.asarray(rho)
    return _Lna(_lna_ratio(chi_a, rho_a), _lna_acf(chi_a, rho_a))


def _lna_spectra(chi: np.ndarray, rho: np.ndarray, fft) -> tuple[np.ndarray, np.ndarray]:
    """``(S, |1 - chi(w)|^2)`` on the frequencies of ``fft`` (``np.fft.fft`` or ``rfft``) of
    a zero-padded array of at least ``8 m + 2`` points (``m = len(chi)``): ``S`` the
    transform of the autocorrelation ``1, rho_1, rho_2, ...`` (symmetric; clipped at 0 where
    its truncation makes it negative), ``chi(w)`` that of the response ``chi_1, chi_2, ...``
    (causal)."""
    m = len(chi)
    size = 1 << int(math.ceil(math.log2(8 * m + 2)))
    c = np.zeros(size)
    c[0] = 1.0
    c[1:m + 1] = rho
    c[size - m:] = rho[::-1]
    spec = np.maximum(fft(c).real, 0.0)
    x = np.zeros(size)
    x[1:m + 1] = chi
    return spec, np.abs(1.0 - fft(x)) ** 2


def _lna_acf(chi: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """The autocovariance of ``dR = xi + chi * dR`` over ``N n (1 - n)`` at lags ``0..4 m``
    observations (``m = len(chi)``), the inverse transform of ``S / |1 - chi(w)|^2`` (as
    :func:`_lna_ratio`)."""
    spec, gain = _lna_spectra(chi, rho, np.fft.fft)
    return np.fft.ifft(spec / gain).real[:4 * len(chi) + 1] / spec.mean()


def _lna_ratio(chi: np.ndarray, rho: np.ndarray) -> float:
    """``mean(S / |1 - chi(w)|^2) / mean(S)`` over the frequencies of a zero-padded FFT
    (:func:`_lna_spectra`). See :func:`lna_kappa`."""
    spec, gain = _lna_spectra(chi, rho, np.fft.rfft)
    # rfft halves: weight the interior frequencies twice (the full transform's mean); the
    # padded size is even, so the last frequency (Nyquist) is counted once
    wts = np.full(len(spec), 2.0)
    wts[0] = 1.0
    wts[-1] = 1.0
    return float(np.dot(wts, spec / gain) / np.dot(wts, spec))


def _run_chain(sc: Scenario, om: ObservationModel, margin: int = 3,
               exact_pushes: bool = False, precise: bool | None = None, closure: str = "slots",
               exact_poisson: bool = False, coupling: str | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[_Mark],
                          tuple[float, float | None, float]]:
    """Step the chain through the run, applying each swarm event after the last step at or
    before its :func:`~lmms.models.common.event_apply_time` ``t'`` (step ``floor(t' / tau)``).
    ``coupling`` (:data:`COUPLINGS`; default ``"lna"`` for the slot closure, ``"fixed"``
    for the urn): the others' red count given the observer's task, with the spread of
    :func:`lna_kappa` or a fixed total (approximation (b)). Returns step times, red share
    after each step, cumulative switches, one :class:`_Mark` per event applied (the state
    just after it) and ``(kappa used, linear-noise kappa or None, the robot history's drift
    inflation used)``."""
    coupling = _coupling(closure, coupling)
    chain = _MeanFieldChain(sc, om, margin, exact_pushes, precise, closure, exact_poisson)
    kappa_lna = None
    if coupling == "lna":
        est = _lna(sc, om, margin, exact_poisson)
        kappa_lna = est.kappa
        # trusted for a regulated swarm only (module docstring, (b)): above 1 the red count
        # has an amplified collective mode that a per-task offset cannot carry
        if kappa_lna <= 1.0:
            chain.kappa = kappa_lna
            chain.drift = est.drift_inflation(chain.n, chain.hr, chain.mu_r)
            chain._set_density(om, 0)
    duration = float(sc.run.duration)
    pending = [(event_apply_time(sc, ev.time), k, ev) for k, ev in swarm_events(sc)]
    pending = sorted((p for p in pending if p[0] < duration), key=lambda p: (p[0], p[1]))
    marks: list[_Mark] = []
    tau = chain.tau

    def apply_due(j: int) -> None:
        while pending and (j >= chain.steps or
                           int(math.floor(pending[0][0] / tau + 1e-9)) <= j):
            t_apply, _, ev = pending.pop(0)
            chain.apply(ev, j)
            marks.append(_Mark(t_apply, j, chain.n_red, chain.n, chain.pucks, chain.mu_p,
                               chain.mu_r))

    c_grid = np.zeros(chain.steps + 1)
    for j in range(1, chain.steps + 1):
        apply_due(j - 1)
        chain.step(j)
        c_grid[j] = chain.cum
    apply_due(chain.steps)
    n_grid = np.empty(chain.steps + 1)
    n_grid[:] = chain.n_list
    return chain.t_grid, n_grid, c_grid, marks, (chain.kappa, kappa_lna, chain.drift)


@dataclass(frozen=True)
class _Mark:
    """The chain just after a swarm event: when it took effect (s), after which step, the red
    share and expected alive robots then, the puck count and the entry rates in force."""

    time: float
    step: int
    red: float
    alive: float
    pucks: int
    mu_p: float
    mu_r: float


# --------------------------------------------------------------------------------------------
# rate equation


@lru_cache(maxsize=512)
def _log_binom_coef(length: int) -> np.ndarray:
    k = np.arange(length + 1)
    return gammaln(length + 1) - gammaln(k + 1) - gammaln(length - k + 1)


def _binom_pmf(length: int, p: float) -> np.ndarray:
    """Binomial(length, p) pmf over ``0..length``."""
    if p <= 0.0:
        out = np.zeros(length + 1)
        out[0] = 1.0
        return out
    if p >= 1.0:
        out = np.zeros(length + 1)
        out[-1] = 1.0
        return out
    k = np.arange(length + 1)
    return np.exp(_log_binom_coef(length) + k * math.log(p) + (length - k) * math.log1p(-p))


class _RateRHS:
    """Right-hand side of the rate equation, state ``y = (n, C, S)``: red share, its integral
    (for the delayed window mean) and the cumulative expected switches."""

    def __init__(self, sc: Scenario, om: ObservationModel) -> None:
        self.n = sc.robots.count
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.eps = 1.0 / om.interval_mean
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.tp = self.hp / (self.mu_p * self.eps) if self.mu_p > 0 else math.inf
        self.tr = self.hr / (self.mu_r * self.eps) if self.mu_r > 0 else math.inf
        self.starts, fracs = schedule_phases(sc)
        self.red = fracs[:, 0]
        self.mis = misclassify_probability(sc)
        self.rule_kw = _rule_kw(sc)
        self.tables: dict[tuple[int, int], np.ndarray] = {}
        self.segments: list[tuple[float, float, object]] = []   # (t0, t1, OdeSolution)
        self.seg_starts: list[float] = []

    def table(self, lr: int, lp: int) -> np.ndarray:
        """``T[s, k_r, k_p]`` for lengths ``lr``, ``lp`` (s = 0 red leaving, 1 green leaving)."""
        key = (lr, lp)
        t = self.tables.get(key)
        if t is None:
            kr = np.arange(lr + 1)[:, None]
            kp = np.arange(lp + 1)[None, :]
            t = np.stack([rule.switch_probability_counts(kr, lr, kp, lp, **self.rule_kw[0]),
                          rule.switch_probability_counts(lr - kr, lr, lp - kp, lp,
                                                         **self.rule_kw[1])])
            self.tables[key] = t
        return t

    def c_at(self, t: float) -> float:
        """``C(t)`` from the segments already solved (``t`` inside one of them)."""
        i = max(bisect_right(self.seg_starts, t) - 1, 0)
        return float(self.segments[i][2](t)[1])

    @staticmethod
    def _lengths(expected: float, h: int) -> list[tuple[int, float]]:
        """Integer lengths and weights interpolating a non-integer expected length."""
        x = min(float(h), expected)
        lo = int(math.floor(x))
        w = x - lo
        if w < 1e-12 or lo >= h:
            return [(lo, 1.0)]
        return [(lo, 1.0 - w), (lo + 1, w)]

    def averages(self, t: float, n_now: float, c_now: float) -> tuple[float, float]:
        """``(<f_RG>_red, <f_GR>_green)`` at time ``t``."""
        if self.mu_p <= 0 or self.mu_r <= 0:
            return 0.0, 0.0
        # window means
        t0p = max(t - self.tp, 0.0)
        pbar = red_share_mean(self.starts, self.red, t0p, t)
        if t <= 0:
            rbar = n_now
        elif t <= self.tr:
            rbar = c_now / t
        else:
            rbar = (c_now - self.c_at(t - self.tr)) / self.tr
        q_red, q_green = _robot_share_seen(rbar, self.n)
        if self.mis:  # colours misreported (shares as recorded)
            pbar, q_red, q_green = (observed_share(x, self.mis) for x in (pbar, q_red, q_green))
        f_rg = f_gr = 0.0
        for lp, wp in self._lengths(self.mu_p * self.eps * t, self.hp):
            if lp == 0:
                continue
            bp = _binom_pmf(lp, pbar)
            for lr, wr in self._lengths(self.mu_r * self.eps * t, self.hr):
                if lr == 0:
                    continue
                tab = self.table(lr, lp)
                f_rg += wp * wr * float(_binom_pmf(lr, q_red) @ tab[0] @ bp)
                f_gr += wp * wr * float(_binom_pmf(lr, q_green) @ tab[1] @ bp)
        return f_rg, f_gr

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        n_now = min(max(float(y[0]), 0.0), 1.0)
        f_rg, f_gr = self.averages(t, n_now, float(y[1]))
        out = (1.0 - n_now) * f_gr
        back = n_now * f_rg
        return np.array([self.eps * (out - back), n_now, self.n * self.eps * (out + back)])


def _rate(sc: Scenario, om: ObservationModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate the rate equation; return a time grid, red share and cumulative switches."""
    rhs = _RateRHS(sc, om)
    y0 = np.array([initial_red_count(sc) / sc.robots.count, 0.0, 0.0])
    t, ys = _integrate_rate(rhs, y0, float(sc.run.duration), om.interval_mean)
    return t, ys[:, 0], ys[:, 2]


def _integrate_rate(rhs, y0: np.ndarray, duration: float, interval_mean: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Integrate a rate equation ``rhs`` (:class:`_RateRHS` or :class:`_RateRHSK`) from
    ``y0`` over [0, ``duration``] s by the method of steps: segments at most T_r apart and
    cut at every kink of the delayed terms (phase starts, history fill times), each
    segment's dense solution kept in ``rhs.segments`` for the delays; steps no longer than
    one observation interval while the histories fill. Returns the output times (every
    ~5 s) and the states there."""
    cuts = {0.0, duration}
    step = min(rhs.tr, duration)
    if math.isfinite(step) and step > 0:
        cuts.update(np.arange(0.0, duration, step).tolist())
    for t in list(rhs.starts[1:]) + [rhs.tp, rhs.tr]:
        for u in (t, t + rhs.tp):
            if math.isfinite(u) and 0 < u < duration:
                cuts.add(float(u))
    cuts = sorted(cuts)
    y = y0
    t_out = [0.0]
    y_out = [y.copy()]
    fill_end = max(rhs.tp, rhs.tr) if math.isfinite(max(rhs.tp, rhs.tr)) else duration
    for t0, t1 in zip(cuts[:-1], cuts[1:], strict=True):
        max_step = interval_mean if t0 < fill_end else np.inf
        sol = solve_ivp(rhs, (t0, t1), y, method="RK45", rtol=1e-7, atol=1e-10,
                        dense_output=True, max_step=max_step)
        if not sol.success:
            raise RuntimeError(f"rate equation: solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        rhs.segments.append((t0, t1, sol.sol))
        rhs.seg_starts.append(t0)
        y = sol.y[:, -1]
        ts = np.linspace(t0, t1, max(int(math.ceil((t1 - t0) / 5.0)), 1) + 1)[1:]
        t_out.extend(ts.tolist())
        y_out.extend(sol.sol(ts).T)
    return np.asarray(t_out), np.asarray(y_out)


# --------------------------------------------------------------------------------------------
# K > 2 tasks: the rate equation with per-type marginals
#
# The mean-field chain's state, (task, history contents), grows as H^(2(K-1)) with K types;
# for K > 2 the model is the rate equation of the module docstring generalised to K shares:
# each decision draws fresh histories, and each type's count is taken on its own (marginal)
# binomial, Bin(L, share of that type), which is exact for each marginal but drops the
# correlations between the counts of different types (they are multinomial). With
# x_i = share on task i, the leave rate is
#
#     lambda_i = sum_{a, b} Bin(a; L_r, r_i^(i)) Bin(b; L_p, pbar_i) f(a / L_r, T_i(b))
#
# (``r_j^(i)``: task j's share among the robots a robot on i sees, itself excluded;
# ``pbar``: the window-mean puck shares as at K = 2; ``T_i(b) = w_i b / (w_i b + wbar_i
# (L_p - b))``, ``wbar_i`` the mean weight of a non-i puck under ``pbar``: exact for equal
# weights), and a leaver goes to ``j`` with probability proportional to its *expected* deficit
# ``E[max(T_j - R_j, 0)]`` over the same marginals (not the deficit of the very histories that
# made it leave: the closure's second approximation). Then
#
#     dx_j/dt = eps [ sum_{i != j} x_i lambda_i pi_{i->j} - x_j lambda_j ].
#
# What it gives up, beyond the K = 2 rate equation's (fresh histories at every decision: about
# twice the DES's switching rate and more overshoot): the multinomial correlations, and the
# link between why a robot left and where it goes. At K = 2 it is the K = 2 rate equation
# (tests/test_ode.py compares them). Swarm events are refused (as by method="rate").


class _RateRHSK:
    """Right-hand side of the K-task rate equation, state ``y = (x_0..x_{K-1}, C_0..C_{K-1},
    S)``: task shares, their integrals (window means) and the cumulative expected switches."""

    def __init__(self, sc: Scenario, om: ObservationModel) -> None:
        self.k = sc.n_tasks
        self.n = sc.robots.count
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.eps = 1.0 / om.interval_mean
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.tp = self.hp / (self.mu_p * self.eps) if self.mu_p > 0 else math.inf
        self.tr = self.hr / (self.mu_r * self.eps) if self.mu_r > 0 else math.inf
        self.starts, self.fracs = schedule_phases(sc)
        self.mis = misclassify_probability(sc)
        self.fn = rule.get_rule(sc.controller.rule)
        self.w = np.asarray(sc.tasks.task_weights(), dtype=float)
        self.uniform = rule.is_uniform(self.w)
        self.segments: list[tuple[float, float, object]] = []
        self.seg_starts: list[float] = []

    def c_at(self, t: float) -> np.ndarray:
        """``C(t)`` (K,) from the segments already solved."""
        i = max(bisect_right(self.seg_starts, t) - 1, 0)
        return np.asarray(self.segments[i][2](t)[self.k:2 * self.k], dtype=float)

    def target(self, lp: int, j: int, pbar: np.ndarray) -> np.ndarray:
        """``T_j(b)`` for ``b = 0..lp`` puck entries of type j (weights: marginal closure)."""
        b = np.arange(lp + 1, dtype=float)
        if self.uniform:
            return b / lp
        rest = np.delete(pbar, j)
        wr = np.delete(self.w, j)
        wbar = float(np.dot(wr, rest) / rest.sum()) if rest.sum() > 0 else float(wr.mean())
        num = self.w[j] * b
        return num / (num + wbar * (lp - b))

    def rates(self, t: float, x: np.ndarray, c_now: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """``(lambda (K,), pi (K, K))`` at time ``t``: leave rates per observation and
        destination probabilities (rows: from)."""
        k = self.k
        lam = np.zeros(k)
        pi = np.zeros((k, k))
        if self.mu_p <= 0 or self.mu_r <= 0:
            return lam, pi
        t0p = max(t - self.tp, 0.0)
        pbar = np.array([red_share_mean(self.starts, self.fracs[:, j], t0p, t)
                         for j in range(k)])
        if t <= 0:
            rbar = x
        elif t <= self.tr:
            rbar = c_now / t
        else:
            rbar = (c_now - self.c_at(t - self.tr)) / self.tr
        n = self.n
        if n < 2:
            return lam, pi
        # share of task j among the others seen by a robot on task i
        seen = np.clip((n * rbar[None, :] - np.eye(k)) / (n - 1), 0.0, 1.0)
        p_obs = observed_shares(pbar, self.mis)
        seen = observed_shares(seen, self.mis)
        for lp, wp in _RateRHS._lengths(self.mu_p * self.eps * t, self.hp):
            if lp == 0:
                continue
            bp = [_binom_pmf(lp, p_obs[j]) for j in range(k)]
            tj = [self.target(lp, j, p_obs) for j in range(k)]
            for lr, wr in _RateRHS._lengths(self.mu_r * self.eps * t, self.hr):
                if lr == 0:
                    continue
                a = np.arange(lr + 1, dtype=float) / lr
                for i in range(k):
                    br = [_binom_pmf(lr, seen[i, j]) for j in range(k)]
                    f = np.asarray(self.fn(a[:, None], tj[i][None, :]), dtype=float)
                    f = np.broadcast_to(f, (lr + 1, lp + 1))
                    lam_i = float(br[i] @ f @ bp[i])
                    dfc = np.array([0.0 if j == i else float(
                        br[j] @ np.maximum(tj[j][None, :] - a[:, None], 0.0) @ bp[j])
                        for j in range(k)])
                    tot = dfc.sum()
                    row = dfc / tot if tot > 0 else np.where(np.arange(k) == i, 0.0,
                                                             1.0 / (k - 1))
                    lam[i] += wp * wr * lam_i
                    pi[i] += wp * wr * row
        wsum = sum(wp for lp, wp in _RateRHS._lengths(self.mu_p * self.eps * t, self.hp)
                   if lp > 0) * sum(wr for lr, wr in _RateRHS._lengths(
                       self.mu_r * self.eps * t, self.hr) if lr > 0)
        if wsum > 0:
            pi /= wsum
        return lam, pi

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        k = self.k
        x = np.clip(y[:k], 0.0, 1.0)
        lam, pi = self.rates(t, x, y[k:2 * k])
        out = x * lam
        dx = self.eps * (out @ pi - out)
        return np.concatenate([dx, x, [self.n * self.eps * out.sum()]])


def _rate_k(sc: Scenario, om: ObservationModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate the K-task rate equation (method of steps as :func:`_rate`); return a time
    grid (s), the shares ``(T, K)`` and the cumulative expected switches."""
    rhs = _RateRHSK(sc, om)
    k = rhs.k
    x0 = initial_task_counts(sc) / sc.robots.count
    y0 = np.concatenate([x0, np.zeros(k), [0.0]])
    t, ys = _integrate_rate(rhs, y0, float(sc.run.duration), om.interval_mean)
    return t, ys[:, :k], ys[:, 2 * k]


def check_ode_scenario(sc: Scenario) -> None:
    """Fail (ValueError, one line naming the event) unless the ODE level can run ``sc``:
    what both well-mixed models need (:func:`lmms.models.common.check_scenario`) and, with
    K > 2 tasks, no swarm events (``fail``, ``add``, ``pucks``): the K-task chain and rate
    equation give every robot histories of the same age and keep the initial observation
    model. Callers that run several levels (``lmms compare``, ``lmms tradeoff``) call it
    before anything runs."""
    check_scenario(sc)
    if sc.n_tasks > 2 and swarm_events(sc):
        k, ev = swarm_events(sc)[0]
        raise ValueError(
            f"schedule.events[{k}] ({EVENT_ACTIONS[type(ev)]} at t = {ev.time!r} s): the ODE "
            f"for {sc.n_tasks} tasks gives every robot histories of the same age and keeps "
            "the initial observation model, so it takes puck_fractions events only; swarm "
            "events need K = 2 at this level (fail, add, pucks: the embodied and DES levels "
            "take them)")


def _simulate_k(sc: Scenario, obs_model: ObservationModel | None,
                method: str = "mean-field") -> Result:
    """:func:`simulate_ode` for K > 2 tasks: ``method="mean-field"`` the own-count chain
    (:class:`_MeanFieldK`, ``meta["method"]`` ``"mean-field-own"``), ``"rate"`` the K-task
    rate equation (``"rate-marginal"``). Swarm events were refused by
    :func:`simulate_ode` (:func:`check_ode_scenario`)."""
    om = obs_model or ObservationModel.from_scenario(sc)
    t_wall = time.perf_counter()
    times = sample_times(sc)
    wst = window_starts(sc)
    n, k = sc.robots.count, sc.n_tasks
    if method == "mean-field":
        with single_threaded_blas():
            tg, xg, cg = _MeanFieldK(sc, om).run()
    else:
        tg, xg, cg = _rate_k(sc, om)
    frac = np.stack([np.interp(times, tg, xg[:, j]) for j in range(k)], axis=-1)
    frac = np.clip(frac, 0.0, 1.0)
    edges = np.append(wst, wst[-1] + sc.run.switch_window) if len(wst) else np.zeros(1)
    cum = np.interp(edges, tg, cg)
    switches = np.diff(cum)[None, :] if len(wst) else np.zeros((1, 0))
    n_obs = n * sc.run.duration / om.interval_mean
    return Result(
        scenario=sc, times=times, robot_fraction=frac[None].copy(),
        puck_fraction=puck_fractions_at(sc, times)[None].copy(),
        alive=np.full((1, len(times)), n, dtype=np.int64),
        collected=np.zeros((1, len(times), k)), window_starts=wst, switches=switches,
        observations=np.array([n_obs]), pucks_seen=np.array([n_obs * om.pucks_mean]),
        robots_seen=np.array([n_obs * (om.robots_mean if n > 1 else 0.0)]),
        meta={"level": "ode",
              "method": "mean-field-own" if method == "mean-field" else "rate-marginal",
              "seed": None,
              "wall_seconds": time.perf_counter() - t_wall,
              "observation_model": om.as_dict()})


# --------------------------------------------------------------------------------------------
# K > 2 tasks: the mean-field chain over the own type's counts (default)
#
# The K = 2 chain's state per robot is (task s, own-colour puck count, own-colour robot
# count); a robot's leave decision needs nothing else (the rule is of its own task's shares).
# For K > 2 the same state is kept per task - ``w[s, a_p, a_r]``, the mass of robots on s
# with a_p entries of colour s in the puck history and a_r in the robot history - and each
# step is an observation as at K = 2 (urn pushes of the own colour with the current shares;
# filling histories take their expected entries), then the decision: mass ``w f_s`` leaves s.
# What the state cannot say is a leaver's counts of the task it goes to. The closure: the
# ``L - a`` other entries of its histories are split among the other types binomially with
# their shares over the history's span (the puck shares, and the robot shares seen), and the
# destination j is taken with probability proportional to j's deficit ``max(T_j - R_j, 0)``
# *of those counts* - so the arriving mass lands on j's grid where j's deficit was large, as
# at K = 2 (where the split is exact: b = L - a, and this is the K = 2 chain without its
# FIFO-aware drift). The deficits' normaliser sums the other tasks' expected deficits given
# ``a``. Given up: the counts of the non-own, non-destination types are not carried (each
# decision re-draws them binomially), the FIFO-aware drop (the urn's exponential memory),
# and, as at K = 2, spatial and finite-N correlations. Swarm events are refused.


def _split_matrix(h: int, length: int, q: float) -> np.ndarray:
    """``B[a, b] = Bin(b; length - a, q)`` for ``a, b = 0..h`` (0 where ``a > length``)."""
    out = np.zeros((h + 1, h + 1))
    q = min(max(q, 0.0), 1.0)
    for a in range(min(length, h) + 1):
        out[a, :length - a + 1] = _binom_pmf(length - a, q)
    return out


class _MeanFieldK:
    """The K-task own-count chain (section comment above); :meth:`run` returns the step
    times (s), the shares ``(steps + 1, K)`` and the cumulative expected switches."""

    def __init__(self, sc: Scenario, om: ObservationModel) -> None:
        self.sc, self.k, self.n = sc, sc.n_tasks, sc.robots.count
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.tau = om.interval_mean
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.mis = misclassify_probability(sc)
        self.fn = rule.get_rule(sc.controller.rule)
        self.w_task = np.asarray(sc.tasks.task_weights(), dtype=float)
        self.uniform = rule.is_uniform(self.w_task)
        self.steps = int(math.floor(sc.run.duration / self.tau + 1e-9))
        self.t_grid = np.arange(self.steps + 1) * self.tau
        self.p_now = observed_shares(puck_fractions_at(sc, self.t_grid), self.mis)
        self.cond = om.conditional
        c_p = c_r = 0.0
        if self.cond:
            # the own type's recorded share per task (diagonal of the task-conditional model)
            self.bias = float(om.robots_own_bias)
            true = puck_fractions_at(sc, self.t_grid)
            own = np.empty_like(true)
            for row in np.unique(true, axis=0):
                at = (true == row).all(axis=1)
                for t in range(self.k):
                    m = om.puck_means(row, t)
                    own[at, t] = observed_shares(m / m.sum(), self.mis)[t] if m.sum() > 0 \
                        else 0.0
            self.p_own = own
            c_p = urn_repeat(om.repeat_chain("pucks", self.hp))
            c_r = urn_repeat(om.repeat_chain("robots", self.hr))
        else:
            self.p_own = self.p_now
        self.cp = _push_poly(self.hp, self.mu_p, c_p) if self.mu_p > 0 else None
        self.cr = _push_poly(self.hr, self.mu_r, c_r) if self.mu_r > 0 else None
        self.span_p = self.hp / self.mu_p if self.mu_p > 0 else math.inf
        self.span_r = self.hr / self.mu_r if self.mu_r > 0 else math.inf

    def seen(self, x: np.ndarray) -> np.ndarray:
        """``(K, K)``: share of task j among the others, as recorded by a robot on task s."""
        n, k = self.n, self.k
        if n < 2:
            return np.zeros((k, k))
        if self.cond:  # the observer's own task weighted by robots_own_bias
            cnt = np.clip(n * x[None, :] - np.eye(k), 0.0, None)
            cnt = cnt * np.where(np.eye(k) > 0, self.bias, 1.0)
            tot = cnt.sum(axis=1, keepdims=True)
            return observed_shares(np.divide(cnt, tot, out=np.zeros_like(cnt), where=tot > 0),
                                   self.mis)
        return observed_shares(np.clip((n * x[None, :] - np.eye(k)) / (n - 1), 0.0, 1.0),
                               self.mis)

    def target(self, length: int, j: int, p_bar: np.ndarray) -> np.ndarray:
        """``T_j(b)``, ``b = 0..H_p`` (0 past ``length``), weights by the marginal closure."""
        b = np.arange(self.hp + 1, dtype=float)
        if self.uniform:
            t = b / length
        else:
            rest, wr = np.delete(p_bar, j), np.delete(self.w_task, j)
            wbar = float(np.dot(wr, rest) / rest.sum()) if rest.sum() > 0 else float(wr.mean())
            num = self.w_task[j] * b
            den = num + wbar * (length - b)
            t = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
        return np.where(b <= length, t, 0.0)

    @staticmethod
    def _window(values: list[np.ndarray], span: float) -> np.ndarray:
        """Mean of the last ``span`` (observations) entries of ``values``."""
        m = max(1, min(len(values), int(round(span)) if math.isfinite(span) else len(values)))
        return np.mean(values[-m:], axis=0)

    def run(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k, hp, hr = self.k, self.hp, self.hr
        x0 = initial_task_counts(self.sc) / self.n
        w = np.zeros((k, hp + 1, hr + 1))
        w[:, 0, 0] = x0
        xs, cums = [x0.copy()], [0.0]
        seen_hist: list[np.ndarray] = []
        p_hist: list[np.ndarray] = []
        lp = lr = 0
        cum = 0.0
        ap = np.arange(hp + 1, dtype=float)
        for j in range(1, self.steps + 1):
            x = xs[-1]
            q_p = self.p_own[j]
            seen = self.seen(x)
            p_hist.append(self.p_now[j])
            seen_hist.append(seen)
            lp_new = min(hp, round(j * self.mu_p))
            lr_new = min(hr, round(j * self.mu_r))
            for s in range(k):
                if lp == hp and self.cp is not None:
                    w[s] = np.tensordot(q_p[s] ** np.arange(len(self.cp)), self.cp, 1) @ w[s]
                elif lp_new > lp:
                    w[s] = _fill_matrix(hp, lp_new - lp, q_p[s]) @ w[s]
                if lr == hr and self.cr is not None:
                    m_r = np.tensordot(seen[s, s] ** np.arange(len(self.cr)), self.cr, 1)
                    w[s] = w[s] @ m_r.T
                elif lr_new > lr:
                    w[s] = w[s] @ _fill_matrix(hr, lr_new - lr, seen[s, s]).T
            lp, lr = lp_new, lr_new
            if lp > 0 and lr > 0:
                p_bar = self._window(p_hist, self.span_p)
                s_bar = self._window(seen_hist, self.span_r)
                ar = np.arange(hr + 1, dtype=float) / lr
                valid = (ap[:, None] <= lp) & (ar[None, :] <= 1.0)
                tj = [self.target(lp, i, p_bar) for i in range(k)]
                g = [np.where(valid, np.maximum(tj[i][:, None] - ar[None, :], 0.0), 0.0)
                     for i in range(k)]
                arrive = np.zeros_like(w)
                for s in range(k):
                    f = np.asarray(self.fn(ar[None, :], tj[s][:, None]), dtype=float)
                    leave = w[s] * np.where(valid, np.broadcast_to(f, w[s].shape), 0.0)
                    w[s] -= leave
                    cum += self.n * float(leave.sum())
                    others = [i for i in range(k) if i != s]
                    rest_p = max(1.0 - p_bar[s], 1e-12)
                    rest_r = max(1.0 - s_bar[s, s], 1e-12)
                    bp = {i: _split_matrix(hp, lp, p_bar[i] / rest_p) for i in others}
                    br = {i: _split_matrix(hr, lr, s_bar[s, i] / rest_r) for i in others}
                    e = {i: bp[i] @ g[i] @ br[i].T for i in others}
                    tot = sum(e.values())
                    ok = tot > 1e-15
                    m = np.divide(leave, tot, out=np.zeros_like(leave), where=ok)
                    flat = np.where(ok, 0.0, leave) / (k - 1)
                    for i in others:
                        arrive[i] += g[i] * (bp[i].T @ m @ br[i])
                        if flat.any():
                            arrive[i] += bp[i].T @ flat @ br[i]
                w += arrive
            total = float(w.sum())
            if total > 0:
                w /= total
            xs.append(w.sum(axis=(1, 2)))
            cums.append(cum)
        return self.t_grid, np.asarray(xs), np.asarray(cums)
