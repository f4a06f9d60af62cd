"""lmms: simulate large-scale minimalist multi-robot systems.

Reference system: Jones & Mataric, "Adaptive Division of Labor in Large-Scale Minimalist
Multi-Robot Systems" (IROS 2003). Importing this package has no side effects: Taichi is
initialised only when a simulation runs.

>>> from lmms import Scenario
>>> Scenario.paper(history=30).controller.robot_history
30
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from lmms.version import __version__

__all__ = ["Result", "Scenario", "ScenarioError", "load_scenario", "simulate", "__version__"]

#: where each public name lives; imported on first use (PEP 562), so that ``import lmms``, and
#: a command that needs none of them (``lmms --help``), pays only for what it touches
_LAZY = {"Result": "lmms.result", "simulate": "lmms.runner", "Scenario": "lmms.scenario",
         "ScenarioError": "lmms.scenario", "load_scenario": "lmms.scenario"}

if TYPE_CHECKING:
    from lmms.result import Result
    from lmms.runner import simulate
    from lmms.scenario import Scenario, ScenarioError, load_scenario


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'lmms' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
