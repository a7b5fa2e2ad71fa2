//! Typed ports over iceoryx2 publish-subscribe, each paired with an event service so that a
//! reader blocks instead of polling.
//!
//! Every output port is two services:
//!
//! - `calflow/<pipeline>/<stage>/<port>/lossless` feeds the pipeline's own stages. Safe
//!   overflow is off and the publisher retries until delivered, so the calibration path loses
//!   no sample: a full buffer holds the producer back instead of dropping data. The low-rate
//!   streams (regressors, calibrations) also keep a history, so that a reader restarted after
//!   a crash is handed what was sent while it was down (see [`Delivery::history`]).
//! - `calflow/<pipeline>/<stage>/<port>` is the public stream for taps, Python and `iox2`. Safe
//!   overflow is on: a slow or stalled reader loses its own oldest batches and never slows the
//!   pipeline. History 1, so a reader that joins late sees the latest batch at once (useful for
//!   the calibration stream, which changes rarely).
//!
//! A lossless edge also has a replay service, `.../lossless/replay`: a reader restarted after a
//! crash asks there for the records from its last checkpoint on, and the writer sends them
//! again from its replay ring (see [`Delivery::replay`], [`Input::resume`]). Readers drop what
//! they already had by sequence number, so a replay repeats nothing downstream.
//!
//! The parts: [`Qos`] sizes, service names, opening the services, the replay protocol,
//! writers ([`Output`]) and readers ([`Input`]), whose sequence tracking is plain code.
//!
//! [`Delivery::history`]: crate::runtime::records::Delivery::history
//! [`Delivery::replay`]: crate::runtime::records::Delivery::replay

mod input;
mod names;
mod open;
mod output;
mod qos;
mod replay;
mod sequence;

pub use input::{Input, InputEvents, ReceiveError};
pub use names::{lossless_name, public_name};
pub use open::Flavour;
pub use output::{Output, OutputPort, SendError};
pub use qos::Qos;
pub use replay::{batches, Recent};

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

/// Why a port could not be opened. The message names the service.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    #[error("`{0}` is not a valid iceoryx2 service name")]
    Name(String),
    #[error("cannot open stream `{service}`: {detail}")]
    Open { service: String, detail: String },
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
