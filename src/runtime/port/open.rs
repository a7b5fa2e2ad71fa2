//! Opening calflow's services with identical settings in every process, and recovering a
//! service that a killed process left half-made.

use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::names::service_name;
use super::{event, PortError, Qos};
use crate::runtime::records::Record;

pub(super) fn open_error(service: &str) -> impl Fn(&dyn core::fmt::Debug) -> PortError + '_ {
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
pub(super) enum Presence {
    /// Writers, and pipeline readers that start before their writer.
    OpenOrCreate,
    /// Taps: a stream that does not exist is an error, not a new empty service.
    MustExist,
}

/// Opens or creates a service through `open_or_create`, and once more after removing it if
/// a process was killed while creating it. Such a service can be neither opened nor created
/// again, by anyone, until it is removed, so a restarted stage would fail for ever; and
/// iceoryx2 says so only after its creation timeout, so no live process is still making it.
pub(super) fn open_or_recreate<F, E: core::fmt::Debug>(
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

pub(super) fn pubsub_hangs(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeOpenOrCreateError as E;
    matches!(
        e,
        E::PublishSubscribeOpenError(PublishSubscribeOpenError::HangsInCreation)
            | E::PublishSubscribeCreateError(PublishSubscribeCreateError::HangsInCreation)
    )
}

/// Opens (or creates) the data service of a stream with calflow's settings.
pub(super) fn data_service<T: Record>(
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
                .history_size(T::DELIVERY.history)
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
pub(super) fn event_service(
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
