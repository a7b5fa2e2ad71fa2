#!/usr/bin/env python3
"""Print a running calflow stream from Python, the way `calflow tap` does.

    python tap.py PIPELINE STAGE[/PORT] [--count N | --stall-after N] [--timeout S]

Opens the public stream `calflow/<PIPELINE>/<STAGE>/<PORT>` (PORT defaults to `samples`), a
publish-subscribe service of `Slice[Sample]`, and the event service of the same name that
signals new data (event id 0) and the end of the stream (event id 1). Prints one CSV line
per sample in the sample CSV's columns, those of `calflow tap` and `calflow record`
(`t,ax,ay,az,temp,seq,flags,segment,ref_ax,ref_ay,ref_az`, docs/formats.md) on stdout (floats
in Python's shortest round-trip form, so they parse back to the exact f64 the pipeline sent;
an unknown value as `NaN`), reports gaps in `seq` on stderr, and stops
after N samples or when the stream ends. `--stall-after N` is a stalled reader to test a
pipeline against: after N samples it reads nothing more but stays subscribed until stopped.
Exit status 0 on success, 1 on any error (one line on stderr), 130 on Ctrl-C or SIGTERM.

It waits on a WaitSet with the stream's Listener attached, so it blocks without spinning; the
WaitSet also turns SIGINT/SIGTERM into a clean return. It never touches the pipeline's
`.../lossless` edge: a slow tap loses its own oldest batches, never slows the pipeline.
"""

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import records  # noqa: E402  (ctypes twins of the Rust records)

try:
    import iceoryx2 as iox2
except ImportError:
    sys.exit(
        "tap.py: the iceoryx2 Python package is missing "
        "(python3 -m venv .venv && .venv/bin/pip install iceoryx2==0.10.0)"
    )

# How many batches this tap may hold before it loses its own oldest ones. calflow creates the
# public streams with `subscriber_max_buffer_size` 256 (`Qos::TAP_BUFFER`); asking for more
# than the service allows fails.
TAP_BUFFER = 256

# The sample CSV's columns (docs/formats.md), as `calflow tap` and `calflow record` write them.
HEADER = "t,ax,ay,az,temp,seq,flags,segment,ref_ax,ref_ay,ref_az\n"


def number(v: float) -> str:
    """A float that parses back to the same f64; an unknown one (NaN) as calflow writes it."""
    return "NaN" if math.isnan(v) else repr(v)


def row(s: records.Sample) -> str:
    values = [number(v) for v in (s.t, s.ax, s.ay, s.az, s.temp)]
    values += [str(s.seq), str(s.flags), str(s.segment)]
    values += [number(v) for v in (s.ref_ax, s.ref_ay, s.ref_az)]
    return ",".join(values) + "\n"


class TapError(Exception):
    """An error the user can act on, printed as one line."""


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="tap.py", description="Print a calflow stream of samples as CSV"
    )
    parser.add_argument("pipeline", help="the pipeline's `name`")
    parser.add_argument("stream", help="STAGE or STAGE/PORT (PORT defaults to `samples`)")
    parser.add_argument("--count", type=int, help="stop after this many samples")
    parser.add_argument(
        "--timeout",
        type=float,
        help="fail if nothing arrives for this many seconds (default: wait forever)",
    )
    parser.add_argument(
        "--stall-after",
        type=int,
        metavar="N",
        help="after N samples stop reading, stay subscribed until stopped (a stalled reader)",
    )
    parser.add_argument("--no-header", action="store_true", help="do not print the CSV header")
    args = parser.parse_args(argv)
    for option, value in (("--count", args.count), ("--stall-after", args.stall_after)):
        if value is not None and value < 0:
            parser.error(f"{option} must be >= 0")
    if args.count is not None and args.stall_after is not None:
        parser.error("--count and --stall-after exclude each other")
    if args.timeout is not None and not args.timeout > 0:
        parser.error("--timeout must be > 0")
    return args


def service_name(pipeline, stream):
    stage, _, port = stream.partition("/")
    port = port or "samples"
    if not stage or "/" in port:
        raise TapError(f"`{stream}` is not STAGE or STAGE/PORT")
    if port == "lossless" or stream.endswith("/lossless"):
        raise TapError("`.../lossless` is the pipeline's internal edge; taps read the public stream")
    name = f"calflow/{pipeline}/{stage}/{port}"
    try:
        return name, iox2.ServiceName.new(name)
    except Exception as e:  # SemanticStringError
        raise TapError(f"`{name}` is not a valid iceoryx2 service name ({e})") from None


def open_stream(node, name, service):
    """Opens the data and the event service; both must exist (a wrong name is an error)."""
    try:
        data = (
            node.service_builder(service)
            .publish_subscribe(iox2.Slice[records.Sample])
            .open()
        )
    except iox2.PublishSubscribeOpenError as e:
        reason = str(e)
        if reason == "DoesNotExist":
            raise TapError(
                f"no stream `{name}` (is the pipeline running? `calflow list` shows its streams)"
            ) from None
        if "Incompatible" in reason:
            raise TapError(
                f"stream `{name}` does not carry {records.Sample.type_name()} records ({reason})"
            ) from None
        raise TapError(f"cannot open stream `{name}`: {reason}") from None
    try:
        events = node.service_builder(service).event().open()
    except iox2.EventOpenError as e:
        raise TapError(f"cannot open the event service of `{name}`: {e}") from None
    try:
        subscriber = data.subscriber_builder().buffer_size(TAP_BUFFER).create()
        listener = events.listener_builder().create()
    except (iox2.SubscriberCreateError, iox2.ListenerCreateError) as e:
        raise TapError(f"cannot join stream `{name}`: {e}") from None
    return data, events, subscriber, listener


class Printer:
    """Writes samples as CSV and watches their sequence numbers."""

    def __init__(self, out, wanted):
        self.out = out
        self.wanted = wanted
        self.printed = 0
        self.batches = 0
        self.next_seq = None
        self.lost = 0

    def done(self):
        return self.wanted is not None and self.printed >= self.wanted

    def batch(self, sample):
        # iceoryx2 issue #1533: for a Slice, `payload()` reports its length in bytes; the
        # element count is in the header. Build the view from the header's count instead.
        n = sample.header.number_of_elements
        view = iox2.Slice(sample.payload_ptr, n, records.Sample, owner=sample)
        if n == 0:
            return
        self.batches += 1
        first = view[0].seq
        if self.next_seq is not None and first != self.next_seq:
            if self.batches == 2:
                # The first batch may be the stream's history (history 1): the latest batch
                # sent before this tap joined, possibly long ago. The jump after it is not a
                # loss of this tap.
                print(
                    f"tap: joined the live stream at seq {first} "
                    f"(history batch ended at seq {self.next_seq - 1})",
                    file=sys.stderr,
                )
            elif first > self.next_seq:
                missing = first - self.next_seq
                self.lost += missing
                print(
                    f"tap: gap: {missing} samples lost before seq {first} (tap too slow)",
                    file=sys.stderr,
                )
            else:
                print(
                    f"tap: seq went back from {self.next_seq - 1} to {first} "
                    "(the writer restarted)",
                    file=sys.stderr,
                )
        lines = []
        expected = first
        for i in range(n):
            if self.done():
                break
            s = view[i]
            if s.seq != expected:
                # Within one batch seq is always contiguous; say so if it is not.
                print(f"tap: gap inside a batch: seq {expected} expected, {s.seq} found", file=sys.stderr)
            if s.flags & records.FLAG_GAP:
                print(f"tap: the writer lost samples upstream of seq {s.seq}", file=sys.stderr)
            expected = s.seq + 1
            lines.append(row(s))
            self.printed += 1
        self.next_seq = view[n - 1].seq + 1
        self.out.write("".join(lines))


def drain(subscriber, printer):
    """Prints every batch waiting in the subscriber's buffer."""
    while not printer.done():
        sample = subscriber.receive()
        if sample is None:
            return
        try:
            printer.batch(sample)
        finally:
            sample.delete()  # return the chunk to the publisher at once


def stall(node):
    """Holds the subscription without reading until SIGINT/SIGTERM: the publisher sees a
    reader whose buffer stays full."""
    try:
        while True:
            node.wait(iox2.Duration.from_secs(3600))
    except iox2.NodeWaitFailure:  # a termination request
        return 130


def run(args):
    name, service = service_name(args.pipeline, args.stream)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    data, events, subscriber, listener = open_stream(node, name, service)
    waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
    guard = waitset.attach_notification(listener)
    out = sys.stdout
    printer = Printer(out, args.count if args.stall_after is None else args.stall_after)
    if not args.no_header:
        out.write(HEADER)
    status = 0
    ended = False
    last_data = time.monotonic()
    # With a timeout, wake at least this often to check it; without one, block until an event
    # (or a signal). Either way nothing spins: the WaitSet sleeps in epoll/select.
    cycle = min(args.timeout, 0.5) if args.timeout else 3600.0
    try:
        # History (the latest batch) may already be waiting, delivered without an event.
        drain(subscriber, printer)
        out.flush()
        while not printer.done() and not ended:
            notifications, result = waitset.wait_and_process_with_timeout(
                iox2.Duration.from_secs_f64(cycle)
            )
            if result in (iox2.WaitSetRunResult.Interrupt, iox2.WaitSetRunResult.TerminationRequest):
                status = 130
                break
            woken = any(n.has_event_from(guard) for n in notifications)
            if woken:
                # Take the notifications, or the WaitSet wakes again at once. Data sent before
                # the end marker is already in our buffer, so draining after it loses nothing.
                for activation in listener.try_wait():
                    if activation.id.as_value == records.EVENT_END_OF_STREAM:
                        ended = True
            before = printer.printed
            drain(subscriber, printer)
            out.flush()
            now = time.monotonic()
            if printer.printed > before or ended:
                last_data = now
            elif args.timeout and now - last_data >= args.timeout:
                raise TapError(f"no data on `{name}` for {args.timeout:g} s")
        if args.stall_after is not None and printer.done():
            print(f"tap: stalled after {printer.printed} samples", file=sys.stderr, flush=True)
            status = stall(node)
    finally:
        # Release the ports before the node: if the pipeline has already gone, this process
        # is the last user of the services and removes them as its node goes away.
        guard.delete()
        waitset.delete()
        listener.delete()
        subscriber.delete()
        del data, events, node
    if printer.lost:
        print(f"tap: {printer.lost} samples lost in gaps", file=sys.stderr)
    return status


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    iox2.set_log_level_from_env_or(iox2.LogLevel.Fatal)
    try:
        return run(args)
    except TapError as e:
        print(f"tap.py: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # `| head` closed the pipe: a normal way to stop reading. Point stdout at /dev/null so
        # that Python's final flush does not complain.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # an iceoryx2 error we did not foresee: still one line
        print(f"tap.py: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
