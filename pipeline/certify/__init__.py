"""The certified lower bound (``bb certify``): self-motion cells, the relaxation's dynamic
program, and certificate-guided repair.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "bound": ["Certificate", "DIST_SAFETY", "IMAGE_OFFSETS", "Metric", "Prepared", "certify",
        "cheapest_path", "chord_cost", "path_in_tube"],
    "cells": ["BOX", "POINT", "TWO_PI", "absolute_metric", "configurations", "cover",
        "coverage_threshold", "joint_to_absolute", "point_cells", "split"],
    "limited": ["LimitCut", "outside_limits", "path_violation", "value_ranges"],
    "repair": ["Repaired", "certify_with_repair"],
})
