"""Dataset format version 1: the data model (:mod:`.model`), the reader (:mod:`.reader`), the validator
(:mod:`.validate`) and the writer (:mod:`.writer`); predictions are :mod:`bevclassic.predictions`.

The format (``docs/dataset-format.md`` of the project, restated in README.md)::

    <dataset>/dataset.json      header: format, version, classes, grid_cells
    <dataset>/samples.jsonl     one sample per line
    <dataset>/maps/<name>.png   base map bitmask + maps/<name>.json georeference
    <dataset>/queries/<id>.png  optional BEV query bitmasks
    <dataset>/sensors/...       optional raw sensor files

Every error names the file, the 1-based line and the key. Unknown keys are kept
(``Sample.extra``) and otherwise ignored, for forward compatibility.

Toolkit extension (ignored by other readers, as the format allows): a sample may
carry ``query_valid``, a single-channel PNG whose non-zero pixels mark where the
query was observed; without it every query pixel counts as observed.
"""
from __future__ import annotations

# every name is kept importable from bevclassic.dataset (README, scripts, plugins and the CLI import them so)
from .._io import MAX_LINE_BYTES, WRITE_LOCK, load_json, read_jsonl  # noqa: F401
from ..predictions import DIGEST_KEY, Hypothesis, Prediction, PredictionWriter, read_predictions
from .model import (FORMAT_NAME, FORMAT_VERSION, PARTIAL_SAMPLES, DatasetHeader, HistoryFrame, Sample,  # noqa: F401
                    _bounds, _num, check_camera_records, read_georeference, sample_paths)
from .reader import PREFLIGHT_MAP_PX, Dataset, UnknownSampleError, png_header, unread_classes_problem  # noqa: F401
from .validate import SWEEP_REACH_M, validate_dataset  # noqa: F401
from .writer import DatasetWriter, inner_file_name  # noqa: F401

__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "DatasetHeader", "HistoryFrame", "Sample", "Dataset",
    "DatasetWriter", "Prediction", "Hypothesis", "read_predictions", "PredictionWriter", "validate_dataset",
    "read_jsonl", "UnknownSampleError", "png_header", "sample_paths", "DIGEST_KEY", "check_camera_records",
    "unread_classes_problem", "inner_file_name", "read_georeference",
]
