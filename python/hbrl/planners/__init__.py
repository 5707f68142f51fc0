"""The planners of Phase 1 and the planner in the loop of Phase 2.

`pathmi` (PathMI scoring, the paper's eqs. (candidate_path)-(xi_definition), and the service
terms of ``pathmi_service``), `catalog` (the planner classes PathMI, PathMIService, UCB,
Lawnmower and RandomPlanner, and their registry `PLANNERS`, `make_planner`) and `oracle` (the
upper reference that reads the true intensities; registered lazily, not imported here).

This package's face is the SPEC's stable API: ``from hbrl.planners import pathmi_scores`` (SPEC
section 6) and the registry, re-exported from the two modules.
"""

from hbrl.planners.catalog import (
    LAZY_PLANNERS,
    PLANNERS,
    UCB,
    Lawnmower,
    PathMI,
    PathMIService,
    Planner,
    RandomPlanner,
    make_planner,
    planner_class,
    planner_names,
)
from hbrl.planners.pathmi import (
    DIRECTIONS,
    EPS,
    HOVER,
    PathMIParams,
    ServiceTerms,
    pathmi_actions,
    pathmi_scores,
    pathmi_service_scores,
)

__all__ = [
    "DIRECTIONS", "EPS", "HOVER", "LAZY_PLANNERS", "PLANNERS", "UCB", "Lawnmower", "PathMI",
    "PathMIParams", "PathMIService", "Planner", "RandomPlanner", "ServiceTerms", "make_planner",
    "pathmi_actions", "pathmi_scores", "pathmi_service_scores", "planner_class", "planner_names",
]
