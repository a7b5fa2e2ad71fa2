#!/usr/bin/env python3
"""A calflow stage in Python: every axis times `gain`. The smallest filter there is.

    [stages.double]
    kind = "command"
    executable = "gain.py"      # relative to the pipeline file; python3 from PATH
    input = "source"
    gain = 2.0
"""

import calflow

stage = calflow.Stage.from_env(keys={"gain": float})
gain = stage.config["gain"]


def amplify(batch, lost):
    for axis in ("ax", "ay", "az"):
        batch[axis] *= gain
    return batch


stage.run_filter(amplify)
