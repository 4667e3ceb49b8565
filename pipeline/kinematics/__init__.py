"""Kinematics every step shares: self-motion tracing (eqs. 7-8), the instantaneous planner
(eqs. 2, 9-11), sampled joint paths, and end pinning for fixed and periodic ends.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "boundary": ["BLEND", "Unpinnable", "blend_weight", "blend_windows", "blended_moves",
        "containing_sets", "end_moves", "pin_fixed", "pin_periodic"],
    "jointpath": ["cost", "hermite", "piecewise_cost"],
    "planner": ["SingularityError", "bidirectional", "qdot", "resolve", "scaling"],
    "selfmotion": ["SelfMotionPath", "TWO_PI", "analytic_configurations", "nearest_on",
        "nearest_on_many", "newton_project", "numeric_manifolds", "singular_directions",
        "torus_distance", "trace_batch", "trace_branches", "trace_fixed", "trace_manifolds",
        "wrap"],
})
