#!/usr/bin/env python3
"""How fast `calflow.tap` reads a stream into numpy, against `calflow tap` in the same run.

    python examples/python/bench_tap.py [--calflow target/release/calflow] [--repeats 5]

Runs a pipeline of one `replay` stage looping a file as fast as it can (`speed = 0`), then,
in turns, reads its public stream for `--seconds` with `calflow.tap` (counting the records
of every array) and with `calflow tap source --format csv` (counting its lines). Prints per
repeat each reader's records per second of wall clock and, for the Python tap, per second of
its own CPU (one core), then the medians and the median of the per-repeat ratios. A reader
that falls behind loses records (the pipeline never waits for a tap); what it received is
what counts. The goal is >= 1 M samples/s into numpy on one core.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import calflow

SAMPLES = 100_000  # rows of the replayed file


def write_pipeline(directory, name):
    with open(os.path.join(directory, "in.csv"), "w") as f:
        f.write("t,ax,ay,az\n")
        f.writelines(f"{i / 1000},{(i % 16) / 16},{-(i % 8) / 4},9.81\n" for i in range(SAMPLES))
    path = os.path.join(directory, "bench.toml")
    with open(path, "w") as f:
        f.write(f'name = "{name}"\n[stages.source]\nkind = "replay"\npath = "in.csv"\n'
                "speed = 0\nloop = true\n")
    return path


def python_tap(name, seconds):
    """Records per wall-clock second and per CPU second of this process."""
    received = 0
    with calflow.tap("source", pipeline=name, timeout=10) as stream:
        next(stream)  # joined: the history batch
        wall, cpu = time.perf_counter(), time.process_time()
        for batch in stream:
            received += len(batch)
            if time.perf_counter() - wall >= seconds:
                break
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return received / wall, received / max(cpu, 1e-9)


def cli_tap(calflow_exe, name, seconds):
    """Records per wall-clock second of `calflow tap`, CSV lines counted here."""
    tap = subprocess.Popen([calflow_exe, "tap", "source", "--pipeline", name, "--format", "csv"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    tap.stdout.readline()  # the header: joined
    received, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        chunk = tap.stdout.read1(1 << 20)
        if not chunk:
            break
        received += chunk.count(b"\n")
    wall = time.perf_counter() - start
    tap.stdout.close()  # a tap blocked on a full pipe then gets EPIPE and stops
    tap.terminate()
    try:
        tap.wait(timeout=5)
    except subprocess.TimeoutExpired:
        tap.kill()
        tap.wait()
    return received / wall


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calflow", default="target/release/calflow")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()
    calflow_exe = os.path.abspath(args.calflow)
    name = f"benchtap_{os.getpid()}"
    with tempfile.TemporaryDirectory() as directory:
        run = subprocess.Popen([calflow_exe, "run", write_pipeline(directory, name),
                                "--status-every", "0"], cwd=directory,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(3)  # every stage ready
            rows = []
            for repeat in range(args.repeats):
                wall, cpu = python_tap(name, args.seconds)
                cli = cli_tap(calflow_exe, name, args.seconds)
                rows.append((wall, cpu, cli))
                print(f"repeat {repeat + 1}: calflow.tap {wall / 1e6:.2f} M/s "
                      f"({cpu / 1e6:.2f} M per CPU-s), calflow tap {cli / 1e6:.2f} M/s, "
                      f"ratio {wall / cli:.2f}", flush=True)
        finally:
            run.send_signal(2)
            run.wait()
    median = [statistics.median(column) for column in zip(*rows)]
    ratio = statistics.median(wall / cli for wall, _, cli in rows)
    print(f"median: calflow.tap {median[0] / 1e6:.2f} M samples/s "
          f"({median[1] / 1e6:.2f} M per CPU-second), calflow tap {median[2] / 1e6:.2f} M/s, "
          f"calflow.tap / calflow tap {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
