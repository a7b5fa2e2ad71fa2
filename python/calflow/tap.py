"""`calflow.tap`: a running pipeline's public stream as numpy arrays, like `calflow tap`."""

import os
import time

import iceoryx2 as iox2
import numpy as np

from . import ports, records


class Tap:
    """An iterator over a public stream: each item is a numpy structured array of the
    stream's record (every batch that arrived since the last item, in order). It ends when
    the writer ends the stream, or raises `TimeoutError` after `timeout` s without data.

    `lost` counts records this tap missed in gaps of `seq` (it was too slow: the pipeline
    never waits for a tap); `gaps` the gaps. The first batch may be the stream's history
    (the latest batch sent before this tap joined), so the jump after it is not counted.
    """

    def __init__(self, stage, pipeline=None, port=None, record=None, timeout=None):
        if pipeline is None:
            pipeline = os.environ.get("CALFLOW_PIPELINE") or _only_pipeline()
        if port is None:
            stage, _, port = stage.partition("/")
        port = port or "samples"
        if port == "lossless" or port.endswith("/lossless"):
            raise ports.PortError("`.../lossless` is the pipeline's internal edge; taps read "
                                  "the public stream")
        self.service = ports.public_name(pipeline, stage, port)
        iox2.set_log_level_from_env_or(iox2.LogLevel.Fatal)
        self._node = iox2.NodeBuilder.new().config(ports.config()).create(iox2.ServiceType.Ipc)
        self.record = record or _record_of(self._node, self.service)
        self._input = ports.Input(self._node, self.service, self.record, lossless=False,
                                  create=False)
        self._waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
        self._guard = self._waitset.attach_notification(self._input.listener)
        self.timeout = timeout
        self.batches = 0
        self.lost = 0
        self.gaps = 0
        self.ended = False

    def __iter__(self):
        return self

    def __next__(self):
        last_data = time.monotonic()
        while True:
            if self.ended:
                raise StopIteration
            arrived = self._take()
            if arrived is not None:
                return arrived
            if self._input.ended:
                self.ended = True
                continue
            now = time.monotonic()
            if self.timeout is not None and now - last_data >= self.timeout:
                raise TimeoutError(f"no data on `{self.service}` for {self.timeout:g} s")
            wait = 0.5 if self.timeout is None else min(0.5, self.timeout - (now - last_data))
            _, result = self._waitset.wait_and_process_with_timeout(
                iox2.Duration.from_secs_f64(max(wait, 0.0)))
            if result == iox2.WaitSetRunResult.TerminationRequest:
                raise KeyboardInterrupt

    def _take(self):
        batches = []
        for batch, lost in self._input.drain():
            self.batches += 1
            if lost and self.batches > 2:
                self.gaps += 1
                self.lost += lost
            batches.append(batch)
        if not batches:
            return None
        return batches[0] if len(batches) == 1 else np.concatenate(batches)

    def close(self):
        """Releases the ports (done at exit too): if the pipeline has gone, the last user of
        a service removes it."""
        if self._input is not None:
            self._guard.delete()
            self._waitset.delete()
            self._input.close()
            self._input = None

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()


def tap(stage, pipeline=None, port=None, record=None, timeout=None):
    """Reads `calflow/<pipeline>/<stage>/<port>` (port `samples` by default; `stage` may be
    `STAGE/PORT`) as numpy arrays of its record, which is found from the stream's type name
    unless given (`calflow.Sample`, ...). `pipeline` defaults to `$CALFLOW_PIPELINE`, else
    the one pipeline running. A stream that does not exist is an error, never created."""
    return Tap(stage, pipeline, port, record, timeout)


def _record_of(node, service):
    """The record a stream carries, by the type name in its static config."""
    for record in records.BY_TYPE_NAME.values():
        try:
            ports.data_service(node, service, record, lossless=False, create=False)
            return record
        except ports.PortError as e:
            if "no stream" in str(e):
                raise
    raise ports.PortError(f"stream `{service}` carries no calflow record this package knows")


def _only_pipeline():
    names = set()
    for details in iox2.Service.list(ports.config(), iox2.ServiceType.Ipc):
        parts = details.name().to_string().split("/")
        if len(parts) > 2 and parts[0] == "calflow":
            names.add(parts[1])
    if len(names) != 1:
        raise ports.PortError(
            f"say which pipeline to tap: {len(names)} are running ({', '.join(sorted(names))})"
            if names else "no calflow pipeline is running")
    return names.pop()
