"""Step 1 (Section 3.1): solution-space structure (coregular values, W-sheets), homotopy
classes of sub-task paths, the bb-roadmap and its combinatorics (Section 4).

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "characterize": ["SolutionSpace", "SubtaskLabels", "characterize", "regular_manifolds"],
    "classify": ["SegmentClass", "classify", "locate"],
    "combinatorics": ["SubtaskEdge", "SubtaskSpec", "best_first_routes", "build_bb_roadmap",
        "classes_per_start_node", "cost_to_go", "count_routes", "enumerate_routes", "eq6_count",
        "layers", "min_route_cost", "route_from_numbers", "route_labels", "route_names",
        "route_numbers", "route_physical", "subtask_edges", "subtask_sequence"],
    "homotopy": ["find_crossings"],
    "structure": ["Subtask", "analyse", "bounding_values", "connection_constraint",
        "coregular_values", "grashof_manifolds", "sheets", "singular_configuration"],
})
