//! Service names of a port's streams.

use iceoryx2::prelude::ServiceName;

use super::PortError;

/// Service name of an output port's public stream.
pub fn public_name(pipeline: &str, stage: &str, port: &str) -> String {
    format!("calflow/{pipeline}/{stage}/{port}")
}

/// Service name of an output port's lossless pipeline edge.
pub fn lossless_name(pipeline: &str, stage: &str, port: &str) -> String {
    format!("{}/lossless", public_name(pipeline, stage, port))
}

/// Service on which readers of the lossless edge `lossless` ask for a replay.
pub(super) fn replay_name(lossless: &str) -> String {
    format!("{lossless}/replay")
}

pub(super) fn service_name(name: &str) -> Result<ServiceName, PortError> {
    ServiceName::new(name).map_err(|_| PortError::Name(name.to_string()))
}
