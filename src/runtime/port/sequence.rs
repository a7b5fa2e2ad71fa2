//! Sequence tracking of an input: which records of a batch are new, and how many were lost
//! just before them. Pure bookkeeping, no shared memory, so that it is tested on its own.
//!
//! Every record carries its port's sequence number (from 0, +1 per record). A reader drops
//! records numbered below the one it is owed next (a batch resent to a reader that attached
//! late, a replay), and counts a jump past it as a gap.
//!
//! A writer's last record on a pipeline edge is an end record, whose number is [`END_MARK`]
//! plus the count of records its stream had: a reader that never got the stream's tail (its
//! writer died with the records still queued, and the successor, resumed past them, cannot
//! send them again) has no later record to show the jump, and counts the hole at the end.

use std::time::Instant;

use super::PortCounters;

/// Set in the number of an end record; the rest of the number is the stream's record count.
pub(super) const END_MARK: u64 = 1 << 63;

/// The number of an end record for a stream of `count` records.
pub(super) fn end_number(count: u64) -> u64 {
    END_MARK | count
}

/// The record count an end record's number carries; `None` for any other record.
pub(super) fn end_count(seq: u64) -> Option<u64> {
    (seq & END_MARK != 0).then_some(seq & !END_MARK)
}

/// What an input knows about its stream's numbering.
#[derive(Debug, Default)]
pub(super) struct Sequence {
    /// The sequence number of the next record owed; `None` until a tap sees its first.
    next: Option<u64>,
    /// Until when records past `next` are set aside for a replay that was asked for (they
    /// come again in it).
    awaiting_replay: Option<Instant>,
    /// How many records the stream had, from its writer's end record.
    end: Option<u64>,
    counters: PortCounters,
}

impl Sequence {
    /// Owed `first` next (a pipeline reader, which starts before its writer, is owed 0), or,
    /// with `None`, counting gaps from the first record seen (a tap, which joins whenever).
    pub(super) fn starting_at(first: Option<u64>) -> Self {
        Self {
            next: first,
            ..Self::default()
        }
    }

    pub(super) fn next(&self) -> Option<u64> {
        self.next
    }

    pub(super) fn counters(&self) -> PortCounters {
        self.counters
    }

    /// Owed `seq` next, from now on: what is numbered below it has been had already.
    pub(super) fn expect_from(&mut self, seq: u64) {
        self.next = Some(seq);
    }

    /// Owed `seq` next, which a replay asked for will bring: until `until`, records past it
    /// are set aside rather than taken with a gap.
    pub(super) fn await_replay(&mut self, seq: u64, until: Instant) {
        self.next = Some(seq);
        self.awaiting_replay = Some(until);
    }

    /// Whether a replay asked for is still awaited at `now`.
    pub(super) fn awaiting_replay(&self, now: Instant) -> bool {
        self.awaiting_replay.is_some_and(|until| now < until)
    }

    /// No replay is coming any more (its writer has gone, or it has come).
    pub(super) fn stop_awaiting(&mut self) {
        self.awaiting_replay = None;
    }

    /// The new part of a batch received at `now`, with the number of records lost just
    /// before it; `None` when nothing of it is new or it is set aside for a replay. The
    /// records of a batch are numbered in order, as a writer sends them.
    pub(super) fn admit<'a, R>(
        &mut self,
        mut records: &'a [R],
        seq: impl Fn(&R) -> u64,
        now: Instant,
    ) -> Option<(&'a [R], u64)> {
        if let Some(next) = self.next {
            if records.first().is_some_and(|r| seq(r) < next) {
                records = &records[records.partition_point(|r| seq(r) < next)..];
            }
            let first = seq(records.first()?);
            if let Some(until) = self.awaiting_replay {
                if first > next && now < until {
                    return None;
                }
                self.awaiting_replay = None;
            }
        }
        let (first, last) = (seq(records.first()?), seq(records.last()?));
        let mut lost = 0;
        if let Some(expected) = self.next {
            if first > expected {
                lost = first - expected;
                self.counters.gaps += 1;
                self.counters.lost += lost;
            }
        }
        self.next = Some(last.wrapping_add(1));
        self.count(records.len());
        Some((records, lost))
    }

    /// The writer says its stream had `count` records (a replay's end record may say it again).
    pub(super) fn end_at(&mut self, count: u64) {
        self.end = Some(self.end.map_or(count, |had| had.max(count)));
    }

    /// The stream has ended: what its writer's count says was never received is lost.
    pub(super) fn close(&mut self) {
        if let (Some(count), Some(next)) = (self.end, self.next) {
            if count > next {
                self.counters.gaps += 1;
                self.counters.lost += count - next;
                self.next = Some(count);
            }
        }
    }

    /// Counts a batch of a stream whose numbering is not followed (several writers that each
    /// number from 0).
    pub(super) fn count(&mut self, records: usize) {
        self.counters.records += records as u64;
        self.counters.batches += 1;
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    fn admit(sequence: &mut Sequence, records: &[u64]) -> Option<(Vec<u64>, u64)> {
        admit_at(sequence, records, Instant::now())
    }

    fn admit_at(sequence: &mut Sequence, records: &[u64], now: Instant) -> Option<(Vec<u64>, u64)> {
        sequence
            .admit(records, |r| *r, now)
            .map(|(new, lost)| (new.to_vec(), lost))
    }

    #[test]
    fn an_unbroken_stream_loses_nothing() {
        let mut sequence = Sequence::starting_at(Some(0));
        assert_eq!(admit(&mut sequence, &[0, 1, 2]), Some((vec![0, 1, 2], 0)));
        assert_eq!(admit(&mut sequence, &[3, 4]), Some((vec![3, 4], 0)));
        let counters = sequence.counters();
        assert_eq!((counters.records, counters.batches), (5, 2));
        assert_eq!((counters.gaps, counters.lost), (0, 0));
        assert_eq!(sequence.next(), Some(5));
    }

    #[test]
    fn duplicates_are_dropped_and_a_partial_repeat_keeps_its_new_part() {
        let mut sequence = Sequence::starting_at(Some(0));
        admit(&mut sequence, &[0, 1, 2, 3]);
        assert_eq!(admit(&mut sequence, &[0, 1, 2, 3]), None);
        assert_eq!(admit(&mut sequence, &[2, 3, 4, 5]), Some((vec![4, 5], 0)));
        let counters = sequence.counters();
        assert_eq!(
            (counters.records, counters.batches, counters.gaps),
            (6, 2, 0)
        );
    }

    #[test]
    fn a_jump_is_one_gap_counting_what_it_skipped() {
        let mut sequence = Sequence::starting_at(Some(0));
        admit(&mut sequence, &[0, 1]);
        assert_eq!(admit(&mut sequence, &[5, 6]), Some((vec![5, 6], 3)));
        assert_eq!(admit(&mut sequence, &[10]), Some((vec![10], 3)));
        let counters = sequence.counters();
        assert_eq!((counters.gaps, counters.lost), (2, 6));
    }

    #[test]
    fn a_pipeline_reader_counts_a_late_start_as_lost_and_a_tap_does_not() {
        let mut reader = Sequence::starting_at(Some(0));
        assert_eq!(admit(&mut reader, &[7, 8]), Some((vec![7, 8], 7)));
        let mut tap = Sequence::starting_at(None);
        assert_eq!(admit(&mut tap, &[7, 8]), Some((vec![7, 8], 0)));
        assert_eq!(admit(&mut tap, &[10]), Some((vec![10], 1)));
    }

    #[test]
    fn a_writer_that_numbers_from_0_again_is_taken_for_a_repeat_until_it_passes() {
        // A restarted writer resumes its numbering (from its checkpoint or its input's); one
        // that started again from 0 would repeat nothing downstream but be dropped until its
        // numbers pass what the reader had.
        let mut sequence = Sequence::starting_at(Some(0));
        admit(&mut sequence, &[0, 1, 2, 3]);
        assert_eq!(admit(&mut sequence, &[0, 1]), None);
        assert_eq!(admit(&mut sequence, &[2, 3, 4]), Some((vec![4], 0)));
    }

    #[test]
    fn expect_from_drops_what_a_history_repeats_and_counts_what_it_no_longer_holds() {
        let mut sequence = Sequence::starting_at(Some(0));
        sequence.expect_from(5);
        assert_eq!(admit(&mut sequence, &[3, 4, 5, 6]), Some((vec![5, 6], 0)));
        let mut sequence = Sequence::starting_at(Some(0));
        sequence.expect_from(5);
        assert_eq!(admit(&mut sequence, &[8, 9]), Some((vec![8, 9], 3)));
    }

    #[test]
    fn a_resumed_reader_sets_aside_the_live_stream_until_its_replay_comes() {
        let now = Instant::now();
        let mut sequence = Sequence::starting_at(Some(0));
        sequence.await_replay(10, now + Duration::from_secs(6));
        // Live records past the replay come before it and again in it.
        assert_eq!(admit_at(&mut sequence, &[20, 21], now), None);
        assert_eq!(
            admit_at(&mut sequence, &[10, 11, 20, 21], now),
            Some((vec![10, 11, 20, 21], 0))
        );
        assert_eq!(
            admit_at(&mut sequence, &[20, 21, 22], now),
            Some((vec![22], 0))
        );
        assert_eq!(sequence.counters().gaps, 0);
    }

    #[test]
    fn a_replay_that_does_not_come_in_time_shows_as_a_gap() {
        let now = Instant::now();
        let mut sequence = Sequence::starting_at(Some(0));
        sequence.await_replay(10, now + Duration::from_secs(6));
        let late = now + Duration::from_secs(7);
        assert_eq!(
            admit_at(&mut sequence, &[20, 21], late),
            Some((vec![20, 21], 10))
        );
        let mut sequence = Sequence::starting_at(Some(0));
        sequence.await_replay(10, now + Duration::from_secs(6));
        assert!(sequence.awaiting_replay(now));
        assert!(!sequence.awaiting_replay(late));
        sequence.stop_awaiting();
        assert!(!sequence.awaiting_replay(now));
        assert_eq!(admit_at(&mut sequence, &[20], now), Some((vec![20], 10)));
    }

    /// The replay that comes in time ends the wait: its first record is the one owed.
    #[test]
    fn a_replay_that_comes_ends_the_wait() {
        let now = Instant::now();
        let mut sequence = Sequence::starting_at(Some(0));
        sequence.await_replay(10, now + Duration::from_secs(6));
        assert_eq!(admit_at(&mut sequence, &[12], now), None);
        assert_eq!(
            admit_at(&mut sequence, &[10, 11, 12], now),
            Some((vec![10, 11, 12], 0))
        );
        assert!(!sequence.awaiting_replay(now));
    }

    #[test]
    fn an_end_record_carries_the_count_and_is_no_record() {
        assert_eq!(end_count(end_number(19_580)), Some(19_580));
        assert_eq!(end_count(end_number(0)), Some(0));
        assert_eq!(end_count(19_580), None);
        assert_eq!(end_count(u64::MAX >> 1), None);
    }

    #[test]
    fn a_stream_that_ends_short_of_its_count_lost_its_tail() {
        let mut sequence = Sequence::starting_at(Some(0));
        admit(&mut sequence, &[0, 1, 2]);
        sequence.end_at(5);
        sequence.close();
        let counters = sequence.counters();
        assert_eq!((counters.gaps, counters.lost), (1, 2));
        // Closed again (a reminder of the end): nothing more is lost.
        sequence.close();
        assert_eq!(sequence.counters().lost, 2);
    }

    #[test]
    fn a_stream_received_whole_loses_nothing_at_its_end() {
        let mut sequence = Sequence::starting_at(Some(0));
        admit(&mut sequence, &[0, 1, 2]);
        sequence.end_at(2);
        sequence.end_at(3);
        sequence.close();
        assert_eq!(sequence.counters().lost, 0);
        // A stream that ended without an end record (an older writer) is taken as it came.
        let mut sequence = Sequence::starting_at(Some(0));
        admit(&mut sequence, &[0, 1]);
        sequence.close();
        assert_eq!(sequence.counters().lost, 0);
    }

    #[test]
    fn an_empty_batch_counts_nothing() {
        let mut sequence = Sequence::starting_at(Some(0));
        assert_eq!(admit(&mut sequence, &[]), None);
        let mut tap = Sequence::starting_at(None);
        assert_eq!(admit(&mut tap, &[]), None);
        assert_eq!(tap.counters(), PortCounters::default());
    }

    #[test]
    fn the_largest_sequence_number_wraps_without_a_panic() {
        let mut tap = Sequence::starting_at(None);
        assert_eq!(admit(&mut tap, &[u64::MAX]), Some((vec![u64::MAX], 0)));
        assert_eq!(tap.next(), Some(0));
        assert_eq!(admit(&mut tap, &[0, 1]), Some((vec![0, 1], 0)));
    }

    #[test]
    fn an_unsequenced_stream_counts_every_batch() {
        let mut sequence = Sequence::starting_at(None);
        sequence.count(3);
        sequence.count(3);
        let counters = sequence.counters();
        assert_eq!((counters.records, counters.batches), (6, 2));
    }
}
