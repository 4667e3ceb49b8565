"""Step 3 (Section 3.3, Section 6): spline deformation on self-motion parameters
(eqs. 12-14) and the locally optimal sub-task segments.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "segments": ["PathRecord", "SegmentSet", "deform_params", "deform_segments", "same_path",
        "segment_problem"],
    "spline": ["DeformParams", "NodeBranch", "Problem", "SplineCost", "chained_problem",
        "deform", "deform_many", "doubling_estimate", "initial_nodes", "interval_costs",
        "node_spline", "periodic_shift"],
})
