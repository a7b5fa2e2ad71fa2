//! The replay protocol of a lossless edge: a reader restarted after a crash asks on
//! `.../lossless/replay` for the records from its last checkpoint on, and the writer sends
//! them again from the ring it keeps (its size is the record type's
//! [`Delivery::replay`](crate::runtime::records::Delivery::replay)).

use std::cell::Cell;
use std::collections::VecDeque;
use std::time::Instant;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::names::{replay_name, service_name};
use super::open::{open_error, open_or_recreate, pubsub_hangs};
use super::qos::REPLAY_LOOK;
use super::{PortError, Qos};
use crate::runtime::records::Record;

/// Opens (or creates) the replay service of a lossless edge. A request is the first sequence
/// number a reader wants; the writer (and its restarted successor) reads them.
pub(super) fn replay_service(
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

/// The last records a writer sent, at most `capacity` of them, oldest first: what a reader
/// that asks for a replay is sent again (here, and by a bridge's export across hosts).
pub struct Recent<T: Record> {
    capacity: usize,
    /// Allocated and touched when the writer opens, so that neither its first send (for a
    /// segment stream, seconds into a run) nor the ring filling up shows as growth later.
    records: VecDeque<T>,
}

impl<T: Record> Recent<T> {
    /// Room for the record type's [`Delivery::replay`](crate::runtime::records::Delivery::replay).
    pub fn of_delivery() -> Self {
        Self::with_capacity(T::DELIVERY.replay)
    }

    pub fn with_capacity(capacity: usize) -> Self {
        let mut records = VecDeque::with_capacity(capacity);
        records.resize(capacity, T::default());
        records.clear();
        Self { capacity, records }
    }

    /// Keeps `sent`, forgetting the oldest records beyond the capacity.
    pub fn keep(&mut self, sent: &[T]) {
        let records = &mut self.records;
        let sent = &sent[sent.len().saturating_sub(self.capacity)..];
        let overflow = (records.len() + sent.len()).saturating_sub(self.capacity);
        records.drain(..overflow);
        // By reference, not `.copied()`: a slice of `Copy` records is then one memcpy (at
        // most two, where the ring wraps), not a write per record.
        records.extend(sent);
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// The records kept from sequence number `from` on.
    pub fn since(&self, from: u64) -> Vec<T> {
        let records = &self.records;
        let start = records.partition_point(|r| r.seq() < from);
        records.range(start..).copied().collect()
    }
}

/// `records` in batches that each start where the numbering breaks, at most
/// [`Qos::MAX_BATCH`] long: a reader counts a gap only at the start of a batch, so a hole
/// kept in a ring (a writer that went on after a gap) must start one when it is sent again.
///
/// [`Qos::MAX_BATCH`]: super::Qos::MAX_BATCH
pub fn batches<T: Record>(records: &[T]) -> impl Iterator<Item = &[T]> {
    records
        .chunk_by(|a, b| b.seq() == a.seq() + 1)
        .flat_map(|run| run.chunks(super::Qos::MAX_BATCH))
}

/// A writer's [`Recent`] records and the requests of the readers that want them again.
pub(super) struct ReplayRing<T: Record> {
    requests: Subscriber<ipc::Service, u64, ()>,
    /// When to look next for requests and for readers that can resume: looking costs more
    /// than sending a batch, so it is done at most every [`REPLAY_LOOK`].
    next_look: Cell<Instant>,
    recent: Recent<T>,
}

impl<T: Record> ReplayRing<T> {
    pub(super) fn open(
        node: &Node<ipc::Service>,
        lossless: &str,
    ) -> Result<Option<Self>, PortError> {
        if T::DELIVERY.replay == 0 {
            return Ok(None);
        }
        let service = replay_service(node, lossless)?;
        let requests = service
            .subscriber_builder()
            .create()
            .map_err(|e| open_error(lossless)(&e))?;
        Ok(Some(Self {
            requests,
            next_look: Cell::new(Instant::now()),
            recent: Recent::of_delivery(),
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

    pub(super) fn keep(&mut self, sent: &[T]) {
        // From the first record on, whether or not a reader that can resume is subscribed
        // now: one may be between its crash and its restart, and ask for all of it.
        self.recent.keep(sent);
    }

    /// Whether anything has been sent (and kept) yet.
    pub(super) fn has_kept(&self) -> bool {
        !self.recent.is_empty()
    }

    /// The oldest sequence number asked for since the last look, if any. Asked before the
    /// first send, the answer is that there is nothing to send again.
    pub(super) fn requested(&self) -> Option<u64> {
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
    pub(super) fn since(&self, from: u64) -> Vec<T> {
        self.recent.since(from)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::records::Sample;

    fn numbered(seqs: std::ops::Range<u64>) -> Vec<Sample> {
        seqs.map(|seq| {
            let mut s = Sample::default();
            s.set_seq(seq);
            s
        })
        .collect()
    }

    fn seqs(records: &[Sample]) -> Vec<u64> {
        records.iter().map(Record::seq).collect()
    }

    /// The newest records are kept, at most the capacity, and given again from any number.
    #[test]
    fn the_newest_records_are_kept_and_given_again_from_a_number() {
        let mut recent = Recent::<Sample>::with_capacity(5);
        assert!(recent.is_empty());
        recent.keep(&numbered(0..3));
        assert_eq!(seqs(&recent.since(1)), [1, 2]);
        recent.keep(&numbered(3..6));
        assert_eq!(seqs(&recent.since(0)), [1, 2, 3, 4, 5]);
        // A batch larger than the ring leaves its last records.
        recent.keep(&numbered(6..14));
        assert_eq!(seqs(&recent.since(0)), [9, 10, 11, 12, 13]);
        assert_eq!(seqs(&recent.since(12)), [12, 13]);
        assert!(recent.since(14).is_empty());
    }

    /// A hole in the numbering starts a batch, and no batch is longer than the largest.
    #[test]
    fn batches_start_where_the_numbering_breaks() {
        let max = crate::runtime::port::Qos::MAX_BATCH as u64;
        let mut records = numbered(0..3);
        records.extend(numbered(5..7 + 2 * max));
        let batches: Vec<Vec<u64>> = batches(&records).map(seqs).collect();
        assert_eq!(batches[0], [0, 1, 2]);
        assert_eq!(batches[1][0], 5);
        assert!(batches.iter().all(|b| b.len() as u64 <= max));
        assert_eq!(batches.concat(), seqs(&records));
    }
}
