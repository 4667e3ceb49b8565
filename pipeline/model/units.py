"""Physical time.  bb plans over normalised time t ∈ [0, 1]; a task takes ``path.duration``
= D seconds, τ = D·t.  With q' = dq/dt, the joint velocity is dq/dτ = q'/D and the
acceleration d²q/dτ² = q''/D², and the cost

    G_D = ∫₀^D ½ (dq/dτ)ᵀ W (dq/dτ) dτ = G₁ / D,

so the optimal joint path as a curve (and its class, its rank, every bound's ratio to it) is
the same for every duration; only its timing and its cost change.  Artifacts therefore
hold G₁ (D = 1) and ignore the duration (changing it reuses every stage), and the costs a
user sees are divided by D here, where they leave the pipeline.
"""

from __future__ import annotations

from typing import Any

# summary fields that hold a cost (or a list of costs, or a cost difference): each is G₁ in
# an artifact and G₁/D where a user reads it; tests/model/test_units.py checks that every
# numeric field of every stage's summary is either here or in NOT_COSTS
COSTS = frozenset({
    "best_cost", "cost", "costs", "first_upper_bound", "stop_bound", "lower_bound", "upper",
    "lower", "seed_cost", "deformed_cost", "cheapest_cost", "cost_range_before",
    "cost_range_after", "initial_cost", "bb_discrete", "dp_cost", "quick_cost",
})


def cost(value: float, duration: float) -> float:
    """G₁ → G_D (the cost of the same joint path run over ``duration`` seconds)."""
    return value / duration


def costs_of(summary: Any, duration: float) -> Any:
    """``summary`` with every field named in :data:`COSTS` divided by ``duration`` (nested
    mappings and lists followed; None, NaN and non-numbers left alone)."""
    if duration == 1.0:
        return summary
    return _scaled(summary, duration, False)


def _scaled(obj: Any, duration: float, is_cost: bool) -> Any:
    if isinstance(obj, dict):
        return {k: _scaled(v, duration, k in COSTS) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_scaled(v, duration, is_cost) for v in obj]
    if is_cost and isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return obj / duration
    return obj
