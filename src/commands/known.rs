//! The record types calflow's tools know on a stream, and what they do with each: one table,
//! so that a record type is added to `tap`, `list` and the discovery in one place.

use std::io::Write;

use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::prelude::*;

use super::remote_tap::{tap_remote, Remote};
use super::tap::{tap, TapArgs};
use crate::runtime::records::{
    CalibrationRecord, MarkAck, NoiseRecord, Record, ReferenceRecord, RegressorRecord, Sample,
    SegmentRecord,
};
use crate::runtime::status::{LauncherStatus, StageStats};

/// Writers now connected to a stream (a node, the service name) and the nodes of its readers,
/// or `None` if it is gone.
type Connections = fn(&Node<ipc::Service>, &str) -> Option<(usize, Vec<UniqueNodeId>)>;

pub struct KnownRecord {
    pub type_name: &'static str,
    pub connections: Connections,
    /// Prints a stream of this type (`calflow tap`).
    pub tap: fn(&Node<ipc::Service>, &str, &TapArgs, &mut dyn Write) -> anyhow::Result<()>,
    /// Prints a stream of this type on another machine (`calflow tap --zenoh`).
    pub tap_remote: fn(Remote, &TapArgs, &mut dyn Write) -> anyhow::Result<()>,
}

const fn entry<T: Record>() -> KnownRecord {
    KnownRecord {
        type_name: T::TYPE_NAME,
        connections: connections::<T>,
        tap: tap::<T>,
        tap_remote: tap_remote::<T>,
    }
}

static KNOWN: [KnownRecord; 9] = [
    entry::<Sample>(),
    entry::<SegmentRecord>(),
    entry::<RegressorRecord>(),
    entry::<CalibrationRecord>(),
    entry::<ReferenceRecord>(),
    entry::<MarkAck>(),
    entry::<NoiseRecord>(),
    entry::<StageStats>(),
    entry::<LauncherStatus>(),
];

/// The entry for the iceoryx2 type name `type_name`, if calflow knows it.
pub fn known(type_name: &str) -> Option<&'static KnownRecord> {
    KNOWN.iter().find(|k| k.type_name == type_name)
}

fn connections<T: Record>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Option<(usize, Vec<UniqueNodeId>)> {
    let name = ServiceName::new(service).ok()?;
    let s = node
        .service_builder(&name)
        .publish_subscribe::<[T]>()
        .open()
        .ok()?;
    let d = s.dynamic_config();
    let mut readers = Vec::new();
    d.list_subscribers(|r| {
        readers.push(r.node_id);
        CallbackProgression::Continue
    });
    Some((d.number_of_publishers(), readers))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every type has one entry, found by its name.
    #[test]
    fn each_type_is_known_once() {
        for entry in &KNOWN {
            assert!(std::ptr::eq(known(entry.type_name).unwrap(), entry));
        }
        assert!(known("calflow::Nothing").is_none());
    }
}
