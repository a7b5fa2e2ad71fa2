"""ctypes twins of calflow's stream records (`src/runtime/records.rs`).

Each class mirrors one `#[repr(C)]` Rust struct field by field, in the same order, and carries
the same iceoryx2 type name through the static `type_name()` method that the iceoryx2 Python
package looks for (`iceoryx2.get_type_name`). A service opened with a different name, size or
alignment is refused by iceoryx2, so a mismatch is an error at `open()`, never garbage.

See `docs/records.md` for the meaning of every field.
"""

import ctypes

# Bits of `Sample.flags` (`calflow::runtime::records::flags`).
FLAG_GAP = 1 << 0  # samples were lost just before this one
FLAG_MOTION = 1 << 1  # the motion-segment detector saw this sample in motion
FLAG_CORRECTED = 1 << 2  # values corrected by a calibration or a network
FLAG_OUTSIDE_TEMPERATURE_RANGE = 1 << 3  # a thermal calibration extrapolated beyond its range

# Event ids on a stream's paired event service (`calflow::runtime::port::event`).
EVENT_DATA = 0  # new data was sent
EVENT_END_OF_STREAM = 1  # the writer has sent its last record


class Sample(ctypes.Structure):
    """One accelerometer sample: Rust `calflow::runtime::records::Sample`, 80 bytes."""

    _fields_ = [
        ("seq", ctypes.c_uint64),  # sequence number on this port, +1 per record
        ("t", ctypes.c_double),  # time, seconds (source clock)
        ("ax", ctypes.c_double),  # specific force, m/s^2 (raw or corrected)
        ("ay", ctypes.c_double),
        ("az", ctypes.c_double),
        ("temp", ctypes.c_double),  # temperature, degC; NaN when the source has none
        ("flags", ctypes.c_uint32),  # FLAG_* bits
        ("segment", ctypes.c_uint32),  # index of the rest/motion segment (detector)
        ("ref_ax", ctypes.c_double),  # reference specific force, m/s^2; NaN when unknown
        ("ref_ay", ctypes.c_double),
        ("ref_az", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "calflow::Sample"

    def __str__(self) -> str:
        return (
            f"Sample {{ seq: {self.seq}, t: {self.t}, a: [{self.ax}, {self.ay}, {self.az}], "
            f"temp: {self.temp}, flags: {self.flags:#x}, segment: {self.segment}, "
            f"reference: [{self.ref_ax}, {self.ref_ay}, {self.ref_az}] }}"
        )


class CalibrationRecord(ctypes.Structure):
    """The estimator's current calibration: Rust `CalibrationRecord`, 664 bytes.

    `a = T·E + S·(E∘E) + b` with `T` and `S` row-major; with thermal terms
    (`thermal` 1 or 2), `T_ii` and `b_i` move with `ΔT = temp − t_ref` (docs/thermal.md).
    """

    _fields_ = [
        ("seq", ctypes.c_uint64),  # sequence number on this port
        ("t", ctypes.c_double),  # time of the last equation's data, s
        ("equations", ctypes.c_uint64),  # equations used so far
        ("rejected", ctypes.c_uint64),  # equations rejected so far
        ("t_matrix", ctypes.c_double * 9),  # T, row-major
        ("s_matrix", ctypes.c_double * 9),  # S, row-major
        ("b", ctypes.c_double * 3),  # bias, m/s^2
        ("std_t", ctypes.c_double * 9),  # standard deviation of each T entry
        ("std_s", ctypes.c_double * 9),  # standard deviation of each S entry
        ("std_b", ctypes.c_double * 3),  # standard deviation of each b entry
        ("g", ctypes.c_double),  # gravity the calibration assumes, m/s^2
        ("unobservable", ctypes.c_uint32),  # bit i: parameter i still at its prior
        ("model", ctypes.c_uint32),  # 0 linear, 1 quadratic, 2 full
        ("references", ctypes.c_uint64),  # references received so far (file or marks)
        ("motions", ctypes.c_uint64),  # motions the detector has reported so far
        ("suspects", ctypes.c_uint64),  # slides whose residual is an outlier
        ("suspect_reference", ctypes.c_uint64),  # the worst of them, from 1 (0: none)
        ("suspect_t0", ctypes.c_double),  # its motion's start, s
        ("suspect_t1", ctypes.c_double),  # its motion's end, s
        ("suspect_direction", ctypes.c_double * 3),  # its reference's rail direction
        ("suspect_distance", ctypes.c_double),  # its reference's distance, m
        ("suspect_residual", ctypes.c_double),  # its position residual, m
        ("suspect_score", ctypes.c_double),  # its modified z-score among the slides
        ("thermal", ctypes.c_uint32),  # 0 none, 1 linear, 2 quadratic
        ("thermal_unobservable", ctypes.c_uint32),  # bit i: thermal term i poorly determined
        ("temp_levels", ctypes.c_uint32),  # distinct rest temperatures (0: none known)
        ("reserved", ctypes.c_uint32),  # zero
        ("t_ref", ctypes.c_double),  # the temperature T, S and b hold at, °C
        ("temp_range", ctypes.c_double * 2),  # lowest and highest rest temperature, °C (NaN: none)
        ("thermal_scale", ctypes.c_double * 3),  # slope of T_xx, T_yy, T_zz, 1/°C
        ("thermal_bias", ctypes.c_double * 3),  # slope of the bias, m/s^2/°C
        ("thermal_bias2", ctypes.c_double * 3),  # curvature of the bias, m/s^2/°C²
        ("std_thermal_scale", ctypes.c_double * 3),  # their standard deviations
        ("std_thermal_bias", ctypes.c_double * 3),
        ("std_thermal_bias2", ctypes.c_double * 3),
    ]

    @staticmethod
    def type_name() -> str:
        return "calflow::Calibration"


class ReferenceRecord(ctypes.Structure):
    """A reference given live (`calflow mark`): Rust `ReferenceRecord`, 64 bytes.

    Publish it on `calflow/<pipeline>/_operator/marks/lossless`; the estimator takes a mark
    once by its `id` (0: no id, always taken) and answers on `calflow/<pipeline>/_operator/acks`.
    """

    _fields_ = [
        ("seq", ctypes.c_uint64),  # sequence number (per writer; not checked)
        ("t", ctypes.c_double),  # wall-clock time it was given, s (Unix)
        ("kind", ctypes.c_uint32),  # 0 slide, 1 pose, 2 ignore
        ("reserved", ctypes.c_uint32),  # zero
        ("direction", ctypes.c_double * 3),  # slide: unit direction; pose: the face up
        ("distance", ctypes.c_double),  # slide: metres, signed
        ("id", ctypes.c_uint64),  # the mark's id
    ]

    @staticmethod
    def type_name() -> str:
        return "calflow::Reference"


class MarkAck(ctypes.Structure):
    """The estimator's answer to a mark: Rust `MarkAck`, 56 bytes."""

    _fields_ = [
        ("seq", ctypes.c_uint64),  # sequence number on this port
        ("id", ctypes.c_uint64),  # the mark's id
        ("reference", ctypes.c_uint64),  # its number among the references, from 1
        ("motions", ctypes.c_uint64),  # motions reported when it was taken
        ("t0", ctypes.c_double),  # its motion's span, s; NaN until seen
        ("t1", ctypes.c_double),
        ("repeated", ctypes.c_uint32),  # 1: the id had been taken already
        ("reserved", ctypes.c_uint32),  # zero
    ]

    @staticmethod
    def type_name() -> str:
        return "calflow::MarkAck"


# The Rust sizes (`core::mem::size_of`), checked by tests/python_tap.rs on the Rust side too.
assert ctypes.sizeof(Sample) == 80, ctypes.sizeof(Sample)
assert ctypes.alignment(Sample) == 8
assert ctypes.sizeof(CalibrationRecord) == 664, ctypes.sizeof(CalibrationRecord)
assert ctypes.alignment(CalibrationRecord) == 8
assert ctypes.sizeof(ReferenceRecord) == 64, ctypes.sizeof(ReferenceRecord)
assert ctypes.sizeof(MarkAck) == 56, ctypes.sizeof(MarkAck)

# Records by iceoryx2 type name, for a tool that finds the type of a stream at run time.
BY_TYPE_NAME = {
    cls.type_name(): cls for cls in (Sample, CalibrationRecord, ReferenceRecord, MarkAck)
}
