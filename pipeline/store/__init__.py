"""Artifacts on disk and how stages run: the record codec, the content digest, the declared
records, the cached-stage runner, the stage glue, executors.

Public API below (imported on first use, see :mod:`pipeline.lazy`)."""

from pipeline.lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "analysis": [],
    "artifacts": ["SCHEMA_VERSIONS", "STAGE_FILES", "examine", "open_info", "provenance",
        "read_artifact", "recompute_command", "staleness", "write_artifact"],
    "codec": ["CodecError", "Ragged", "Table", "col"],
    "digest": ["content_digest"],
    "executors": ["DaskExecutor", "EXECUTORS", "Executor", "ProcessExecutor", "SerialExecutor",
        "make_executor"],
    "records": [],
    "runner": ["STAGES"],
    "stages": ["network_record", "node_samples", "path_records", "segment_dicts",
        "segments_record"],
})
