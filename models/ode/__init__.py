"""Macroscopic models: the expected share of robots on each task, without simulating robots.

After Lerman, Jones, Galstyan & Mataric (IJRR 2006), for the well-mixed world of
:mod:`lmms.models.des` (the same :class:`~lmms.models.common.ObservationModel`). The
derivations, the approximations and what they cost are in docs/explanation/mean-field.md;
each part of this package is one idea of it:

- :mod:`~lmms.models.ode.simulate`: the entry point :func:`simulate_ode` and its Result;
- :mod:`~lmms.models.ode.options`: the options and scenario checks (every K);
- :mod:`~lmms.models.ode.tables`: probability tables shared by the models;
- :mod:`~lmms.models.ode.slots` and :mod:`~lmms.models.ode.urn`: the history closures;
- :mod:`~lmms.models.ode.chain` and :mod:`~lmms.models.ode.cohort`: the two-task
  mean-field chain (one observation a step) and its cohorts;
- :mod:`~lmms.models.ode.chain_k`: the mean-field chain for K > 2 tasks (slot closure);
- :mod:`~lmms.models.ode.events`: swarm events and the outputs between them;
- :mod:`~lmms.models.ode.lna`: the linear-noise coupling to the others' red count;
- :mod:`~lmms.models.ode.run`: the two-task run (coupling, events, steady fast-forward);
- :mod:`~lmms.models.ode.modal`: the modal fast-forward (a settling approach continued in
  one jump);
- :mod:`~lmms.models.ode.rate`: the rate equations (two and K tasks);
- :mod:`~lmms.models.ode.tasks`: the split closure and the urn own-count chain (K > 2).
"""

from lmms.models.ode.events import expected_failures
from lmms.models.ode.lna import lna_kappa
from lmms.models.ode.options import CLOSURES, COUPLINGS, METHODS, check_ode_scenario
from lmms.models.ode.simulate import simulate_ode
from lmms.models.ode.urn import urn_inflation, urn_repeat

__all__ = ["CLOSURES", "COUPLINGS", "METHODS", "check_ode_scenario", "expected_failures",
           "lna_kappa", "simulate_ode", "urn_inflation", "urn_repeat"]
