"""Step 4 (Sections 3.4, 5.2): the refined path network.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "network": ["Join", "RefinedNetwork", "TWO_PI", "all_optima", "best_segments",
        "choose_parity", "joined_classes", "piece_cost", "planning_need", "refine_network",
        "route_dp", "subtask_edges"],
})
