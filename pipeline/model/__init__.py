"""Models, no algorithm knowledge: robots (the Manipulator protocol and planar arms), the task,
per-stage parameters, user-facing errors.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "errors": ["ArtifactError", "BBError", "InputError"],
    "params": ["CertifyParams", "DeformSettings", "DeformStageParams", "OptimizeParams",
        "PlanParams", "RefineParams", "RoadmapParams", "STAGE_PARAMS", "TaskParams",
        "attribute_docs", "markdown_table", "params_dict", "parse_params"],
    "robots": ["Manipulator", "PAPER_LINKS", "PlanarArm", "PlanarThreeR", "check_weight_matrix",
        "is_planar_3r", "paper_arm", "require_planar_3r", "transmission_weights",
        "wrist_reduction"],
    "task": ["Boundary", "Task", "TaskPath", "load_task", "parse_task", "sha256_of"],
})
