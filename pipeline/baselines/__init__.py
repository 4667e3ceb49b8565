"""Reference solvers: the multi-start method of Section 7.3 and the grid DP.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "multistart": ["MultiStartResult", "multistart", "start_configurations"],
    "grid_dp": ["GridDP", "grid_dp", "periodic_dp_work"],
})
