"""allantools (PyPI) on the same recording as benches/allan.rs: the overlapping Allan
deviation of each axis at the given taus, timed over repeats, with the process's peak RSS.

    python benches/allan_reference.py FILE.csv RATE TAU,TAU,... REPEATS

Prints one JSON line: seconds per repeat (all three axes), samples, peak RSS in KiB, and the
deviations of the last repeat (per axis, one per tau) for benches/allan.rs to compare.
"""

import json
import resource
import sys
import time

import allantools
import numpy as np


def main():
    path, rate, taus, repeats = sys.argv[1], float(sys.argv[2]), sys.argv[3], int(sys.argv[4])
    taus = np.array([float(t) for t in taus.split(",")])
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(1, 2, 3))
    seconds = []
    adev = []
    for _ in range(repeats):
        start = time.perf_counter()
        adev = []
        for axis in range(3):
            _, dev, _, _ = allantools.oadev(data[:, axis], rate=rate, data_type="freq", taus=taus)
            adev.append(dev.tolist())
        seconds.append(time.perf_counter() - start)
    print(json.dumps({
        "seconds": seconds,
        "samples": len(data),
        "peak_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
        "adev": adev,
    }))


if __name__ == "__main__":
    main()
