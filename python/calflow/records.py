"""calflow's stream records as numpy dtypes (and the ctypes types iceoryx2 needs to open a
service), all made from one description per record.

Each description mirrors one `#[repr(C)]` Rust struct (src/runtime/records.rs,
src/runtime/status.rs) field by field, in the same order: adding a field on the Rust side is
one line here. numpy's aligned dtypes and ctypes both lay a struct out as C does, which is
what `#[repr(C)]` gives; tests/python_package.rs compares every size and offset with Rust's.
See docs/records.md for the meaning of every field.
"""

import ctypes

import numpy as np

# Bits of `Sample.flags` (`calflow::runtime::records::flags`).
FLAG_GAP = 1 << 0  # samples were lost just before this one
FLAG_MOTION = 1 << 1  # the motion-segment detector saw this sample in motion
FLAG_CORRECTED = 1 << 2  # values corrected by a calibration or a network
FLAG_OUTSIDE_TEMPERATURE_RANGE = 1 << 3  # a thermal calibration extrapolated beyond its range

# Event ids on a stream's paired event service (`calflow::runtime::port::event`).
EVENT_DATA = 0
EVENT_END_OF_STREAM = 1
EVENT_REPLAY_DONE = 2  # the writer has answered a replay request
EVENT_MAX = 3  # the largest id in use: sizes the event service

U64, U32, I32, F64, U8 = "u64", "u32", "i32", "f64", "u8"

# Record name -> (iceoryx2 type name, fields). A field's type is a scalar, (scalar, count)
# for a fixed array, or the name of another record (nested by value).
DESCRIPTIONS = {
    "Sample": ("calflow::Sample", [
        ("seq", U64), ("t", F64), ("ax", F64), ("ay", F64), ("az", F64), ("temp", F64),
        ("flags", U32), ("segment", U32), ("ref_ax", F64), ("ref_ay", F64), ("ref_az", F64),
    ]),
    "CalibrationRecord": ("calflow::Calibration", [
        ("seq", U64), ("t", F64), ("equations", U64), ("rejected", U64),
        ("t_matrix", (F64, 9)), ("s_matrix", (F64, 9)), ("b", (F64, 3)),
        ("std_t", (F64, 9)), ("std_s", (F64, 9)), ("std_b", (F64, 3)), ("g", F64),
        ("unobservable", U32), ("model", U32), ("references", U64), ("motions", U64),
        ("suspects", U64), ("suspect_reference", U64), ("suspect_t0", F64), ("suspect_t1", F64),
        ("suspect_direction", (F64, 3)), ("suspect_distance", F64), ("suspect_residual", F64),
        ("suspect_score", F64), ("thermal", U32), ("thermal_unobservable", U32),
        ("temp_levels", U32), ("reserved", U32), ("t_ref", F64), ("temp_range", (F64, 2)),
        ("thermal_scale", (F64, 3)), ("thermal_bias", (F64, 3)), ("thermal_bias2", (F64, 3)),
        ("std_thermal_scale", (F64, 3)), ("std_thermal_bias", (F64, 3)),
        ("std_thermal_bias2", (F64, 3)),
    ]),
    "RestFields": ("calflow::Rest", [
        ("t0", F64), ("t1", F64), ("n", U64), ("mean", (F64, 3)), ("std", (F64, 3)),
        ("temp", F64),
    ]),
    "SegmentRecord": ("calflow::Segment", [
        ("seq", U64), ("after_seq", U64), ("kind", U32), ("index", U32), ("t0", F64),
        ("t1", F64), ("rest", "RestFields"),
    ]),
    "RegressorRecord": ("calflow::Regressors", [
        ("seq", U64), ("kind", U32), ("index", U32), ("t0", F64), ("t1", F64),
        ("samples", U64), ("p", (F64, 3)), ("p2", (F64, 3)), ("v", (F64, 3)),
        ("v2", (F64, 3)), ("rest_reading", (F64, 3)), ("sigma_p", (F64, 3)),
        ("sigma_v", (F64, 3)), ("before", "RestFields"), ("after", "RestFields"),
    ]),
    "ReferenceRecord": ("calflow::Reference", [
        ("seq", U64), ("t", F64), ("kind", U32), ("reserved", U32),
        ("direction", (F64, 3)), ("distance", F64), ("id", U64),
    ]),
    "MarkAck": ("calflow::MarkAck", [
        ("seq", U64), ("id", U64), ("reference", U64), ("motions", U64), ("t0", F64),
        ("t1", F64), ("repeated", U32), ("reserved", U32),
    ]),
    "NoiseRecord": ("calflow::Noise", [
        ("seq", U64), ("t", F64), ("samples", U64), ("rate", F64), ("n", (F64, 3)),
        ("std_n", (F64, 3)), ("b", (F64, 3)), ("tau_b", (F64, 3)), ("k", (F64, 3)),
        ("std_k", (F64, 3)), ("walk_needed", F64), ("points", U32), ("reserved", U32),
        ("tau", (F64, 96)), ("adev", (F64, 288)), ("error", (F64, 96)),
    ]),
    "StageStats": ("calflow::StageStats", [
        ("seq", U64), ("t", F64), ("records_in", U64), ("records_out", U64),
        ("gaps", U64), ("lost", U64), ("bad_input", U64), ("rate_in", F64),
        ("rate_out", F64), ("extrapolated", U64),
    ]),
    "StageStatus": ("calflow::StageStatus", [
        ("name", (U8, 32)), ("kind", (U8, 32)), ("pid", U32), ("state", U32),
        ("restarts", U32), ("last_exit", I32),
    ]),
    "LauncherStatus": ("calflow::LauncherStatus", [
        ("seq", U64), ("t", F64), ("launcher_pid", U32), ("stage_count", U32),
        ("stages", ("StageStatus", 32)),
    ]),
}

_NUMPY = {U64: "<u8", U32: "<u4", I32: "<i4", F64: "<f8", U8: "u1"}
_CTYPES = {
    U64: ctypes.c_uint64, U32: ctypes.c_uint32, I32: ctypes.c_int32, F64: ctypes.c_double,
    U8: ctypes.c_uint8,
}


class Record:
    """One record type: its name, its iceoryx2 type name, its numpy dtype and ctypes twin."""

    def __init__(self, name, type_name, dtype, ctype):
        self.name = name
        self.type_name = type_name
        self.dtype = dtype
        self.ctype = ctype
        self.size = dtype.itemsize

    def __repr__(self):
        return f"<calflow record {self.name} ({self.type_name}, {self.size} bytes)>"

    def zeros(self, n):
        """`n` records, every field 0."""
        return np.zeros(n, self.dtype)


def _build():
    records = {}

    def element(kind):
        base, count = kind if isinstance(kind, tuple) else (kind, None)
        if base in DESCRIPTIONS:
            nested = make(base)
            np_type, c_type = nested.dtype, nested.ctype
        else:
            np_type, c_type = np.dtype(_NUMPY[base]), _CTYPES[base]
        if count is None:
            return np_type, c_type
        return (np_type, (count,)), c_type * count

    def make(name):
        if name in records:
            return records[name]
        type_name, fields = DESCRIPTIONS[name]
        np_fields, c_fields = [], []
        for field, kind in fields:
            np_type, c_type = element(kind)
            np_fields.append((field, np_type))
            c_fields.append((field, c_type))
        dtype = np.dtype(np_fields, align=True)
        ctype = type(name, (ctypes.Structure,), {
            "_fields_": c_fields,
            # What the iceoryx2 package takes as the type name (`iceoryx2.get_type_name`).
            "type_name": staticmethod(lambda: type_name),
        })
        if ctypes.sizeof(ctype) != dtype.itemsize:  # numpy and ctypes disagree on C layout
            raise AssertionError(f"{name}: ctypes {ctypes.sizeof(ctype)}, numpy {dtype.itemsize}")
        records[name] = Record(name, type_name, dtype, ctype)
        return records[name]

    for name in DESCRIPTIONS:
        make(name)
    return records


RECORDS = _build()
BY_TYPE_NAME = {r.type_name: r for r in RECORDS.values()}

Sample = RECORDS["Sample"]
CalibrationRecord = RECORDS["CalibrationRecord"]
SegmentRecord = RECORDS["SegmentRecord"]
RegressorRecord = RECORDS["RegressorRecord"]
ReferenceRecord = RECORDS["ReferenceRecord"]
MarkAck = RECORDS["MarkAck"]
NoiseRecord = RECORDS["NoiseRecord"]
StageStats = RECORDS["StageStats"]
LauncherStatus = RECORDS["LauncherStatus"]


def layout():
    """`name size align field offset ...` per record: what the layout test compares."""
    lines = []
    for record in RECORDS.values():
        offsets = " ".join(
            f"{field}:{record.dtype.fields[field][1]}" for field in record.dtype.names
        )
        lines.append(f"{record.type_name} {record.size} {ctypes.alignment(record.ctype)} {offsets}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(layout())
