"""One typed configuration per component, with the paper's defaults."""

from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.tube import ElasticConfig, HullConfig, TubeConfig

__all__ = ["ElasticConfig", "HullConfig", "PlannerConfig", "TubeConfig"]
