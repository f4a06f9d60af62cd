"""lmms: simulate large-scale minimalist multi-robot systems.

Reference system: Jones & Mataric, "Adaptive Division of Labor in Large-Scale Minimalist
Multi-Robot Systems" (IROS 2003). Importing this package has no side effects: Taichi is
initialised only when a simulation runs.

>>> from lmms import Scenario
>>> Scenario.paper(history=30).controller.robot_history
30
"""

from lmms.result import Result
from lmms.runner import simulate
from lmms.scenario import Scenario, ScenarioError, load_scenario
from lmms.version import __version__

__all__ = ["Result", "Scenario", "ScenarioError", "load_scenario", "simulate", "__version__"]
