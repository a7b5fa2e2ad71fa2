"""calflow's ports over the iceoryx2 Python package, with the settings of
`src/runtime/port.rs` (docs/python.md lists them): every process that opens a service must ask
for the same, or the open fails (`DoesNotSupportRequestedAmountOfNodes`, `IncompatibleTypes`).

An output port is two publish-subscribe services, each with an event service of the same name:
`calflow/<pipeline>/<stage>/<port>/lossless` for the pipeline's own stages (no safe overflow,
the writer retries until delivered) and `calflow/<pipeline>/<stage>/<port>` for taps (safe
overflow, history 1). Sample and segment writers also serve `.../lossless/replay`, where a
restarted reader asks for what it missed.
"""

import ctypes
import os
import sys
import time

import iceoryx2 as iox2
import numpy as np

from . import records

LOSSLESS_BUFFER = 64  # batches a pipeline reader holds before its writer waits
TAP_BUFFER = 256  # batches a tap holds before it loses its own oldest ones
MAX_BATCH = 1024  # records per batch, at most
MAX_PUBLISHERS = 2  # a restarted stage's port may appear before its dead one is cleaned
MAX_PIPELINE_SUBSCRIBERS = 8
MAX_TAPS = 16
MAX_NODES = 40

UNDELIVERED_TIMEOUT = 5.0  # s a lossless writer resends a batch some reader did not take
UNDELIVERED_RETRY = 0.001
LINGER_GRACE = 0.25  # s a finished writer with a replay waits for a crashed reader's successor
REPLAY_LOOK = 0.010  # s between looks for replay requests
REPLAY_WAIT = 6.0  # s a resumed reader sets newer records aside while its replay comes
# A writer's last record on a lossless edge is an end record: its seq is END_MARK plus the
# number of records the stream had, so that a reader that missed the tail sees the hole.
END_MARK = 1 << 63


class PortError(Exception):
    """A port that cannot be opened, or a send or receive that failed; names the service."""


class Stopped(Exception):
    """A stop was requested (SIGTERM, SIGINT) while a send waited for a reader."""


DOMAIN_ENV = "CALFLOW_DOMAIN"  # set by `calflow --domain NAME` for its stages


def config():
    """iceoryx2's configuration in this process's domain: `CALFLOW_DOMAIN`, which `calflow run
    --domain NAME` hands its stages, gives the prefix `iox2_NAME_` as it does in calflow."""
    cfg = iox2.config.default()
    domain = os.environ.get(DOMAIN_ENV)
    if domain:
        cfg.global_cfg.prefix = iox2.FileName.new(f"iox2_{domain}_")
    return cfg


def public_name(pipeline, stage, port):
    return f"calflow/{pipeline}/{stage}/{port}"


def lossless_name(pipeline, stage, port):
    return public_name(pipeline, stage, port) + "/lossless"


def history(record):
    """History of a lossless edge of `record`: the low-rate streams keep their last batches
    for a restarted reader (`Qos::history`)."""
    low_rate = (records.RegressorRecord.type_name, records.CalibrationRecord.type_name)
    return LOSSLESS_BUFFER if record.type_name in low_rate else 0


def replay_capacity(record):
    """Records a writer keeps for restarted readers (`Qos::replay`)."""
    if record.type_name == records.Sample.type_name:
        return (4 << 20) // record.size
    if record.type_name == records.SegmentRecord.type_name:
        return 4096
    return 0


def _service_name(name):
    try:
        return iox2.ServiceName.new(name)
    except Exception:  # SemanticStringError
        raise PortError(f"`{name}` is not a valid iceoryx2 service name") from None


def _open(name, what, make):
    try:
        return make()
    except Exception as e:  # the iceoryx2 error types have no common base
        reason = str(e) or type(e).__name__
        if reason == "DoesNotExist":
            raise PortError(
                f"no stream `{name}` (is the pipeline running? `calflow list` shows its streams)"
            ) from None
        raise PortError(f"cannot open {what} `{name}`: {reason}") from None


def data_service(node, name, record, lossless, create):
    """The publish-subscribe service of a stream with calflow's settings; `create`: open or
    create it (writers, and pipeline readers that start before their writer), else it must
    exist (taps)."""
    builder = (
        node.service_builder(_service_name(name))
        .publish_subscribe(iox2.Slice[record.ctype])
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
    )
    if lossless:
        builder = (
            builder.enable_safe_overflow(False)
            .history_size(history(record))
            .subscriber_max_buffer_size(LOSSLESS_BUFFER)
            .max_subscribers(MAX_PIPELINE_SUBSCRIBERS)
        )
    else:
        builder = (
            builder.enable_safe_overflow(True)
            .history_size(1)
            .subscriber_max_buffer_size(TAP_BUFFER)
            .max_subscribers(MAX_TAPS)
        )
    return _open(name, "stream", builder.open_or_create if create else builder.open)


def event_service(node, name, create):
    builder = (
        node.service_builder(_service_name(name))
        .event()
        .max_notifiers(MAX_PUBLISHERS)
        .max_listeners(MAX_TAPS)
        .max_nodes(MAX_NODES)
        .event_id_max_value(records.EVENT_MAX)
    )
    return _open(name, "the event service of", builder.open_or_create if create else builder.open)


def replay_service(node, lossless):
    name = lossless + "/replay"
    builder = (
        node.service_builder(_service_name(name))
        .publish_subscribe(ctypes.c_uint64)
        .max_publishers(2 * MAX_PIPELINE_SUBSCRIBERS)
        .max_subscribers(MAX_PUBLISHERS)
        .subscriber_max_buffer_size(MAX_PIPELINE_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
    )
    return _open(name, "the replay service", builder.open_or_create)


def read_batch(sample, record):
    """A received batch as a numpy array of its own (the chunk goes back at once). The record
    count is in the header: `payload()` of a slice reports bytes (iceoryx2 issue #1533)."""
    n = sample.header.number_of_elements
    batch = np.empty(n, record.dtype)
    ctypes.memmove(batch.ctypes.data, sample.payload_ptr, n * record.size)
    return batch


class Counters:
    """What `calflow list` shows of a port."""

    def __init__(self):
        self.records = 0
        self.batches = 0
        self.gaps = 0
        self.lost = 0


class Input:
    """A reader of a stream: a subscriber with its listener, checking sequence numbers."""

    def __init__(self, node, service, record, lossless=True, create=True):
        self.name = service
        self.record = record
        data = data_service(node, service, record, lossless, create)
        events = event_service(node, service, create)
        try:
            buffer = LOSSLESS_BUFFER if lossless else TAP_BUFFER
            self.subscriber = data.subscriber_builder().buffer_size(buffer).create()
            self.listener = events.listener_builder().create()
        except Exception as e:
            raise PortError(f"cannot join stream `{service}`: {e}") from None
        self._services = (data, events)
        # A pipeline reader starts before its writer, so the first record it is owed is seq
        # 0; a tap joins whenever it likes and counts gaps from its first record on.
        self.next_seq = 0 if lossless else None
        self.lossless = lossless
        self.ended = False
        self.counters = Counters()
        self._awaiting_replay = None
        self._writer_gone = False
        self._replay_request = None
        self._end_count = None  # the stream's record count, from its writer's end record

    def resume(self, node, from_seq):
        """Makes this reader one that survives a crash (the writer keeps a replay ring from
        now on); with `from_seq`, after a restart, asks the writer for what it has from there."""
        publisher = replay_service(node, self.name).publisher_builder().create()
        if from_seq is not None:
            publisher.send_copy(ctypes.c_uint64(from_seq))
            self.next_seq = from_seq
            self._awaiting_replay = time.monotonic() + REPLAY_WAIT
        self._replay_request = publisher

    def writer_finished(self):
        """The writer has exited: its end of stream will not come."""
        self._writer_gone = True
        self._awaiting_replay = None

    def _events(self):
        try:
            return {a.id.as_value for a in self.listener.try_wait()}
        except Exception as e:
            raise PortError(f"cannot receive on `{self.name}`: {e}") from None

    def drain(self):
        """Takes the pending notifications, then yields every waiting batch with the number
        of records lost just before it (0 when the sequence is unbroken)."""
        events = self._events()
        while True:
            try:
                sample = self.subscriber.receive()
            except Exception as e:
                raise PortError(f"cannot receive on `{self.name}`: {e}") from None
            if sample is None:
                break
            try:
                batch = read_batch(sample, self.record)
            finally:
                sample.delete()
            # Only a pipeline edge carries end records.
            if self.lossless and len(batch) == 1 and int(batch["seq"][0]) & END_MARK:
                count = int(batch["seq"][0]) & ~END_MARK
                self._end_count = max(count, self._end_count or 0)
                continue
            batch = self._fresh(batch)
            if batch is not None and len(batch):
                yield batch, self._track(batch)
        if records.EVENT_REPLAY_DONE in events:
            # The replay was sent before its marker, so it has been received above.
            self._awaiting_replay = None
        # An end seen while a replay is awaited is the live stream's: the replay comes first,
        # and its writer ends the stream again after it.
        awaiting = self._awaiting_replay is not None and time.monotonic() < self._awaiting_replay
        ends = records.EVENT_END_OF_STREAM in events and not awaiting
        if (ends or self._writer_gone) and not self.ended:
            self._close()
            self.ended = True

    def _close(self):
        """The stream has ended: what its writer's count says never came is lost."""
        if self._end_count is not None and self.next_seq is not None:
            if self._end_count > self.next_seq:
                self.counters.gaps += 1
                self.counters.lost += self._end_count - self.next_seq
                self.next_seq = self._end_count

    def _fresh(self, batch):
        """What of `batch` this reader did not have yet; None for a batch set aside while a
        replay is awaited (it comes again in the replay)."""
        if self.next_seq is None or not len(batch):
            return batch
        seqs = batch["seq"]
        if seqs[0] < self.next_seq:
            batch = batch[np.searchsorted(seqs, self.next_seq):]
            if not len(batch):
                return None
        if self._awaiting_replay is not None:
            if batch["seq"][0] > self.next_seq and time.monotonic() < self._awaiting_replay:
                return None
            self._awaiting_replay = None
        return batch

    def _track(self, batch):
        first, last = int(batch["seq"][0]), int(batch["seq"][-1])
        lost = 0
        if self.next_seq is not None and first > self.next_seq:
            lost = first - self.next_seq
            self.counters.gaps += 1
            self.counters.lost += lost
        self.next_seq = last + 1
        self.counters.records += len(batch)
        self.counters.batches += 1
        return lost

    def close(self):
        for port in (self.listener, self.subscriber, self._replay_request):
            if port is not None:
                port.delete()
        self._services = None


class _Writer:
    """One half of a stream (lossless or public): publisher plus notifier."""

    def __init__(self, node, name, record, lossless, stopping):
        self.name = name
        self.record = record
        self.lossless = lossless
        self.stopping = stopping
        self.service = data_service(node, name, record, lossless, True)
        strategy = (
            iox2.BackpressureStrategy.RetryUntilDelivered
            if lossless
            else iox2.BackpressureStrategy.DiscardData
        )
        try:
            self.publisher = (
                self.service.publisher_builder()
                .initial_max_slice_len(MAX_BATCH)
                .backpressure_strategy(strategy)
                .create()
            )
            self.notifier = event_service(node, name, True).notifier_builder().create()
        except PortError:
            raise
        except Exception as e:
            raise PortError(f"cannot write stream `{name}`: {e}") from None

    def readers(self):
        return self.service.dynamic_config.number_of_subscribers

    def send(self, batch):
        """Sends `batch` (at most MAX_BATCH records). On the lossless edge, a batch that did
        not reach every reader is sent again (a reader still attaching is skipped by
        iceoryx2 when its buffer is full); readers that had it drop the copy by seq."""
        deadline = time.monotonic() + UNDELIVERED_TIMEOUT
        data = np.ascontiguousarray(batch)
        while True:
            try:
                sample = self.publisher.loan_slice_uninit(len(data))
                ctypes.memmove(sample.payload_ptr, data.ctypes.data, data.nbytes)
                delivered = sample.assume_init().send()
            except Exception as e:
                if self.stopping():
                    raise Stopped() from None
                # A wait for a full reader cut short by a signal (SIGCONT, a debugger).
                if "InternalError" in str(e):
                    continue
                raise PortError(f"cannot send on `{self.name}`: {e}") from None
            self.notify(records.EVENT_DATA)
            readers = self.readers()
            if not self.lossless or delivered >= readers:
                return
            if time.monotonic() >= deadline:
                return  # a reader that never attaches is dead
            time.sleep(UNDELIVERED_RETRY)
            if self.stopping():
                raise Stopped()

    def notify(self, event):
        try:
            self.notifier.notify_with_custom_event_id(iox2.EventId.new(event))
        except Exception as e:
            raise PortError(f"cannot notify on `{self.name}`: {e}") from None

    def end(self):
        try:  # best effort: a reader that has gone needs no end marker
            self.notify(records.EVENT_END_OF_STREAM)
        except PortError:
            pass

    def update_connections(self):
        try:
            self.publisher.update_connections()
        except Exception:  # only delays a new reader to the next send
            pass

    def close(self):
        self.notifier.delete()
        self.publisher.delete()
        self.service = None


class _ReplayRing:
    """The last records a writer sent, for readers that restart and ask again."""

    def __init__(self, node, lossless, record):
        self.capacity = replay_capacity(record)
        self.requests = replay_service(node, lossless).subscriber_builder().create()
        self.ring = None  # until the first send
        self.next_look = time.monotonic()

    def keep(self, sent):
        # From the first record on, whether or not a reader that can resume is subscribed
        # now: one may be between its crash and its restart, and ask for all of it.
        if self.ring is None:
            self.ring = np.zeros(self.capacity, sent.dtype)
            self.count = 0  # records ever kept; the newest is at (count - 1) % capacity
        sent = sent[-self.capacity:]
        start = self.count % self.capacity
        first = min(len(sent), self.capacity - start)
        self.ring[start:start + first] = sent[:first]
        self.ring[:len(sent) - first] = sent[first:]
        self.count += len(sent)

    def requested(self):
        """The oldest sequence number asked for since the last look, if any."""
        now = time.monotonic()
        if self.ring is None or now < self.next_look:
            return None
        self.next_look = now + REPLAY_LOOK
        oldest = None
        while (request := self.requests.receive()) is not None:
            value = request.payload().contents.value
            request.delete()
            oldest = value if oldest is None else min(oldest, value)
        return oldest

    def since(self, seq):
        """The records kept from `seq` on, oldest first."""
        if self.count < self.capacity:
            kept = self.ring[:self.count]
        else:
            start = self.count % self.capacity
            kept = np.concatenate((self.ring[start:], self.ring[:start]))
        return kept[np.searchsorted(kept["seq"], seq):]

    def close(self):
        self.requests.delete()


class Output:
    """A stage's output port: numbers each record and sends it on the lossless edge and,
    when a tap listens (always, for the low-rate streams), on the public stream."""

    def __init__(self, node, pipeline, stage, port, record, stopping=lambda: False):
        lossless = lossless_name(pipeline, stage, port)
        self.name = f"{stage}/{port}"
        self.record = record
        self._lossless = _Writer(node, lossless, record, True, stopping)
        self._public = _Writer(node, public_name(pipeline, stage, port), record, False, stopping)
        self._replay = _ReplayRing(node, lossless, record) if replay_capacity(record) else None
        self._ended = False
        self.next_seq = 0
        self.counters = Counters()

    def resume_at(self, seq):
        """Numbers the next record `seq` (a restarted stage resuming its stream)."""
        self.next_seq = seq

    def readers(self):
        """Pipeline stages subscribed to this port."""
        return self._lossless.readers()

    def send(self, batch):
        """Sends `batch` (an array of this port's record), numbering it from `next_seq`."""
        batch = np.array(batch, dtype=self.record.dtype, copy=True, ndmin=1)
        batch["seq"] = np.arange(self.next_seq, self.next_seq + len(batch), dtype=np.uint64)
        self.send_numbered(batch)

    def send_numbered(self, batch):
        """Sends `batch` with the sequence numbers it carries."""
        self.serve_replays()
        for start in range(0, len(batch), MAX_BATCH):
            chunk = batch[start:start + MAX_BATCH]
            self._lossless.send(chunk)
            if self._replay is not None:
                self._replay.keep(chunk)
            # A sample stream skips its public copy while nobody taps; the low-rate streams
            # always send it, so that a tap that joins later gets the latest record at once.
            if self._public.readers() > 0 or self.record is not records.Sample:
                self._public.send(chunk)
            self.counters.records += len(chunk)
            self.counters.batches += 1
        if len(batch):
            self.next_seq = int(batch["seq"][-1]) + 1

    def serve_replays(self):
        """Sends again, on the lossless edge only, what restarted readers asked for."""
        if self._replay is None:
            return
        seq = self._replay.requested()
        if seq is None:
            return
        again = self._replay.since(seq)
        for start in range(0, len(again), MAX_BATCH):
            self._lossless.send(again[start:start + MAX_BATCH])
        # Even an empty replay is answered: the reader then has all that came before.
        self._lossless.notify(records.EVENT_REPLAY_DONE)
        if self._ended:
            self._end_lossless()

    def update_connections(self):
        self._lossless.update_connections()
        self._public.update_connections()

    def end_public(self):
        """Tells the taps the stream ends (the pipeline goes on with this stage's successor)."""
        self._public.end()

    def end(self):
        """Tells every reader the stream has ended, and the pipeline's readers how many
        records it had."""
        self._ended = True
        self._end_lossless()
        self._public.end()

    def remind_end(self):
        """Tells the readers again that the stream has ended (a reader restarted meanwhile)."""
        self._lossless.end()
        self._public.end()

    def _end_lossless(self):
        end = np.zeros(1, dtype=self.record.dtype)
        end["seq"] = END_MARK | self.next_seq
        try:  # best effort, as the marker
            self._lossless.send(end)
        except (PortError, Stopped) as e:
            print(f"cannot send the end record on `{self.name}`: {e}", file=sys.stderr)
        self._lossless.end()

    def linger_grace(self):
        return LINGER_GRACE if self._replay is not None and self._replay.ring is not None else 0.0

    def close(self):
        if self._replay is not None:
            self._replay.close()
        self._lossless.close()
        self._public.close()
