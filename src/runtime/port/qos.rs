//! Sizes and timings of calflow's services, one place for all of them so that every process
//! opens a service with identical settings. What depends on the record type (history,
//! replay, the public copy) is declared with the type: [`crate::runtime::records::Delivery`].

use std::time::Duration;

/// Quality-of-service settings of calflow's services. Sizes are set on purpose rather than
/// left at iceoryx2's defaults (buffer 2, 2 publishers, 8 subscribers, 20 nodes).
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
}

/// How long a lossless writer resends a batch that did not reach every reader.
pub(super) const UNDELIVERED_TIMEOUT: Duration = Duration::from_secs(5);
/// Pause between those resends.
pub(super) const UNDELIVERED_RETRY: Duration = Duration::from_millis(1);

/// How long a finished writer that keeps a replay stays after its last reader went: a reader
/// that crashed is removed by its successor's node a moment before the successor subscribes
/// and asks for its replay.
pub(super) const LINGER_GRACE: Duration = Duration::from_millis(250);
/// How often a writer looks for replay requests and for readers that can resume.
pub(super) const REPLAY_LOOK: Duration = Duration::from_millis(10);
/// How long a resumed reader waits for its replay before it takes the stream as it comes.
/// The writer may be retrying a batch to the dead reader for up to [`UNDELIVERED_TIMEOUT`].
pub(super) const REPLAY_WAIT: Duration = Duration::from_secs(6);
