#!/usr/bin/env python3
"""A calflow stage in Python: a running median over the last `window` samples of each axis,
which takes out single-sample spikes (a loose connector, a knock) that a mean would smear.

The output keeps each sample's time, sequence and flags; the first `window - 1` samples after
the start or a gap are the median of what there is so far. The window is saved with the
stage's checkpoint, so a restarted stage goes on exactly where it was.
"""

import numpy as np

import calflow

AXES = ("ax", "ay", "az")


def check(config):
    if config["window"] < 1 or config["window"] % 2 == 0:
        raise ValueError(f"`window` must be an odd number of samples >= 1, not {config['window']}")


stage = calflow.Stage.from_env(keys={"window": 5}, check=check)
window = stage.config["window"]
history = np.empty((0, 3))  # the last window - 1 readings


def median(batch, lost):
    global history
    if lost:
        history = np.empty((0, 3))  # a gap upstream: start afresh
    readings = np.stack([batch[axis] for axis in AXES], axis=1)
    padded = np.concatenate((history, readings))
    # Sample i of the batch is row len(history) + i of `padded`; its window ends there.
    ends = np.arange(len(history), len(padded)) + 1
    medians = np.empty_like(readings)
    short = ends < window  # the first samples after a start or a gap: what there is
    for i in np.flatnonzero(short):
        medians[i] = np.median(padded[: ends[i]], axis=0)
    if not short.all():
        windows = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)
        medians[~short] = np.median(windows[ends[~short] - window], axis=-1)
    out = batch.copy()
    for k, axis in enumerate(AXES):
        out[axis] = medians[:, k]
    history = padded[len(padded) - (window - 1):] if window > 1 else np.empty((0, 3))
    return out


def save():
    return history.tolist()


def restore(saved):
    global history
    history = np.array(saved, dtype=np.float64).reshape(-1, 3)


stage.run_filter(median, save=save, restore=restore)
