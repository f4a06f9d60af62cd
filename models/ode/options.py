"""The ODE level's options and what it can run: every option is checked before anything is
computed, whatever the number of tasks, and refused with one line that names the option, the
value and what is allowed."""

from __future__ import annotations

from lmms.models.common import check_scenario, swarm_events
from lmms.scenario import EVENT_ACTIONS, Scenario

#: ``"mean-field"``: the master equation of one robot's task and histories (default);
#: ``"rate"``: the rate equation with freshly drawn histories.
METHODS = ("mean-field", "rate")
#: How the mean-field chain closes a history it cannot hold entry by entry: ``"slots"`` the
#: expected colour of every ring-buffer slot (two tasks), ``"urn"`` an exchangeable urn
#: (the K-task chain's own-colour counts).
CLOSURES = ("slots", "urn")
#: How the mean-field chain takes the observer's own task out of the robots it sees:
#: ``"lna"`` the spread of the others' red count from the chain's linear-noise estimate
#: (two tasks, default), ``"fixed"`` a total fixed at ``N n``.
COUPLINGS = ("lna", "fixed")


def _names(values: tuple[str, ...]) -> str:
    return ", ".join(repr(v) for v in values)


def resolve_options(sc: Scenario, method: str, closure: str | None, coupling: str | None
                    ) -> tuple[str | None, str | None]:
    """Check ``method``, ``closure`` and ``coupling`` for scenario ``sc`` (ValueError, one
    line) and return the closure and coupling in force: ``(None, None)`` for
    ``method="rate"``; for the mean-field method at K = 2 ``"slots"`` and ``"lna"`` by
    default (``"fixed"`` may be asked), at K > 2 ``"slots"`` (or ``"urn"``, the own-count
    chain before the slot closure, kept to compare with) and ``"lna"`` (``"fixed"`` may be
    asked; the urn chain has ``"fixed"`` only). Swarm events at K > 2 need the slot
    closure."""
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {_names(METHODS)}")
    for name, value, allowed in (("closure", closure, CLOSURES),
                                 ("coupling", coupling, COUPLINGS)):
        if value is not None and (not isinstance(value, str) or value not in allowed):
            raise ValueError(f"{name} = {value!r}: must be one of {_names(allowed)} (or None "
                             "for the default)")
    if method == "rate":
        for name, value in (("closure", closure), ("coupling", coupling)):
            if value is not None:
                raise ValueError(f"{name} = {value!r}: only method='mean-field' takes a "
                                 f"{name}; leave it None with method='rate'")
        return None, None
    k = sc.n_tasks
    explicit_coupling = coupling is not None
    have = {"closure": ("slots",) if k == 2 else CLOSURES,
            "coupling": COUPLINGS}
    for name, value in (("closure", closure), ("coupling", coupling)):
        if value is not None and value not in have[name]:
            raise ValueError(f"{name} = {value!r}: the mean-field chain for {k} tasks has "
                             f"{name} {_names(have[name])} only")
    closure, coupling = closure or have["closure"][0], coupling or have["coupling"][0]
    if k > 2 and closure == "urn":
        if coupling == "lna" and explicit_coupling:
            raise ValueError("coupling = 'lna': the urn own-count chain for "
                             f"{k} tasks has coupling 'fixed' only")
        coupling = "fixed"
    if k > 2 and closure == "urn" and swarm_events(sc):
        i, ev = swarm_events(sc)[0]
        raise ValueError(f"schedule.events[{i}] ({EVENT_ACTIONS[type(ev)]} at t = "
                         f"{ev.time!r} s): closure='urn' for {k} tasks gives every robot "
                         "histories of the same age; use closure='slots' (the default)")
    return closure, coupling


def check_ode_scenario(sc: Scenario, will_calibrate: bool = False) -> None:
    """Fail (ValueError, one line) unless the ODE level can run ``sc`` with its default
    options: what both well-mixed models need (:func:`lmms.models.common.check_scenario`;
    ``will_calibrate``: the caller calibrates the observation model first). Callers that
    run several levels (``lmms compare``, ``lmms tradeoff``) call it before anything runs."""
    check_scenario(sc, will_calibrate)


def check_rate_events(sc: Scenario) -> None:
    """Fail (ValueError, one line) if ``sc`` has swarm events: ``method="rate"`` draws every
    robot's histories afresh from the shares and cannot hold robots with histories of
    different ages."""
    if swarm_events(sc):
        k, ev = swarm_events(sc)[0]
        raise ValueError(
            f"schedule.events[{k}] ({EVENT_ACTIONS[type(ev)]} at t = {ev.time!r} s): "
            "method='rate' draws every robot's histories afresh from the shares and cannot "
            "hold robots with histories of different ages; use method='mean-field'")
