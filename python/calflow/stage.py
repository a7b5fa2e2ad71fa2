"""A calflow pipeline stage written in Python: the same contract as a Rust stage
(`src/runtime/stage.rs`, `driver.rs`, `filter.rs`; docs/python.md describes it).

    stage = calflow.Stage.from_env(keys={"gain": float})
    stage.run_filter(lambda batch, lost: ...)

`Stage.from_env` reads what the launcher passed (`CALFLOW_STAGE_SPEC`, `CALFLOW_READY_FD`,
`CALFLOW_RUN_DIR`, `CALFLOW_FINISHED`) and checks the stage's keys; `run_filter` and the
lower-level `run` say "ready" once the ports exist, wait on a WaitSet, publish the statistics
`calflow list` shows, flag gaps, checkpoint and resume after a crash, end the streams and
linger until the stages reading them have finished, and exit with the launcher's codes: 0
finished, 1 failed (restarted), 3 stopped by SIGTERM/SIGINT (state saved), 78 cannot run.
"""

import json
import os
import signal
import sys
import time

import iceoryx2 as iox2
import numpy as np

from . import ports, records

SPEC_ENV = "CALFLOW_STAGE_SPEC"
READY_FD_ENV = "CALFLOW_READY_FD"
RUN_DIR_ENV = "CALFLOW_RUN_DIR"
FINISHED_ENV = "CALFLOW_FINISHED"

# Exit codes (`calflow::runtime::driver::exit`).
EXIT_FINISHED = 0
EXIT_FAILED = 1
EXIT_TERMINATED = 3
EXIT_FATAL = 78

STATS_PERIOD = 1.0  # s between statistics, and between ticks that serve the outputs
CHECKPOINT_PERIOD = 0.5  # s: a checkpoint at least this often while records flow...
CHECKPOINT_RECORDS = 32768  # ...and after at most this many records
LINGER_POLL = 0.005
LINGER_END_AGAIN = 0.1
LAUNCHER = "_launcher"
STAGE_FINISHED = 3  # `StageState::Finished`

_NO_DEFAULT = object()


class StageError(Exception):
    """An error of the stage's own making, reported in one line."""


class Fatal(StageError):
    """An error a restart would meet again: the run ends (exit 78)."""


class _Signals:
    """SIGTERM and SIGINT set flags the loop looks at; SIGINT alone (the launcher stopping the
    whole run) also ends the taps' streams."""

    terminated = False
    run_stopping = False

    @classmethod
    def install(cls):
        def on_term(signum, _frame):
            cls.terminated = True
            if signum == signal.SIGINT:
                cls.run_stopping = True

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)


def _type_label(kind):
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false",
            list: "an array", dict: "a table"}.get(kind, kind.__name__)


def check_keys(table, keys):
    """The stage's keys with defaults filled in. `keys` maps each key to its default, or to a
    type (`float`, `int`, `str`, `bool`, `list`, `dict`) when the pipeline must give it.
    Unknown, missing and mistyped keys are refused, one line naming the key."""
    unknown = sorted(set(table) - set(keys))
    if unknown:
        known = ", ".join(f"`{k}`" for k in sorted(keys)) or "none"
        raise Fatal(f"unknown key `{unknown[0]}` (this stage's keys: {known})")
    config = {}
    for key, default in keys.items():
        kind = default if isinstance(default, type) else type(default)
        if key not in table:
            if isinstance(default, type):
                raise Fatal(f"`{key}` is required ({_type_label(kind)})")
            config[key] = default
            continue
        value = table[key]
        accepted = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, accepted = float(value), True
        if not accepted:
            raise Fatal(f"`{key}` must be {_type_label(kind)}, not {value!r}")
        config[key] = value
    return config


class Checkpoint:
    """This stage's checkpoint in the run directory: what a restarted process carries on
    from. Without a run directory (a stage started by hand) it keeps nothing."""

    def __init__(self, run_dir, stage):
        self.path = os.path.join(run_dir, f"{stage}.checkpoint.json") if run_dir else None
        self.saved_at = time.monotonic()
        self.records_since = 0

    def load(self):
        if self.path is None or not os.path.exists(self.path):
            return None
        try:
            with open(self.path) as f:
                return json.load(f)
        except (OSError, ValueError) as e:
            raise Fatal(f"{self.path}: cannot read the checkpoint: {e}") from None

    def due(self, records_done):
        self.records_since += records_done
        return self.records_since > 0 and (
            self.records_since >= CHECKPOINT_RECORDS
            or time.monotonic() - self.saved_at >= CHECKPOINT_PERIOD
        )

    def save(self, state):
        """Atomically: a crash leaves the previous checkpoint whole."""
        self.saved_at = time.monotonic()
        self.records_since = 0
        if self.path is None:
            return
        temporary = f"{self.path}.{os.getpid()}.tmp"
        try:
            with open(temporary, "w") as f:
                json.dump(state, f)
            os.replace(temporary, self.path)
        except (OSError, TypeError, ValueError) as e:
            raise Fatal(f"{self.path}: cannot write the checkpoint: {e}") from None


class Stage:
    """A stage's view of its pipeline: its description, node, ports, checkpoint."""

    def __init__(self, spec, ready_fd=None, keys=None, check=None):
        self.spec = spec
        self.name = spec["name"]
        self.pipeline = spec["pipeline"]
        table = spec.get("config", {})
        try:
            self.config = check_keys(table, keys) if keys is not None else dict(table)
            if check is not None:
                check(self.config)
        except Fatal as e:
            self._fail_before_ready(e)
        except (ValueError, TypeError) as e:  # a check refusing a value
            self._fail_before_ready(Fatal(str(e)))
        self._ready_fd = ready_fd
        self.ready = False
        self.node = (
            iox2.NodeBuilder.new()
            .config(ports.config())
            .name(iox2.NodeName.new(f"calflow/{self.pipeline}/{self.name}"))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        self._checkpoint = Checkpoint(os.environ.get(RUN_DIR_ENV), self.name)
        self._saved = self._checkpoint.load() or {}
        # What the crashed predecessor of this process saved with `run(save=...)`, else None.
        self.restored = self._saved.get("state")
        self._inputs = {}
        self._outputs = {}
        self._stats = ports.Output(self.node, self.pipeline, self.name, "_stats",
                                   records.StageStats)
        self._previous_stats = None

    @classmethod
    def from_env(cls, keys=None, check=None):
        """The stage the launcher started. `keys`: the stage's keys and their defaults (see
        `check_keys`); `check(config)` may refuse values by raising ValueError. A stage not
        started by `calflow run`, or with keys it refuses, exits 78 with one line."""
        _Signals.install()
        iox2.set_log_level_from_env_or(iox2.LogLevel.Fatal)
        text = os.environ.get(SPEC_ENV)
        if text is None:
            _die(EXIT_FATAL, f"{SPEC_ENV} is not set: a stage is started by `calflow run`, "
                             "not by hand")
        try:
            spec = json.loads(text)
            spec["name"], spec["pipeline"]
        except (ValueError, KeyError, TypeError) as e:
            _die(EXIT_FATAL, f"{SPEC_ENV} is not a valid stage description: {e}")
        fd = os.environ.get(READY_FD_ENV)
        return cls(spec, int(fd) if fd and fd.isdigit() else None, keys, check)

    def _fail_before_ready(self, error):
        _die(EXIT_FATAL, f"stage `{self.name}`: {error}")

    # ------------------------------------------------------------------------------------
    # Ports

    def input(self, port="samples", record=records.Sample):
        """Subscribes to the producer wired to input `port` on its lossless edge, resuming
        from this stage's checkpoint after a crash."""
        producer = self.spec.get("inputs", {}).get(port)
        if producer is None:
            raise Fatal(f"stage `{self.name}` has no input `{port}` wired in the pipeline")
        stage, _, out_port = producer.partition("/")
        service = ports.lossless_name(self.pipeline, stage, out_port or "samples")
        reader = ports.Input(self.node, service, record)
        saved = self._saved.get("inputs", {}).get(port)
        if ports.replay_capacity(record):
            reader.resume(self.node, saved)
        elif saved is not None:
            # A low-rate stream's history covers the restart: drop what was had already.
            reader.next_seq = saved
        finished = os.environ.get(FINISHED_ENV, "").split(",")
        if stage in finished:
            print(f"stage `{self.name}`: restarted after its producer `{stage}` finished: "
                  "what it sent meanwhile is lost", file=sys.stderr)
            reader.writer_finished()
        self._inputs[port] = reader
        return reader

    def output(self, port="samples", record=records.Sample):
        """Creates output `port`, numbering on from this stage's checkpoint after a crash."""
        writer = ports.Output(self.node, self.pipeline, self.name, port, record,
                              stopping=lambda: _Signals.terminated)
        saved = self._saved.get("outputs", {}).get(port)
        if saved is not None:
            writer.resume_at(saved)
        self._outputs[port] = writer
        return writer

    def _say_ready(self):
        self.ready = True
        if self._ready_fd is not None:
            os.write(self._ready_fd, b"r")
            os.close(self._ready_fd)
            self._ready_fd = None

    # ------------------------------------------------------------------------------------
    # Statistics and checkpoints

    def _counts(self, bad_input):
        inputs = [p.counters for p in self._inputs.values()]
        outputs = [p.counters for p in self._outputs.values()]
        return (sum(c.records for c in inputs), sum(c.records for c in outputs),
                sum(c.gaps for c in inputs), sum(c.lost for c in inputs), bad_input)

    def _publish_stats(self, bad_input=0):
        now = time.monotonic()
        stats = records.StageStats.zeros(1)
        (stats["records_in"], stats["records_out"], stats["gaps"], stats["lost"],
         stats["bad_input"]) = self._counts(bad_input)
        stats["t"] = time.time()
        if self._previous_stats is not None:
            then, before = self._previous_stats
            dt = max(now - then, 1e-6)
            stats["rate_in"] = (int(stats["records_in"][0]) - int(before["records_in"][0])) / dt
            stats["rate_out"] = (int(stats["records_out"][0]) - int(before["records_out"][0])) / dt
        self._previous_stats = (now, stats)
        try:  # statistics are best effort: never let them stop a stage
            self._stats.send(stats)
        except (ports.PortError, ports.Stopped):
            pass

    def _state(self, save):
        return {
            "inputs": {port: p.next_seq for port, p in self._inputs.items()},
            "outputs": {port: p.next_seq for port, p in self._outputs.items()},
            "state": save() if save is not None else None,
        }

    # ------------------------------------------------------------------------------------
    # The loop

    def run(self, step, save=None, finish=None):
        """Runs the stage until `step()` returns True (done: its inputs ended) or it is
        stopped, then exits the process with the launcher's code. Open the ports with
        `input` and `output` first. `step()` is called whenever an input has news (and at
        least every second): drain the inputs (`for batch, lost in port.drain()`), send.
        `save()` returns what a restarted process needs (JSON), handed back to it as
        `stage.restored`; `finish()` sends what is still held once `step` said done."""
        sys.exit(self._run(step, save, finish))

    def _run(self, step, save, finish):
        try:
            return self._drive(step, save, finish)
        except ports.Stopped:
            return self._terminate(save, saving=False)
        except Exception as e:  # one line; what fails before the ports are up ends the run
            where = _origin(e)
            fatal = not self.ready or isinstance(e, Fatal)
            # The reason of an error that ends the run is the launcher's last line: said once.
            if not (fatal and _leave_fatal_reason(self.name, f"{e}{where}")):
                print(f"stage `{self.name}`: {e}{where}", file=sys.stderr)
            return EXIT_FATAL if fatal else EXIT_FAILED

    def _drive(self, step, save, finish):
        # A crash before the first periodic checkpoint then resumes from the start.
        self._checkpoint.save(self._state(save))
        waitset = (
            iox2.WaitSetBuilder.new()
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        guards = [waitset.attach_notification(p.listener) for p in self._inputs.values()]
        self._say_ready()
        next_tick = time.monotonic() + STATS_PERIOD
        next_stats = time.monotonic()
        processed = 0
        while True:
            timeout = max(next_tick - time.monotonic(), 0.0)
            if guards:
                waitset.wait_and_process_with_timeout(iox2.Duration.from_secs_f64(timeout))
            else:
                time.sleep(timeout)
            if _Signals.terminated:
                return self._terminate(save, saving=True)
            done = step()
            counts = self._counts(0)
            total = counts[0] + counts[1]
            if self._checkpoint.due(total - processed):
                self._checkpoint.save(self._state(save))
            processed = total
            now = time.monotonic()
            if now >= next_tick:
                next_tick = now + STATS_PERIOD
                for output in self._outputs.values():
                    output.serve_replays()
                    output.update_connections()
            if now >= next_stats:
                next_stats = now + STATS_PERIOD
                self._publish_stats()
            if done:
                break
        if finish is not None:
            finish()
        lost = self._counts(0)[3]
        if lost:
            # What this stage made rests on less than the stream: never a success.
            by = self._writers()
            raise Fatal(f"{lost} records sent to this stage by {by} never reached it ({by} "
                        "restarted and could not send them again): what it made rests on "
                        "less than the stream")
        self._checkpoint.save(self._state(save))
        self._publish_stats()
        for output in self._outputs.values():
            output.end()
        if not self._linger():
            return EXIT_TERMINATED
        return EXIT_FINISHED

    def _writers(self):
        """The stages writing this one's inputs, named for a message: "`a`", "`a` or `b`"."""
        names = sorted({f"`{p.split('/')[0]}`" for p in self.spec.get("inputs", {}).values()})
        return " or ".join(names) or "a stage upstream"

    def _terminate(self, save, saving):
        # Stopped in the middle of a send, the state is not that of a step's end: the last
        # checkpoint stands.
        if saving:
            self._checkpoint.save(self._state(save))
        self._publish_stats()
        if _Signals.run_stopping:
            for output in self._outputs.values():
                output.end_public()
        return EXIT_TERMINATED

    def _linger(self):
        """Waits until the pipeline's readers have drained the streams and the stages
        reading them have finished (a restarted one still finds what it missed), serving
        replays meanwhile. False on SIGTERM."""
        outputs = list(self._outputs.values())
        alone_since = [None] * len(outputs)
        launcher = _LauncherView(self.node, self.pipeline)
        next_end = time.monotonic() + LINGER_END_AGAIN
        while True:
            if time.monotonic() >= next_end:
                next_end = time.monotonic() + LINGER_END_AGAIN
                for output in outputs:
                    output.update_connections()
                    output.remind_end()
            all_alone = True
            for i, output in enumerate(outputs):
                try:
                    output.serve_replays()
                except (ports.PortError, ports.Stopped) as e:
                    print(f"stage `{self.name}`: {e}", file=sys.stderr)
                if output.readers() > 0:
                    alone_since[i] = None
                    all_alone = False
                else:
                    if alone_since[i] is None:
                        alone_since[i] = time.monotonic()
                    if time.monotonic() - alone_since[i] < output.linger_grace():
                        all_alone = False
            if all_alone and launcher.finished(self.spec.get("readers", [])):
                return True
            if _Signals.terminated:
                return False
            time.sleep(LINGER_POLL)

    # ------------------------------------------------------------------------------------
    # The filter

    def run_filter(self, process, finish=None, save=None, restore=None):
        """Runs the stage as a filter from input `samples` to output `samples`:
        `process(batch, lost)` gets each batch (a numpy array of `calflow.Sample`) and the
        number of samples lost just before it (a gap upstream: reset your state), and returns
        the samples to send (any length; their `seq` is set on sending). The first sample
        sent after a gap is flagged GAP. `finish()` may return samples to send when the input
        ends; `save()` / `restore(saved)` carry the filter's state over a crash."""
        source = self.input("samples")
        sink = self.output("samples")
        if restore is not None and self.restored is not None:
            restore(self.restored)

        def send(samples, gap):
            if samples is None or not len(samples):
                return
            samples = np.array(samples, dtype=records.Sample.dtype, copy=True, ndmin=1)
            if gap:
                samples["flags"][0] |= records.FLAG_GAP
            sink.send(samples)

        def step():
            for batch, lost in source.drain():
                send(process(batch, lost), lost > 0)
            return source.ended

        def end():
            if finish is not None:
                send(finish(), False)

        self.run(step, save=save, finish=end)


class _LauncherView:
    """Whether the stages reading this one have finished, from the launcher's status."""

    def __init__(self, node, pipeline):
        service = ports.public_name(pipeline, LAUNCHER, "status")
        try:
            self.status = ports.Input(node, service, records.LauncherStatus, lossless=False,
                                      create=False)
        except ports.PortError:  # a stage run without a launcher waits for no one
            self.status = None
        self.latest = None

    def finished(self, names):
        if self.status is None:
            return True
        try:
            for batch, _ in self.status.drain():
                self.latest = batch[-1]
        except ports.PortError:
            return True
        if self.latest is None:
            return False
        stages = self.latest["stages"][: int(self.latest["stage_count"])]
        state = {bytes(s["name"]).rstrip(b"\0").decode(): int(s["state"]) for s in stages}
        return all(state.get(name, STAGE_FINISHED) == STAGE_FINISHED for name in names)


def _origin(error):
    """` (file:line)` of where `error` was raised in the user's code, for the one line."""
    tb = error.__traceback__
    last = None
    while tb is not None:
        last = tb
        tb = tb.tb_next
    if last is None:
        return ""
    return f" ({os.path.basename(last.tb_frame.f_code.co_filename)}:{last.tb_lineno})"


def _die(code, message):
    print(message, file=sys.stderr)
    sys.exit(code)


def _leave_fatal_reason(stage, reason):
    """Leaves the one-line reason this stage ends the run for, which the launcher's last line
    then gives (`runtime::checkpoint::leave_fatal_reason`); whether it was left."""
    run_dir = os.environ.get(RUN_DIR_ENV)
    if not run_dir:
        return False
    try:
        with open(os.path.join(run_dir, f"{stage}.fatal"), "w") as f:
            f.write(reason.splitlines()[0] if reason else "")
        return True
    except OSError:
        return False
