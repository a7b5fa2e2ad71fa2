"""calflow from Python: tap a running pipeline's streams into numpy, write a pipeline stage,
apply a calibration. See docs/python.md.

    import calflow
    for batch in calflow.tap("correct", pipeline="demo"):
        print(batch["ax"].mean())
"""

from .calibration import Calibration, CalibrationError, apply, load_calibration
from .ports import PortError
from .records import (
    BY_TYPE_NAME,
    FLAG_CORRECTED,
    FLAG_GAP,
    FLAG_MOTION,
    RECORDS,
    CalibrationRecord,
    LauncherStatus,
    MarkAck,
    NoiseRecord,
    ReferenceRecord,
    RegressorRecord,
    Sample,
    SegmentRecord,
    StageStats,
)
from .stage import Stage, StageError
from .tap import Tap, tap

__all__ = [
    "BY_TYPE_NAME", "FLAG_CORRECTED", "FLAG_GAP", "FLAG_MOTION", "RECORDS", "Calibration",
    "CalibrationError", "CalibrationRecord", "LauncherStatus", "MarkAck", "NoiseRecord",
    "PortError", "ReferenceRecord", "RegressorRecord", "Sample", "SegmentRecord", "Stage", "StageError",
    "StageStats", "Tap", "apply", "load_calibration", "tap",
]
