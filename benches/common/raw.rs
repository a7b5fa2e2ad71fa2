//! A raw iceoryx2 edge with the settings of calflow's lossless edge and nothing else: the
//! baselines the benchmarks measure calflow against.

use std::time::{Duration, Instant};

use anyhow::bail;
use calflow::runtime::port::{event, Qos};
use calflow::runtime::records::Sample;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

type Loan =
    iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, [std::mem::MaybeUninit<Sample>], ()>;
type Written = iceoryx2::sample_mut::SampleMut<ipc::Service, [Sample], ()>;

/// The raw relay's services, with the settings of calflow's lossless edge.
pub struct RelayServices {
    pub data:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [Sample], ()>,
    pub events: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

pub fn relay_services(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<RelayServices> {
    let service_name = ServiceName::new(name).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let data = node
        .service_builder(&service_name)
        .publish_subscribe::<[Sample]>()
        .max_publishers(Qos::MAX_PUBLISHERS)
        .max_nodes(Qos::MAX_NODES)
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(Qos::LOSSLESS_BUFFER)
        .max_subscribers(Qos::MAX_PIPELINE_SUBSCRIBERS)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("relay data service: {e:?}"))?;
    let events = node
        .service_builder(&service_name)
        .event()
        .max_notifiers(Qos::MAX_PUBLISHERS)
        .max_listeners(Qos::MAX_TAPS)
        .max_nodes(Qos::MAX_NODES)
        .event_id_max_value(event::MAX)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("relay event service: {e:?}"))?;
    Ok(RelayServices { data, events })
}

pub fn iox(e: impl core::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("{e:?}")
}

pub fn raw_node() -> anyhow::Result<Node<ipc::Service>> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(iox)
}

/// The writing end of a raw edge: what a calflow `Writer` is on its lossless edge.
pub struct RawWriter {
    services: RelayServices,
    publisher: Publisher<ipc::Service, [Sample], ()>,
    notifier: Notifier<ipc::Service>,
}

impl RawWriter {
    pub fn open(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<Self> {
        let services = relay_services(node, name)?;
        let publisher = services
            .data
            .publisher_builder()
            .initial_max_slice_len(Qos::MAX_BATCH)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(iox)?;
        let notifier = services.events.notifier_builder().create().map_err(iox)?;
        Ok(Self {
            services,
            publisher,
            notifier,
        })
    }

    pub fn readers(&self) -> usize {
        self.services.data.dynamic_config().number_of_subscribers()
    }

    /// Waits for the reader, which subscribes before we start (lossless, no history).
    pub fn wait_for_reader(&self, node: &Node<ipc::Service>) -> anyhow::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(10);
        while self.readers() == 0 {
            if Instant::now() > deadline || node.wait(Duration::from_millis(1)).is_err() {
                bail!("no subscriber on {}", self.services.data.name());
            }
        }
        Ok(())
    }

    /// One loan, the records made by `make(i)` straight into it, send, notify: one batch.
    /// See [`RawWriter::send_written`].
    pub fn send_with(
        &self,
        len: usize,
        mut make: impl FnMut(usize) -> Sample,
    ) -> anyhow::Result<()> {
        self.send_written(len, |loan| loan.write_from_fn(&mut make))
    }

    /// One batch of `records` copied into the loan and changed there by `update`, as
    /// calflow's `Output::send_updated` does for `correct`.
    pub fn send_updated(
        &self,
        records: &[Sample],
        mut update: impl FnMut(&mut Sample),
    ) -> anyhow::Result<()> {
        self.send_written(records.len(), |loan| {
            let mut written = loan.write_from_slice(records);
            written.payload_mut().iter_mut().for_each(&mut update);
            written
        })
    }

    /// One loan of `len` records written by `write`, send, notify: one batch. Sent again
    /// while it reached fewer readers than there are, as calflow's `Writer::send_with` does:
    /// iceoryx2 skips a reader that has not yet attached to the connection when its buffer is
    /// full, and without this the chain loses batches at the start of a burst (seen here).
    /// Readers drop the copies by sequence number ([`RawReader::drain`]).
    fn send_written(
        &self,
        len: usize,
        mut write: impl FnMut(Loan) -> Written,
    ) -> anyhow::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let delivered = write(self.publisher.loan_slice_uninit(len).map_err(iox)?)
                .send()
                .map_err(iox)?;
            self.notifier
                .notify_with_custom_event_id(EventId::new(event::DATA))
                .map_err(iox)?;
            if delivered >= self.readers() {
                return Ok(());
            }
            if Instant::now() >= deadline {
                bail!(
                    "a reader of {} took nothing for 5 s",
                    self.services.data.name()
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// End of stream, then stay until the reader has taken everything and left (a reader
    /// maps our memory only when it receives, as `Output::linger` says).
    pub fn finish(&self, node: &Node<ipc::Service>) {
        let _ = self
            .notifier
            .notify_with_custom_event_id(EventId::new(event::END_OF_STREAM));
        let deadline = Instant::now() + Duration::from_secs(10);
        while self.readers() > 0 && Instant::now() < deadline {
            if node.wait(Duration::from_millis(1)).is_err() {
                break;
            }
        }
    }
}

/// The reading end of a raw edge: subscriber (buffer of the lossless edge) and listener.
pub struct RawReader {
    // Dropped before the services they belong to.
    subscriber: Subscriber<ipc::Service, [Sample], ()>,
    pub listener: Listener<ipc::Service>,
    _services: RelayServices,
    /// The sequence number owed next: records below it are copies of a batch sent again.
    next_seq: std::cell::Cell<u64>,
}

impl RawReader {
    pub fn open(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<Self> {
        let services = relay_services(node, name)?;
        let listener = services.events.listener_builder().create().map_err(iox)?;
        let subscriber = services
            .data
            .subscriber_builder()
            .buffer_size(Qos::LOSSLESS_BUFFER)
            .create()
            .map_err(iox)?;
        Ok(Self {
            subscriber,
            listener,
            _services: services,
            next_seq: std::cell::Cell::new(0),
        })
    }

    /// Takes the pending notifications, then hands every waiting batch to `batch`, without
    /// the records it had already. Returns whether the end of stream was among the
    /// notifications.
    pub fn drain(
        &self,
        mut batch: impl FnMut(&[Sample]) -> anyhow::Result<()>,
    ) -> anyhow::Result<bool> {
        let mut ended = false;
        self.listener
            .try_wait(|a| ended |= a.id.as_value() == event::END_OF_STREAM)
            .map_err(iox)?;
        while let Some(sample) = self.subscriber.receive().map_err(iox)? {
            let records = sample.payload();
            let records = &records[records.partition_point(|r| r.seq < self.next_seq.get())..];
            if let Some(last) = records.last() {
                self.next_seq.set(last.seq + 1);
                batch(records)?;
            }
        }
        Ok(ended)
    }
}
