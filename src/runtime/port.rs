//! Typed ports over iceoryx2 publish-subscribe, each paired with an event service so that a
//! reader blocks instead of polling.
//!
//! Every output port is two services:
//!
//! - `calflow/<pipeline>/<stage>/<port>/lossless` feeds the pipeline's own stages. Safe
//!   overflow is off and the publisher retries until delivered, so the calibration path loses
//!   no sample: a full buffer holds the producer back instead of dropping data. The low-rate
//!   streams (regressors, calibrations) also keep a history, so that a reader restarted after
//!   a crash is handed what was sent while it was down (see [`Qos::history`]).
//! - `calflow/<pipeline>/<stage>/<port>` is the public stream for taps, Python and `iox2`. Safe
//!   overflow is on: a slow or stalled reader loses its own oldest batches and never slows the
//!   pipeline. History 1, so a reader that joins late sees the latest batch at once (useful for
//!   the calibration stream, which changes rarely).
//!
//! A lossless edge also has a replay service, `.../lossless/replay`: a reader restarted after a
//! crash asks there for the records from its last checkpoint on, and the writer sends them
//! again from its replay ring (see [`Qos::replay`], [`Input::resume`]). Readers drop what they
//! already had by sequence number, so a replay repeats nothing downstream.
//!
//! Sizes are set on purpose rather than left at iceoryx2's defaults (buffer 2, 2 publishers,
//! 8 subscribers, 20 nodes); see [`Qos`].

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::marker::PhantomData;
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::records::Record;

/// Event ids on a port's event service.
pub mod event {
    /// New data was sent.
    pub const DATA: usize = 0;
    /// The writer has sent its last record: the stream has ended.
    pub const END_OF_STREAM: usize = 1;
    /// The writer has answered a replay request: what it had is in the reader's buffer.
    pub const REPLAY_DONE: usize = 2;
    /// Largest id in use (sizes the event service).
    pub const MAX: usize = 3;
}

/// Quality-of-service settings of calflow's services, one place for all of them so that every
/// process opens a service with identical settings.
pub struct Qos;

impl Qos {
    /// Batches a pipeline subscriber can hold before its producer waits. At 256 records a
    /// batch this is 16k samples: about 16 s at 1 kHz of slack for a busy consumer.
    pub const LOSSLESS_BUFFER: usize = 64;
    /// Batches a tap holds before it starts losing its own oldest ones.
    pub const TAP_BUFFER: usize = 256;
    /// Largest batch a port sends, records.
    pub const MAX_BATCH: usize = 1024;
    /// Two publishers: a restarted stage's new port may appear before the dead one is cleaned.
    pub const MAX_PUBLISHERS: usize = 2;
    /// Fan-out of one output port to pipeline stages.
    pub const MAX_PIPELINE_SUBSCRIBERS: usize = 8;
    /// Concurrent taps (CLI, Python, recorders) on one public stream.
    pub const MAX_TAPS: usize = 16;
    /// Nodes that may open one service: its stages, their restarts, taps, `calflow list`.
    pub const MAX_NODES: usize = 40;

    /// History of a lossless edge carrying `T`. A publisher only delivers to live subscribers,
    /// so without history whatever is sent while a reader is dead is lost. The low-rate
    /// streams, one record per segment or per update, keep their last [`Qos::LOSSLESS_BUFFER`]
    /// batches (minutes of a session) for a restarted reader, which skips what it had already
    /// used. Sample streams keep none: at 1 kHz a replay would be stale and large, and their
    /// readers flag the hole instead. Derived from the type so that every opener agrees.
    pub fn history<T: Record>() -> usize {
        use super::records::{CalibrationRecord, RegressorRecord};
        match T::TYPE_NAME {
            RegressorRecord::TYPE_NAME | CalibrationRecord::TYPE_NAME => Self::LOSSLESS_BUFFER,
            _ => 0,
        }
    }

    /// Records a writer of `T` keeps for readers that restart and ask for a replay. The sample
    /// streams, which a history cannot cover, keep 4 MiB: 75 s at 1 kHz and more than
    /// a dead reader's full buffer of the largest batches, which is what a reader can have
    /// missed since its last checkpoint (see `stages::checkpoint`). Segments keep thousands,
    /// a whole session. Regressors and calibrations have their history instead; bookkeeping
    /// streams need neither.
    pub fn replay<T: Record>() -> usize {
        use super::records::{Sample, SegmentRecord};
        match T::TYPE_NAME {
            Sample::TYPE_NAME => (4 << 20) / std::mem::size_of::<T>(),
            SegmentRecord::TYPE_NAME => 4096,
            _ => 0,
        }
    }
}

/// How long a lossless writer resends a batch that did not reach every reader.
const UNDELIVERED_TIMEOUT: Duration = Duration::from_secs(5);
/// Pause between those resends.
const UNDELIVERED_RETRY: Duration = Duration::from_millis(1);

/// How long a finished writer that keeps a replay stays after its last reader went: a reader
/// that crashed is removed by its successor's node a moment before the successor subscribes
/// and asks for its replay.
const LINGER_GRACE: Duration = Duration::from_millis(250);
/// How often a writer looks for replay requests and for readers that can resume.
const REPLAY_LOOK: Duration = Duration::from_millis(10);
/// How long a resumed reader waits for its replay before it takes the stream as it comes.
/// The writer may be retrying a batch to the dead reader for up to [`UNDELIVERED_TIMEOUT`].
const REPLAY_WAIT: Duration = Duration::from_secs(6);

/// Service name of an output port's public stream.
pub fn public_name(pipeline: &str, stage: &str, port: &str) -> String {
    format!("calflow/{pipeline}/{stage}/{port}")
}

/// Service name of an output port's lossless pipeline edge.
pub fn lossless_name(pipeline: &str, stage: &str, port: &str) -> String {
    format!("{}/lossless", public_name(pipeline, stage, port))
}

/// Service on which readers of the lossless edge `lossless` ask for a replay.
fn replay_name(lossless: &str) -> String {
    format!("{lossless}/replay")
}

/// Why a port could not be opened. The message names the service.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    #[error("`{0}` is not a valid iceoryx2 service name")]
    Name(String),
    #[error("cannot open stream `{service}`: {detail}")]
    Open { service: String, detail: String },
}

fn service_name(name: &str) -> Result<ServiceName, PortError> {
    ServiceName::new(name).map_err(|_| PortError::Name(name.to_string()))
}

fn open_error(service: &str) -> impl Fn(&dyn core::fmt::Debug) -> PortError + '_ {
    move |e| PortError::Open {
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

/// Whether a service is the lossless pipeline edge or the public tap stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    Lossless,
    Public,
}

/// Whether opening a port may create its service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Presence {
    /// Writers, and pipeline readers that start before their writer.
    OpenOrCreate,
    /// Taps: a stream that does not exist is an error, not a new empty service.
    MustExist,
}

/// Opens or creates a service through `open_or_create`, and once more after removing it if
/// a process was killed while creating it. Such a service can be neither opened nor created
/// again, by anyone, until it is removed, so a restarted stage would fail for ever; and
/// iceoryx2 says so only after its creation timeout, so no live process is still making it.
fn open_or_recreate<F, E: core::fmt::Debug>(
    node: &Node<ipc::Service>,
    name: &str,
    pattern: MessagingPattern,
    hangs_in_creation: impl Fn(&E) -> bool,
    open_or_create: impl Fn() -> Result<F, E>,
) -> Result<F, PortError> {
    match open_or_create() {
        Err(e) if hangs_in_creation(&e) => {
            tracing::warn!(
                service = name,
                "a process died creating this service; recreating it"
            );
            remove_unfinished(node, &service_name(name)?, pattern);
            open_or_create().map_err(|e| open_error(name)(&e))
        }
        result => result.map_err(|e| open_error(name)(&e)),
    }
}

/// Removes a service whose creation never finished. `Node::force_remove_service` leaves
/// alone the static config of such a service (it reads as absent), and that file is what
/// every later open trips over; iceoryx2 writes it, then makes it read-only once complete,
/// so a file still writable after the creation timeout is the half-made one.
fn remove_unfinished(node: &Node<ipc::Service>, name: &ServiceName, pattern: MessagingPattern) {
    use std::os::unix::fs::PermissionsExt;
    type Hasher = <ipc::Service as iceoryx2::service::Service>::ServiceNameHasher;
    // SAFETY: a service that hangs in creation cannot have been opened by anyone.
    let _ = unsafe { node.force_remove_service(name, pattern) };
    let global = &node.config().global;
    let hash = iceoryx2::service::service_hash::ServiceHash::new::<Hasher>(name, pattern);
    let path = format!(
        "{}/{}{}{}",
        global.service_dir(),
        global.prefix,
        hash.as_str(),
        global.service.static_config_storage_suffix
    );
    let unfinished = std::fs::metadata(&path).is_ok_and(|m| m.permissions().mode() & 0o200 != 0);
    if unfinished {
        if let Err(e) = std::fs::remove_file(&path) {
            tracing::warn!(path, "cannot remove the half-made service: {e}");
        }
    }
}

fn pubsub_hangs(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeOpenOrCreateError as E;
    matches!(
        e,
        E::PublishSubscribeOpenError(PublishSubscribeOpenError::HangsInCreation)
            | E::PublishSubscribeCreateError(PublishSubscribeCreateError::HangsInCreation)
    )
}

/// Opens (or creates) the data service of a stream with calflow's settings.
fn data_service<T: Record>(
    node: &Node<ipc::Service>,
    name: &str,
    flavour: Flavour,
    presence: Presence,
) -> Result<PubSubFactory<ipc::Service, [T], ()>, PortError> {
    let service = service_name(name)?;
    let builder = || {
        let builder = node
            .service_builder(&service)
            .publish_subscribe::<[T]>()
            .max_publishers(Qos::MAX_PUBLISHERS)
            .max_nodes(Qos::MAX_NODES);
        match flavour {
            Flavour::Lossless => builder
                .enable_safe_overflow(false)
                .history_size(Qos::history::<T>())
                .subscriber_max_buffer_size(Qos::LOSSLESS_BUFFER)
                .max_subscribers(Qos::MAX_PIPELINE_SUBSCRIBERS),
            Flavour::Public => builder
                .enable_safe_overflow(true)
                .history_size(1)
                .subscriber_max_buffer_size(Qos::TAP_BUFFER)
                .max_subscribers(Qos::MAX_TAPS),
        }
    };
    match presence {
        Presence::OpenOrCreate => open_or_recreate(
            node,
            name,
            MessagingPattern::PublishSubscribe,
            pubsub_hangs,
            || builder().open_or_create(),
        ),
        Presence::MustExist => builder().open().map_err(|e| open_error(name)(&e)),
    }
}

/// Opens (or creates) the event service paired with a stream.
fn event_service(
    node: &Node<ipc::Service>,
    name: &str,
    presence: Presence,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, PortError> {
    let service = service_name(name)?;
    let builder = || {
        node.service_builder(&service)
            .event()
            .max_notifiers(Qos::MAX_PUBLISHERS)
            .max_listeners(Qos::MAX_TAPS)
            .max_nodes(Qos::MAX_NODES)
            .event_id_max_value(event::MAX)
    };
    match presence {
        Presence::OpenOrCreate => open_or_recreate(
            node,
            name,
            MessagingPattern::Event,
            |e| {
                matches!(
                    e,
                    EventOpenOrCreateError::EventOpenError(EventOpenError::HangsInCreation)
                )
            },
            || builder().open_or_create(),
        ),
        Presence::MustExist => builder().open().map_err(|e| open_error(name)(&e)),
    }
}

/// Opens (or creates) the replay service of a lossless edge. A request is the first sequence
/// number a reader wants; the writer (and its restarted successor) reads them.
fn replay_service(
    node: &Node<ipc::Service>,
    lossless: &str,
) -> Result<PubSubFactory<ipc::Service, u64, ()>, PortError> {
    let name = replay_name(lossless);
    let service = service_name(&name)?;
    open_or_recreate(
        node,
        &name,
        MessagingPattern::PublishSubscribe,
        pubsub_hangs,
        || {
            node.service_builder(&service)
                .publish_subscribe::<u64>()
                .max_publishers(2 * Qos::MAX_PIPELINE_SUBSCRIBERS)
                .max_subscribers(Qos::MAX_PUBLISHERS)
                .subscriber_max_buffer_size(Qos::MAX_PIPELINE_SUBSCRIBERS)
                .max_nodes(Qos::MAX_NODES)
                .open_or_create()
        },
    )
}

/// The last records a writer sent, kept for readers that ask for a replay.
struct ReplayRing<T: Record> {
    requests: Subscriber<ipc::Service, u64, ()>,
    capacity: usize,
    /// When to look next for requests and for readers that can resume: looking costs more
    /// than sending a batch, so it is done at most every [`REPLAY_LOOK`].
    next_look: Cell<Instant>,
    /// `None` until the first send.
    records: Option<VecDeque<T>>,
}

impl<T: Record> ReplayRing<T> {
    fn open(node: &Node<ipc::Service>, lossless: &str) -> Result<Option<Self>, PortError> {
        let capacity = Qos::replay::<T>();
        if capacity == 0 {
            return Ok(None);
        }
        let service = replay_service(node, lossless)?;
        let requests = service
            .subscriber_builder()
            .create()
            .map_err(|e| open_error(lossless)(&e))?;
        Ok(Some(Self {
            requests,
            capacity,
            next_look: Cell::new(Instant::now()),
            records: None,
        }))
    }

    /// Whether it is time to look again (see `next_look`).
    fn look(&self) -> bool {
        let now = Instant::now();
        if now < self.next_look.get() {
            return false;
        }
        self.next_look.set(now + REPLAY_LOOK);
        true
    }

    fn keep(&mut self, sent: &[T]) {
        // From the first record on, whether or not a reader that can resume is subscribed
        // now: one may be between its crash and its restart, and ask for all of it.
        let records = self.records.get_or_insert_with(|| {
            // Touched now, so that the ring filling up does not show as growth later.
            let mut records = VecDeque::with_capacity(self.capacity);
            records.resize(self.capacity, T::default());
            records.clear();
            records
        });
        let sent = &sent[sent.len().saturating_sub(self.capacity)..];
        let overflow = (records.len() + sent.len()).saturating_sub(self.capacity);
        records.drain(..overflow);
        records.extend(sent.iter().copied());
    }

    /// The oldest sequence number asked for since the last look, if any. Asked before the
    /// first send, the answer is that there is nothing to send again.
    fn requested(&self) -> Option<u64> {
        if !self.look() {
            return None;
        }
        let mut from: Option<u64> = None;
        while let Ok(Some(request)) = self.requests.receive() {
            from = Some(from.map_or(*request, |f| f.min(*request)));
        }
        from
    }

    /// The records kept from `from` on.
    fn since(&self, from: u64) -> Vec<T> {
        let Some(records) = &self.records else {
            return Vec::new();
        };
        let start = records.partition_point(|r| r.seq() < from);
        records.range(start..).copied().collect()
    }
}

/// Counters of one port, shown by `calflow list`.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct PortCounters {
    /// Records sent or received.
    pub records: u64,
    /// Batches sent or received.
    pub batches: u64,
    /// Gaps seen in the sequence numbers (inputs only).
    pub gaps: u64,
    /// Records missing in those gaps (inputs only).
    pub lost: u64,
}

/// One half of a stream (the lossless or the public one): publisher plus notifier.
struct Writer<T: Record> {
    service: PubSubFactory<ipc::Service, [T], ()>,
    publisher: Publisher<ipc::Service, [T], ()>,
    notifier: Notifier<ipc::Service>,
    flavour: Flavour,
}

impl<T: Record> Writer<T> {
    fn open(node: &Node<ipc::Service>, name: &str, flavour: Flavour) -> Result<Self, PortError> {
        let err = open_error(name);
        let service = data_service::<T>(node, name, flavour, Presence::OpenOrCreate)?;
        let backpressure = match flavour {
            Flavour::Lossless => BackpressureStrategy::RetryUntilDelivered,
            Flavour::Public => BackpressureStrategy::DiscardData,
        };
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(Qos::MAX_BATCH)
            .backpressure_strategy(backpressure)
            .create()
            .map_err(|e| err(&e))?;
        let notifier = event_service(node, name, Presence::OpenOrCreate)?
            .notifier_builder()
            .create()
            .map_err(|e| err(&e))?;
        Ok(Self {
            service,
            publisher,
            notifier,
            flavour,
        })
    }

    fn has_readers(&self) -> bool {
        self.service.dynamic_config().number_of_subscribers() > 0
    }

    /// Sends `len` records made by `make(i)`, written straight into the loaned shared memory,
    /// and hands them once to `sent`.
    fn send_with(
        &self,
        len: usize,
        make: &impl Fn(usize) -> T,
        mut sent: impl FnMut(&[T]),
    ) -> Result<(), WriteError> {
        let deadline = Instant::now() + UNDELIVERED_TIMEOUT;
        let mut first = true;
        loop {
            let sample = self
                .publisher
                .loan_slice_uninit(len)
                .map_err(|e| WriteError::Failed(format!("{e:?}")))?
                .write_from_fn(make);
            if std::mem::take(&mut first) {
                sent(sample.payload());
            }
            let delivered = match sample.send() {
                Ok(delivered) => delivered,
                // A lossless send that waits for a full reader fails when a signal cuts its
                // sleep short (iceoryx2 says InternalError; the batch reached only some
                // readers). SIGTERM ends the send; anything else (SIGCONT after SIGSTOP, a
                // debugger) sends it again, and readers that had it drop the copy.
                Err(_) if crate::runtime::driver::terminated() => {
                    return Err(WriteError::Terminated)
                }
                Err(iceoryx2::port::SendError::InternalError) => continue,
                Err(e) => return Err(WriteError::Failed(format!("{e:?}"))),
            };
            self.notifier
                .notify_with_custom_event_id(EventId::new(event::DATA))
                .map_err(|e| WriteError::Failed(format!("{e:?}")))?;
            let readers = self.service.dynamic_config().number_of_subscribers();
            if self.flavour == Flavour::Public || delivered >= readers {
                return Ok(());
            }
            // iceoryx2 skips a reader whose buffer is full while it has not yet attached to
            // the connection (it cannot tell it from a dead one): a producer that starts with
            // a burst outruns a reader that is still waking. Send the batch again once the
            // reader had time to attach; readers that got it drop the copy by its sequence
            // number. A reader that never attaches is dead, and given up after the timeout.
            if Instant::now() >= deadline {
                tracing::warn!(
                    service = %self.service.name(),
                    "{} of {readers} readers took no batch for {UNDELIVERED_TIMEOUT:?}; sending without them",
                    readers - delivered
                );
                return Ok(());
            }
            if crate::runtime::driver::pause(UNDELIVERED_RETRY).is_err() {
                return Err(WriteError::Terminated);
            }
        }
    }

    fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        // Best effort: a failure here only delays a new reader to the next send.
        let _ = self.publisher.update_connections();
    }

    fn end(&self) {
        self.signal(event::END_OF_STREAM);
    }

    fn signal(&self, event: usize) {
        // Best effort: a reader that has gone needs no marker.
        let _ = self
            .notifier
            .notify_with_custom_event_id(EventId::new(event));
    }
}

/// An output port: numbers each record and sends it on the lossless edge and, when anyone
/// listens, on the public stream.
pub struct Output<T: Record> {
    name: String,
    lossless: Writer<T>,
    public: Writer<T>,
    replay: Option<ReplayRing<T>>,
    /// Whether [`Output::end`] was called: a replay after it is followed by the end again.
    ended: Cell<bool>,
    next_seq: u64,
    counters: PortCounters,
}

impl<T: Record> Output<T> {
    pub fn open(
        node: &Node<ipc::Service>,
        pipeline: &str,
        stage: &str,
        port: &str,
    ) -> Result<Self, PortError> {
        let lossless = lossless_name(pipeline, stage, port);
        Ok(Self {
            name: format!("{stage}/{port}"),
            lossless: Writer::open(node, &lossless, Flavour::Lossless)?,
            public: Writer::open(node, &public_name(pipeline, stage, port), Flavour::Public)?,
            replay: ReplayRing::open(node, &lossless)?,
            ended: Cell::new(false),
            next_seq: 0,
            counters: PortCounters::default(),
        })
    }

    /// Numbers the next record `seq` (a restarted stage resuming its stream).
    pub fn resume_at(&mut self, seq: u64) {
        self.next_seq = seq;
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn counters(&self) -> PortCounters {
        self.counters
    }

    /// Pipeline stages subscribed to this port (on its lossless edge).
    pub fn readers(&self) -> usize {
        self.lossless
            .service
            .dynamic_config()
            .number_of_subscribers()
    }

    /// The sequence number the next record sent will carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Sends `records` (split into batches of at most [`Qos::MAX_BATCH`]), assigning their
    /// sequence numbers.
    pub fn send(&mut self, records: &mut [T]) -> Result<(), SendError> {
        for record in records.iter_mut() {
            record.set_seq(self.next_seq);
            self.next_seq += 1;
        }
        self.send_numbered(records)
    }

    /// Sends `records` with the sequence numbers they carry: a stage that passes one record on
    /// for each it receives keeps its input's numbering, so that after it restarts its stream
    /// goes on from where the input is and its readers see the hole as a gap.
    pub fn send_numbered(&mut self, records: &[T]) -> Result<(), SendError> {
        self.send_map(records, |_, record| *record)
    }

    /// Sends one record for each of `input`, made by `make(index, input)` straight into
    /// shared memory (no intermediate buffer), with the sequence numbers `make` gives them.
    pub fn send_map<S>(
        &mut self,
        input: &[S],
        make: impl Fn(usize, &S) -> T,
    ) -> Result<(), SendError> {
        self.serve_replays()?;
        let port = &self.name;
        let failed = |e| send_error(port, e);
        for (n, chunk) in input.chunks(Qos::MAX_BATCH).enumerate() {
            let item = |i: usize| make(n * Qos::MAX_BATCH + i, &chunk[i]);
            let replay = &mut self.replay;
            self.lossless
                .send_with(chunk.len(), &item, |sent| {
                    if let Some(ring) = replay.as_mut() {
                        ring.keep(sent);
                    }
                })
                .map_err(failed)?;
            // The public copy costs a loan and a copy; a sample stream skips it while nobody
            // taps. The low-rate streams always send it, so that its history hands a tap that
            // joins later the latest record at once (the estimate, say).
            if self.public.has_readers() || T::TYPE_NAME != super::records::Sample::TYPE_NAME {
                self.public
                    .send_with(chunk.len(), &item, |_| {})
                    .map_err(failed)?;
            }
            self.counters.records += chunk.len() as u64;
            self.counters.batches += 1;
        }
        if let Some(last) = input.last() {
            self.next_seq = make(input.len() - 1, last).seq() + 1;
        }
        Ok(())
    }

    /// Sends again, on the lossless edge only, what restarted readers asked for since the
    /// last look. Called before every send; a writer that may go quiet for long calls it
    /// from its tick too.
    pub fn serve_replays(&self) -> Result<(), SendError> {
        let Some(ring) = &self.replay else {
            return Ok(());
        };
        let Some(from) = ring.requested() else {
            return Ok(());
        };
        let records = ring.since(from);
        tracing::info!(
            port = %self.name,
            from,
            records = records.len(),
            "a restarted reader asked for a replay"
        );
        for chunk in records.chunks(Qos::MAX_BATCH) {
            self.lossless
                .send_with(chunk.len(), &|i| chunk[i], |_| {})
                .map_err(|e| send_error(&self.name, e))?;
        }
        // Even an empty replay is answered: the reader then knows that everything sent before
        // its request is in its buffer (a stage reading two streams of one writer waits for
        // that, see the integrate stage).
        self.lossless.signal(event::REPLAY_DONE);
        if self.ended.get() {
            self.lossless.end();
        }
        Ok(())
    }

    /// Connects readers that joined since the last send, handing them the stream's history:
    /// for a stream that sends rarely, so a new reader need not wait for the next record.
    pub fn update_connections(&self) {
        self.lossless.update_connections();
        self.public.update_connections();
    }

    /// Tells the taps that the stream has ended (the pipeline's readers go on with the stage's
    /// successor).
    pub fn end_public(&self) {
        self.public.end();
    }

    /// Tells every reader that the stream has ended.
    pub fn end(&self) {
        self.ended.set(true);
        self.lossless.end();
        self.public.end();
    }

    /// How long a finished writer stays after its last reader went: one that keeps a replay
    /// waits for a crashed reader's successor, whose node removes the dead reader a moment
    /// before it subscribes and asks for its replay.
    pub fn linger_grace(&self) -> Duration {
        if self.replay.as_ref().is_some_and(|r| r.records.is_some()) {
            LINGER_GRACE
        } else {
            Duration::ZERO
        }
    }
}

/// What the stage driver does with any output, whatever its records: serve it, end it, and
/// linger until its readers have drained it.
pub trait OutputPort {
    fn counters(&self) -> PortCounters;
    fn serve_replays(&self) -> Result<(), SendError>;
    fn update_connections(&self);
    fn end(&self);
    fn end_public(&self);
    fn readers(&self) -> usize;
    fn linger_grace(&self) -> Duration;
}

impl<T: Record> OutputPort for Output<T> {
    fn counters(&self) -> PortCounters {
        Output::counters(self)
    }
    fn serve_replays(&self) -> Result<(), SendError> {
        Output::serve_replays(self)
    }
    fn update_connections(&self) {
        Output::update_connections(self)
    }
    fn end(&self) {
        Output::end(self)
    }
    fn end_public(&self) {
        Output::end_public(self)
    }
    fn readers(&self) -> usize {
        Output::readers(self)
    }
    fn linger_grace(&self) -> Duration {
        Output::linger_grace(self)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SendError {
    #[error("cannot send on `{port}`: {detail}")]
    Failed { port: String, detail: String },
    /// SIGTERM or SIGINT came while the send waited for a reader.
    #[error("stopped while sending")]
    Terminated,
}

fn send_error(port: &str, e: WriteError) -> SendError {
    match e {
        WriteError::Failed(detail) => SendError::Failed {
            port: port.to_string(),
            detail,
        },
        WriteError::Terminated => SendError::Terminated,
    }
}

/// Why [`Writer::send_with`] gave up.
enum WriteError {
    Failed(String),
    Terminated,
}

#[derive(Debug, thiserror::Error)]
#[error("cannot receive on `{port}`: {detail}")]
pub struct ReceiveError {
    pub port: String,
    pub detail: String,
}

/// An input port: a subscriber with its listener, checking sequence numbers for gaps.
///
/// Methods take `&self` so that a WaitSet can hold the listener while the stage receives.
pub struct Input<T: Record> {
    name: String,
    subscriber: Subscriber<ipc::Service, [T], ()>,
    /// Shared with the stage driver, which waits on it while the stage owns the port.
    listener: Rc<Listener<ipc::Service>>,
    next_seq: Cell<Option<u64>>,
    /// Until when records past `next_seq` are set aside for the replay asked for by
    /// [`Input::resume`] (they come again in it).
    awaiting_replay: Cell<Option<Instant>>,
    /// Set by [`Input::writer_finished`].
    writer_gone: Cell<bool>,
    /// Kept open: it tells the writer to keep a replay ring, and keeps a request deliverable
    /// until the writer reads it.
    replay_request: RefCell<Option<Publisher<ipc::Service, u64, ()>>>,
    ended: Cell<bool>,
    counters: Cell<PortCounters>,
    _record: PhantomData<T>,
}

impl<T: Record> Input<T> {
    /// Subscribes to `service` (a lossless name for pipeline edges, a public one for taps),
    /// creating it if its writer has not started yet.
    pub fn open(
        node: &Node<ipc::Service>,
        service: &str,
        flavour: Flavour,
    ) -> Result<Self, PortError> {
        Self::open_with(node, service, flavour, Presence::OpenOrCreate)
    }

    /// Subscribes to a stream that must already exist (a tap on a running pipeline).
    pub fn open_existing(
        node: &Node<ipc::Service>,
        service: &str,
        flavour: Flavour,
    ) -> Result<Self, PortError> {
        Self::open_with(node, service, flavour, Presence::MustExist)
    }

    fn open_with(
        node: &Node<ipc::Service>,
        service: &str,
        flavour: Flavour,
        presence: Presence,
    ) -> Result<Self, PortError> {
        let err = open_error(service);
        let data = data_service::<T>(node, service, flavour, presence)?;
        let buffer = match flavour {
            Flavour::Lossless => Qos::LOSSLESS_BUFFER,
            Flavour::Public => Qos::TAP_BUFFER,
        };
        let subscriber = data
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| err(&e))?;
        let listener = event_service(node, service, presence)?
            .listener_builder()
            .create()
            .map_err(|e| err(&e))?;
        Ok(Self {
            name: service.to_string(),
            subscriber,
            listener: Rc::new(listener),
            // A pipeline reader starts before its writer, so the first record it is owed is
            // seq 0; a reader restarted mid-stream thus counts what it missed as lost. A tap
            // joins whenever it likes and counts gaps from its first record on.
            next_seq: Cell::new((flavour == Flavour::Lossless).then_some(0)),
            awaiting_replay: Cell::new(None),
            replay_request: RefCell::new(None),
            writer_gone: Cell::new(false),
            ended: Cell::new(false),
            counters: Cell::new(PortCounters::default()),
            _record: PhantomData,
        })
    }

    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// The listener, for the driver to wait on while the stage keeps the port.
    pub fn listener_handle(&self) -> Rc<Listener<ipc::Service>> {
        Rc::clone(&self.listener)
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Whether the writer has said the stream ended (and everything before was received).
    pub fn ended(&self) -> bool {
        self.ended.get()
    }

    pub fn counters(&self) -> PortCounters {
        self.counters.get()
    }

    /// The sequence number of the next record this reader is owed: what a checkpoint keeps.
    pub fn next_seq(&self) -> Option<u64> {
        self.next_seq.get()
    }

    /// Makes this reader one that survives a crash: call it at start in a stage that
    /// checkpoints, before it says it is ready. From then on the writer keeps what it sends
    /// for a replay (see [`Qos::replay`]). With `Some(seq)`, after a restart, it asks the
    /// writer to send again what it still has from `seq` on and drops what comes twice; what
    /// the writer no longer has shows as a gap, as it would without the replay.
    pub fn resume(&self, node: &Node<ipc::Service>, from: Option<u64>) -> Result<(), PortError> {
        let publisher = replay_service(node, &self.name)?
            .publisher_builder()
            .create()
            .map_err(|e| open_error(&self.name)(&e))?;
        if let Some(seq) = from {
            publisher
                .send_copy(seq)
                .map_err(|e| open_error(&self.name)(&e))?;
            self.next_seq.set(Some(seq));
            self.awaiting_replay.set(Some(Instant::now() + REPLAY_WAIT));
        }
        *self.replay_request.borrow_mut() = Some(publisher);
        Ok(())
    }

    /// Whether this reader, resumed after a restart, still waits for its replay: until then
    /// it has not seen everything its writer sent before the restart.
    pub fn replaying(&self) -> bool {
        self.awaiting_replay
            .get()
            .is_some_and(|until| Instant::now() < until)
    }

    /// Expects `seq` next, for a reader restarted on an edge with a history instead of a
    /// replay (regressors, calibrations): what the history holds before it is dropped as
    /// already had, and a history that does not reach back to it is a loss.
    pub fn expect_from(&self, seq: u64) {
        self.next_seq.set(Some(seq));
    }

    /// The writer has finished and exited, so its end of stream will not come: the stream
    /// ends once what is buffered has been drained.
    pub fn writer_finished(&self) {
        self.writer_gone.set(true);
        self.awaiting_replay.set(None);
    }

    /// Takes the pending notifications, then hands every waiting batch to `batch` with the
    /// number of records lost just before it (0 when the sequence is unbroken).
    pub fn drain(&self, mut batch: impl FnMut(&[T], u64)) -> Result<usize, ReceiveError> {
        let (mut end_seen, mut replay_done) = (false, false);
        self.listener
            .try_wait(|activation| match activation.id.as_value() {
                event::END_OF_STREAM => end_seen = true,
                event::REPLAY_DONE => replay_done = true,
                _ => {}
            })
            .map_err(|e| self.receive_error(e))?;
        let mut received = 0;
        // Data sent before the end marker is already in our buffer, so draining after seeing
        // the marker loses nothing.
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| self.receive_error(e))?
        {
            let mut records: &[T] = sample.payload();
            if let Some(next) = self.next_seq.get() {
                // Records sent again to a reader that had them already: a batch resent after
                // a reader attached late (see `Writer::send_with`), or a replay.
                if records.first().is_some_and(|r| r.seq() < next) {
                    records = &records[records.partition_point(|r| r.seq() < next)..];
                }
                let Some(first) = records.first() else {
                    continue;
                };
                if let Some(until) = self.awaiting_replay.get() {
                    if first.seq() > next && Instant::now() < until {
                        continue;
                    }
                    self.awaiting_replay.set(None);
                }
            }
            if records.is_empty() {
                continue;
            }
            let lost = self.track(records);
            received += records.len();
            batch(records, lost);
        }
        if replay_done {
            // The replay was sent before its marker, so it has been received above.
            self.awaiting_replay.set(None);
        }
        if end_seen || self.writer_gone.get() {
            self.ended.set(true);
        }
        Ok(received)
    }

    /// Like [`Input::drain`], for a stream with several independent writers (each
    /// `calflow mark` numbers its records from 0): every record is handed on, none is taken
    /// for a repeat by its sequence number. The reader tells repeats apart by their content.
    pub fn drain_unsequenced(&self, mut batch: impl FnMut(&[T])) -> Result<usize, ReceiveError> {
        self.listener
            .try_wait(|_| {})
            .map_err(|e| self.receive_error(e))?;
        let mut received = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| self.receive_error(e))?
        {
            let records: &[T] = sample.payload();
            let mut counters = self.counters.get();
            counters.records += records.len() as u64;
            counters.batches += 1;
            self.counters.set(counters);
            received += records.len();
            batch(records);
        }
        Ok(received)
    }

    fn track(&self, records: &[T]) -> u64 {
        let mut counters = self.counters.get();
        let mut lost = 0;
        if let (Some(first), Some(last)) = (records.first(), records.last()) {
            if let Some(expected) = self.next_seq.get() {
                if first.seq() > expected {
                    lost = first.seq() - expected;
                    counters.gaps += 1;
                    counters.lost += lost;
                }
            }
            self.next_seq.set(Some(last.seq() + 1));
        }
        counters.records += records.len() as u64;
        counters.batches += 1;
        self.counters.set(counters);
        lost
    }

    fn receive_error(&self, e: impl core::fmt::Debug) -> ReceiveError {
        ReceiveError {
            port: self.name.clone(),
            detail: format!("{e:?}"),
        }
    }
}
