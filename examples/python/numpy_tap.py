#!/usr/bin/env python3
"""Read a running calflow stream into numpy with the calflow package, and print it as CSV.

    python numpy_tap.py PIPELINE STAGE[/PORT] [--count N] [--timeout S]

Any record type: the columns are the record's fields (arrays flattened, `t_matrix_0`, ...),
floats in Python's shortest round-trip form. Stops after N records or at the end of the
stream; says on stderr how many records this tap lost (it was too slow: the pipeline never
waits for a tap). Exit 1 with one line on any error.
"""

import argparse
import sys

import numpy as np

import calflow


def columns(batch):
    """(name, 1-d array) for every scalar of the record, arrays flattened."""
    out = []
    for name in batch.dtype.names:
        values = batch[name]
        if values.ndim == 1:
            out.append((name, values))
        elif values.dtype.names is None:
            flat = values.reshape(len(batch), -1)
            out.extend((f"{name}_{i}", flat[:, i]) for i in range(flat.shape[1]))
    return out


def main():
    parser = argparse.ArgumentParser(prog="numpy_tap.py", description=__doc__.split("\n")[0])
    parser.add_argument("pipeline")
    parser.add_argument("stream", help="STAGE or STAGE/PORT (PORT defaults to `samples`)")
    parser.add_argument("--count", type=int, help="stop after this many records")
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="fail after this many seconds without data (10)")
    args = parser.parse_args()
    printed = 0
    try:
        with calflow.tap(args.stream, pipeline=args.pipeline, timeout=args.timeout) as stream:
            for batch in stream:
                if args.count is not None:
                    batch = batch[: args.count - printed]
                fields = columns(batch)
                if printed == 0:
                    print(",".join(name for name, _ in fields))
                rows = zip(*(values.tolist() for _, values in fields))
                sys.stdout.write("".join(",".join(map(repr, row)) + "\n" for row in rows))
                printed += len(batch)
                if args.count is not None and printed >= args.count:
                    break
            lost = stream.lost
    except (calflow.PortError, TimeoutError) as e:
        print(f"numpy_tap.py: {e}", file=sys.stderr)
        return 1
    print(f"numpy_tap.py: {printed} records, {lost} lost", file=sys.stderr)
    return 0


if __name__ == "__main__":
    np.set_printoptions(floatmode="unique")
    sys.exit(main())
