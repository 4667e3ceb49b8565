"""Step 2 (Section 3.2): the initial path network.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "initial_paths": ["Network", "build_attempts", "plan_attempts", "plan_network",
        "sample_nodes"],
    "strips": [],
})
