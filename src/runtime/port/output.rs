//! Writers: an output port numbers its records and sends each batch on the lossless edge
//! (retrying until every reader has it) and, when anyone taps, on the public stream; it
//! keeps a replay ring for readers that restart.

use std::cell::Cell;
use std::mem::MaybeUninit;
use std::ops::Range;
use std::time::{Duration, Instant};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::names::{lossless_name, public_name};
use super::open::{data_service, event_service, open_error, Flavour, Presence};
use super::qos::{LINGER_GRACE, UNDELIVERED_RETRY, UNDELIVERED_TIMEOUT};
use super::replay::ReplayRing;
use super::sequence::end_number;
use super::{event, PortCounters, PortError, Qos};
use crate::runtime::records::{PublicCopy, Record};

/// A batch loaned in shared memory, to be written...
type Loan<T> = SampleMutUninit<ipc::Service, [MaybeUninit<T>], ()>;
/// ...and once written, to be sent.
type Written<T> = SampleMut<ipc::Service, [T], ()>;

/// Writes a copy of `records`: one memcpy, not a call per record.
fn copied<T: Record>(records: &[T]) -> impl Fn(Loan<T>) -> Written<T> + '_ {
    move |loan| loan.write_from_slice(records)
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

    /// A batch of `len` records written by `write` into a loan of shared memory, not sent.
    fn loan(
        &self,
        len: usize,
        write: &impl Fn(Loan<T>) -> Written<T>,
    ) -> Result<Written<T>, WriteError> {
        let loan = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| WriteError::Failed(format!("{e:?}")))?;
        Ok(write(loan))
    }

    /// Sends `len` records, written by `write` straight into the loaned shared memory, and
    /// hands them once to `sent`.
    fn send_with(
        &self,
        len: usize,
        write: &impl Fn(Loan<T>) -> Written<T>,
        mut sent: impl FnMut(&[T]),
    ) -> Result<(), WriteError> {
        let deadline = Instant::now() + UNDELIVERED_TIMEOUT;
        let mut first = true;
        loop {
            let sample = self.loan(len, write)?;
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
        // A new pipeline reader may have been handed the stream's history, which iceoryx2
        // does not announce: tell the readers, so that it takes the history at once rather
        // than at its own next tick. (Counting readers would miss one that replaced a dead one
        // meanwhile; taps are not told, or a tap's `--timeout` would never expire.)
        if self.flavour == Flavour::Lossless && self.has_readers() {
            self.signal(event::DATA);
        }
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
    /// The output `port` of `stage`, keeping a replay ring for readers that restart (as
    /// the record type's delivery says).
    pub fn open(
        node: &Node<ipc::Service>,
        pipeline: &str,
        stage: &str,
        port: &str,
    ) -> Result<Self, PortError> {
        Self::open_keeping(node, pipeline, stage, port, true)
    }

    /// Like [`Output::open`]; with `keep` false, no replay ring: for a stage no other stage
    /// of its pipeline reads (the last of a chain, read by taps if at all), which no
    /// restarted reader will ask for a replay. Every batch is then one copy less, and a
    /// stream nobody taps is not written at all.
    pub fn open_keeping(
        node: &Node<ipc::Service>,
        pipeline: &str,
        stage: &str,
        port: &str,
        keep: bool,
    ) -> Result<Self, PortError> {
        let lossless = lossless_name(pipeline, stage, port);
        Ok(Self {
            name: format!("{stage}/{port}"),
            lossless: Writer::open(node, &lossless, Flavour::Lossless)?,
            public: Writer::open(node, &public_name(pipeline, stage, port), Flavour::Public)?,
            replay: match keep {
                true => ReplayRing::open(node, &lossless)?,
                false => None,
            },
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
        self.send_updated(records, |_, _| {})
    }

    /// Sends one record for each of `input`, made by `make(index, input)` straight into
    /// shared memory (no intermediate buffer), with the sequence numbers `make` gives them.
    pub fn send_map<S>(
        &mut self,
        input: &[S],
        make: impl Fn(usize, &S) -> T,
    ) -> Result<(), SendError> {
        self.send_written(input.len(), |range, loan| {
            let chunk = &input[range.clone()];
            loan.write_from_fn(|i| make(range.start + i, &chunk[i]))
        })?;
        if let Some(last) = input.last() {
            self.next_seq = make(input.len() - 1, last).seq() + 1;
        }
        Ok(())
    }

    /// Sends `records` with the sequence numbers they carry, each changed by
    /// `update(index, record)` in place once copied into shared memory: for a stage that
    /// passes on every record it receives, changed. Made whole and returned instead, every
    /// record went through the stack, which at full rate cost `correct` more than the change.
    pub fn send_updated(
        &mut self,
        records: &[T],
        update: impl Fn(usize, &mut T),
    ) -> Result<(), SendError> {
        self.send_written(records.len(), |range, loan| {
            let start = range.start;
            let mut written = loan.write_from_slice(&records[range]);
            for (i, record) in written.payload_mut().iter_mut().enumerate() {
                update(start + i, record);
            }
            written
        })?;
        if let Some(last) = records.last() {
            self.next_seq = last.seq() + 1;
        }
        Ok(())
    }

    /// Sends `len` records in batches of at most [`Qos::MAX_BATCH`], each written into its
    /// loan by `write(range, loan)`, `range` the batch's records among the `len`.
    fn send_written(
        &mut self,
        len: usize,
        write: impl Fn(Range<usize>, Loan<T>) -> Written<T>,
    ) -> Result<(), SendError> {
        self.serve_replays()?;
        let port = &self.name;
        let failed = |e| send_error(port, e);
        // See `PublicCopy` for which streams skip the public copy while nobody taps.
        let public = T::DELIVERY.public == PublicCopy::Always || self.public.has_readers();
        // A stream without history that no pipeline stage reads (yet, or any more: a reader
        // restarting asks for a replay, which the ring serves) is only kept.
        let lossless = T::DELIVERY.history > 0 || self.lossless.has_readers();
        for start in (0..len).step_by(Qos::MAX_BATCH) {
            let range = start..len.min(start + Qos::MAX_BATCH);
            let batch = range.len();
            let write = |loan| write(range.clone(), loan);
            let Self {
                lossless: edge,
                public: tap,
                replay,
                ..
            } = self;
            let kept = replay.is_some();
            let mut keep = |sent: &[T]| {
                if let Some(ring) = replay.as_mut() {
                    ring.keep(sent);
                }
            };
            if lossless {
                // What was written for the edge is copied to the taps, not written again.
                let mut public_sent = Ok(());
                let pass_on = |sent: &[T]| {
                    keep(sent);
                    if public {
                        public_sent = tap.send_with(sent.len(), &copied(sent), |_| {});
                    }
                };
                edge.send_with(batch, &write, pass_on).map_err(failed)?;
                public_sent.map_err(failed)?;
            } else if public {
                // Only taps read it: written into their loan, and kept from there.
                tap.send_with(batch, &write, keep).map_err(failed)?;
            } else if kept {
                // Written into a loan that is not sent, only to be kept.
                keep(edge.loan(batch, &write).map_err(failed)?.payload());
            }
            self.counters.records += batch as u64;
            self.counters.batches += 1;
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
        for chunk in super::replay::batches(&records) {
            self.lossless
                .send_with(chunk.len(), &copied(chunk), |_| {})
                .map_err(|e| send_error(&self.name, e))?;
        }
        // Even an empty replay is answered: the reader then knows that everything sent before
        // its request is in its buffer (a stage reading two streams of one writer waits for
        // that, see the integrate stage).
        self.lossless.signal(event::REPLAY_DONE);
        if self.ended.get() {
            self.end_lossless();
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

    /// Tells every reader that the stream has ended, and the pipeline's readers how many
    /// records it had (see [`super::sequence`]).
    pub fn end(&self) {
        self.ended.set(true);
        self.end_lossless();
        self.public.end();
    }

    /// Tells the readers again that the stream has ended (a reader restarted meanwhile).
    pub fn remind_end(&self) {
        self.lossless.end();
        self.public.end();
    }

    /// The end record, then the end marker, on the lossless edge.
    fn end_lossless(&self) {
        let mut end = T::default();
        end.set_seq(end_number(self.next_seq));
        // Best effort, as the marker: without it a reader that missed the tail cannot tell.
        if let Err(WriteError::Failed(detail)) = self.lossless.send_with(1, &copied(&[end]), |_| {})
        {
            tracing::warn!(port = %self.name, "cannot send the end record: {detail}");
        }
        self.lossless.end();
    }

    /// How long a finished writer stays after its last reader went: one that keeps a replay
    /// waits for a crashed reader's successor, whose node removes the dead reader a moment
    /// before it subscribes and asks for its replay.
    pub fn linger_grace(&self) -> Duration {
        if self.replay.as_ref().is_some_and(ReplayRing::has_kept) {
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
    fn remind_end(&self);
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
    fn remind_end(&self) {
        Output::remind_end(self)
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
