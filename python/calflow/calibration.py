"""Calibration files (docs/formats.md, schema 1 and 2) and the model `a = T·E + S·(E∘E) + b`
(src/calib/model.rs), the same as `calflow apply --calibration`."""

import json
import math

import numpy as np

SCHEMA = 3  # the newest layout calflow reads (3: a thermal calibration, docs/thermal.md)
STANDARD_GRAVITY = 9.80665


class CalibrationError(Exception):
    """A calibration file that cannot be used; the message names the file."""


class Calibration:
    """`T` and `S` (3×3, row-major as in the file), `b` (3) and `g`, plus the whole file as
    read (`fields`)."""

    def __init__(self, T, S, b, g=STANDARD_GRAVITY, fields=None):
        self.T = np.array(T, dtype=np.float64).reshape(3, 3)
        self.S = np.array(S, dtype=np.float64).reshape(3, 3)
        self.b = np.array(b, dtype=np.float64).reshape(3)
        self.g = float(g)
        self.fields = fields or {}

    def __repr__(self):
        return f"Calibration(T={self.T.tolist()}, S={self.S.tolist()}, b={self.b.tolist()})"


def _matrix(path, doc, key, shape):
    if key not in doc:
        raise CalibrationError(f"{path}: missing field `{key}`")
    try:
        value = np.array(doc[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: `{key}` is not an array of numbers") from None
    if value.shape != shape:
        raise CalibrationError(f"{path}: `{key}` must be {'x'.join(map(str, shape))}, "
                               f"not {'x'.join(map(str, value.shape)) or 'a number'}")
    if not np.all(np.isfinite(value)):
        raise CalibrationError(f"{path}: `{key}` is not finite")
    return value


def load_calibration(path):
    """Reads a calibration JSON as `calflow apply` does: refuses a newer schema, a missing
    or non-finite `T`, `S`, `b`, and a `g` that is not a positive number."""
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        doc = json.loads(text)
    except ValueError as e:
        raise CalibrationError(f"{path}: {e}") from None
    if not isinstance(doc, dict):
        raise CalibrationError(f"{path}: not a calibration (a JSON object)")
    schema = doc.get("schema", 1)
    if not isinstance(schema, int) or isinstance(schema, bool):
        raise CalibrationError(f"{path}: `schema` must be an integer")
    if schema > SCHEMA:
        raise CalibrationError(f"{path}: calibration schema {schema} is newer than this "
                               f"calflow reads (1 to {SCHEMA})")
    if "thermal" in doc:
        raise CalibrationError(f"{path}: a thermal calibration (`thermal`, schema 3): this "
                               "package does not apply its temperature terms; use calflow apply "
                               "or the correct stage")
    T = _matrix(path, doc, "T", (3, 3))
    S = _matrix(path, doc, "S", (3, 3))
    b = _matrix(path, doc, "b", (3,))
    g = doc.get("g", STANDARD_GRAVITY)
    if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g):
        raise CalibrationError(f"{path}: `g` is not finite")
    if g <= 0:
        raise CalibrationError(f"{path}: `g` must be a positive number of m/s^2, not {g}")
    return Calibration(T, S, b, g, doc)


def apply(calibration, samples):
    """The corrected specific force for raw readings `samples`: an (n, 3) array, or a
    structured array with `ax`, `ay`, `az` (a `calflow.Sample` batch), which comes back as
    a copy with the corrected values and the CORRECTED flag."""
    from .records import FLAG_CORRECTED

    samples = np.asarray(samples)
    if samples.dtype.names is not None:
        e = np.stack([samples["ax"], samples["ay"], samples["az"]], axis=-1).astype(np.float64)
        a = apply(calibration, e)
        out = samples.copy()
        out["ax"], out["ay"], out["az"] = a[..., 0], a[..., 1], a[..., 2]
        if "flags" in samples.dtype.names:
            out["flags"] |= FLAG_CORRECTED
        return out
    e = samples.astype(np.float64)
    if e.shape[-1] != 3:
        raise ValueError(f"readings must have 3 axes, not shape {e.shape}")
    return e @ calibration.T.T + (e * e) @ calibration.S.T + calibration.b
