//! Readers: an input port drains its subscriber, dropping what it had already and counting
//! gaps (see [`super::sequence`]), and can ask its writer for a replay after a restart.

use std::cell::{Cell, RefCell};
use std::marker::PhantomData;
use std::rc::Rc;
use std::time::Instant;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::open::{data_service, event_service, open_error, Flavour, Presence};
use super::qos::REPLAY_WAIT;
use super::replay::replay_service;
use super::sequence::{end_count, Sequence};
use super::{event, PortCounters, PortError, Qos};
use crate::runtime::records::Record;

#[derive(Debug, thiserror::Error)]
#[error("cannot receive on `{port}`: {detail}")]
pub struct ReceiveError {
    pub port: String,
    pub detail: String,
}

/// An input's listener, shared by the input and the stage driver that waits on it. The driver
/// marks the inputs its wait saw nothing on, and their next drain takes nothing (a look at an
/// idle input costs two system calls).
pub struct InputEvents {
    listener: Listener<ipc::Service>,
    quiet: Cell<bool>,
}

impl InputEvents {
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Tells the input whether the wait that woke its stage saw nothing on it. Every record
    /// comes with a notification: a writer announces the history it hands a new reader too
    /// (see `Output::update_connections`).
    pub fn set_quiet(&self, quiet: bool) {
        self.quiet.set(quiet);
    }
}

/// An input port: a subscriber with its listener, checking sequence numbers for gaps.
///
/// Methods take `&self` so that a WaitSet can hold the listener while the stage receives.
pub struct Input<T: Record> {
    name: String,
    subscriber: Subscriber<ipc::Service, [T], ()>,
    /// Shared with the stage driver, which waits on it while the stage owns the port.
    events: Rc<InputEvents>,
    /// What is owed next, what was lost, and whether a replay is awaited.
    sequence: RefCell<Sequence>,
    /// Set by [`Input::writer_finished`].
    writer_gone: Cell<bool>,
    /// Kept open: it tells the writer to keep a replay ring, and keeps a request deliverable
    /// until the writer reads it.
    replay_request: RefCell<Option<Publisher<ipc::Service, u64, ()>>>,
    ended: Cell<bool>,
    /// A pipeline edge's reader (not a tap's).
    lossless: bool,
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
        // The listener first: a record sent once the subscriber exists is then always
        // announced to it (a driver that marks inputs quiet relies on that).
        let listener = event_service(node, service, presence)?
            .listener_builder()
            .create()
            .map_err(|e| err(&e))?;
        let subscriber = data
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| err(&e))?;
        Ok(Self {
            name: service.to_string(),
            subscriber,
            events: Rc::new(InputEvents {
                listener,
                quiet: Cell::new(false),
            }),
            // A pipeline reader starts before its writer, so the first record it is owed is
            // seq 0; a reader restarted mid-stream thus counts what it missed as lost. A tap
            // joins whenever it likes and counts gaps from its first record on.
            sequence: RefCell::new(Sequence::starting_at(
                (flavour == Flavour::Lossless).then_some(0),
            )),
            replay_request: RefCell::new(None),
            writer_gone: Cell::new(false),
            ended: Cell::new(false),
            lossless: flavour == Flavour::Lossless,
            _record: PhantomData,
        })
    }

    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.events.listener
    }

    /// The listener, for the driver to wait on while the stage keeps the port.
    pub fn listener_handle(&self) -> Rc<InputEvents> {
        Rc::clone(&self.events)
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Whether the writer has said the stream ended (and everything before was received).
    pub fn ended(&self) -> bool {
        self.ended.get()
    }

    pub fn counters(&self) -> PortCounters {
        self.sequence.borrow().counters()
    }

    /// The sequence number of the next record this reader is owed: what a checkpoint keeps.
    pub fn next_seq(&self) -> Option<u64> {
        self.sequence.borrow().next()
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
            self.sequence
                .borrow_mut()
                .await_replay(seq, Instant::now() + REPLAY_WAIT);
        }
        *self.replay_request.borrow_mut() = Some(publisher);
        Ok(())
    }

    /// Whether this reader, resumed after a restart, still waits for its replay: until then
    /// it has not seen everything its writer sent before the restart.
    pub fn replaying(&self) -> bool {
        self.sequence.borrow().awaiting_replay(Instant::now())
    }

    /// Expects `seq` next, for a reader restarted on an edge with a history instead of a
    /// replay (regressors, calibrations): what the history holds before it is dropped as
    /// already had, and a history that does not reach back to it is a loss.
    pub fn expect_from(&self, seq: u64) {
        self.sequence.borrow_mut().expect_from(seq);
    }

    /// The writer has finished and exited, so its end of stream will not come: the stream
    /// ends once what is buffered has been drained.
    pub fn writer_finished(&self) {
        self.writer_gone.set(true);
        self.sequence.borrow_mut().stop_awaiting();
    }

    /// Takes the pending notifications, then hands every waiting batch to `batch` with the
    /// number of records lost just before it (0 when the sequence is unbroken).
    pub fn drain(&self, mut batch: impl FnMut(&[T], u64)) -> Result<usize, ReceiveError> {
        let mut received = 0;
        let events = self.receive(|payload| {
            let admitted = self
                .sequence
                .borrow_mut()
                .admit(payload, T::seq, Instant::now());
            if let Some((records, lost)) = admitted {
                received += records.len();
                batch(records, lost);
            }
        })?;
        let mut sequence = self.sequence.borrow_mut();
        if let Some(count) = events.count {
            sequence.end_at(count);
        }
        if events.replay_done {
            // The replay was sent before its marker, so it has been received above.
            sequence.stop_awaiting();
        }
        // An end seen while a replay is awaited is the live stream's: the replay comes
        // first, and its writer ends the stream again after it.
        let ends = events.end && !sequence.awaiting_replay(Instant::now());
        if (ends || self.writer_gone.get()) && !self.ended.get() {
            sequence.close();
            self.ended.set(true);
        }
        Ok(received)
    }

    /// Like [`Input::drain`], for a stream with several independent writers (each
    /// `calflow mark` numbers its records from 0): every record is handed on, none is taken
    /// for a repeat by its sequence number. The reader tells repeats apart by their content.
    pub fn drain_unsequenced(&self, mut batch: impl FnMut(&[T])) -> Result<usize, ReceiveError> {
        let mut received = 0;
        self.receive(|records| {
            self.sequence.borrow_mut().count(records.len());
            received += records.len();
            batch(records);
        })?;
        Ok(received)
    }

    /// Takes the pending notifications, then hands every waiting batch to `each`; which of
    /// the markers were among the notifications.
    fn receive(&self, mut each: impl FnMut(&[T])) -> Result<Markers, ReceiveError> {
        // A writer that has gone sends no more notifications: what it left is taken now.
        if self.events.quiet.get() && !self.writer_gone.get() {
            return Ok(Markers::default());
        }
        let mut markers = Markers::default();
        self.take_notifications(&mut markers)?;
        // Data sent before the end marker is already in our buffer, so draining after seeing
        // the marker loses nothing.
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| self.receive_error(e))?
        {
            match sample.payload() {
                // Only a pipeline edge carries end records.
                [only] if self.lossless && end_count(only.seq()).is_some() => {
                    markers.count = end_count(only.seq())
                }
                records => each(records),
            }
        }
        Ok(markers)
    }

    fn take_notifications(&self, markers: &mut Markers) -> Result<(), ReceiveError> {
        self.events
            .listener
            .try_wait(|activation| match activation.id.as_value() {
                event::END_OF_STREAM => markers.end = true,
                event::REPLAY_DONE => markers.replay_done = true,
                _ => {}
            })
            .map(|_| ())
            .map_err(|e| self.receive_error(e))
    }

    fn receive_error(&self, e: impl core::fmt::Debug) -> ReceiveError {
        ReceiveError {
            port: self.name.clone(),
            detail: format!("{e:?}"),
        }
    }
}

/// The markers a writer sent among its notifications.
#[derive(Default, Clone, Copy)]
struct Markers {
    /// The end of stream.
    end: bool,
    /// The answer to a replay request.
    replay_done: bool,
    /// The record count of the stream, from its writer's end record.
    count: Option<u64>,
}
