"""Step 5 (Section 3.5): cost bounds and the ordered search for the best complete path.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "bounds": [],
    "optimize": ["Deformed", "OptimizeResult", "block_minima", "boundary_graph",
        "cheapest_rank_vectors", "class_problems", "deform_and_measure", "edge_nodes",
        "fixed_end_nodes", "optimize", "restricted_cost", "route_problem"],
})
