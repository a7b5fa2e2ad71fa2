//! A stage run in-process for tests: records in, records out, no launcher and no processes
//! (dora's `init_testing` is the model). The stage runs its real body, driver included, on a
//! thread; the harness writes its inputs and reads its outputs over iceoryx2 under a
//! pipeline name of its own. Outputs are read in [`Harness::finish`], so what a test sends
//! must fit the edges' buffers (64 batches of up to 1024 records).
//!
//! ```no_run
//! # use calflow::runtime::harness::Harness;
//! # use calflow::runtime::records::{Sample, SegmentRecord};
//! let mut stage = Harness::new("segment", "")
//!     .output::<Sample>("samples")
//!     .output::<SegmentRecord>("segments")
//!     .start()
//!     .unwrap();
//! stage.send("samples", &[Sample::new(0.0, [0.0, 0.0, 9.81])]).unwrap();
//! stage.end_input::<Sample>("samples").unwrap();
//! stage.finish().unwrap();
//! let segments: Vec<SegmentRecord> = stage.received("segments");
//! ```

use std::any::Any;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU32, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use super::driver::Ending;
use super::port::{lossless_name, Flavour, Input, Output};
use super::records::Record;
use super::stage::{StageContext, StageSpec};

/// How long [`Harness::finish`] waits for the stage to end its streams.
const FINISH_TIMEOUT: Duration = Duration::from_secs(20);

/// The name of the harness's own stage, which writes the stage's inputs.
const FEEDER: &str = "feeder";

/// A stage being set up: its kind, keys and the outputs to read.
pub struct HarnessBuilder {
    spec: StageSpec,
    readers: Vec<(String, Box<dyn Pending>)>,
}

/// A stage running on a thread, fed and read by the test.
pub struct Harness {
    spec: StageSpec,
    node: Node<ipc::Service>,
    /// The harness's writers into the stage's inputs, each an `Output<T>`.
    writers: BTreeMap<String, Box<dyn Any>>,
    readers: Vec<(String, Box<dyn Reader>)>,
    thread: Option<JoinHandle<anyhow::Result<Ending>>>,
}

/// An output being read, whatever its records.
trait Reader {
    /// Takes what has arrived; whether the stream has ended.
    fn poll(&mut self) -> anyhow::Result<bool>;
    fn records(&self) -> &dyn Any;
    /// Lets go of the stream (the stage lingers until its readers have), keeping what came.
    fn close(&mut self);
}

struct Typed<T: Record> {
    input: Option<Input<T>>,
    records: Vec<T>,
}

impl<T: Record> Reader for Typed<T> {
    fn poll(&mut self) -> anyhow::Result<bool> {
        let Some(input) = &self.input else {
            return Ok(true);
        };
        let records = &mut self.records;
        input.drain(|batch, _| records.extend_from_slice(batch))?;
        Ok(input.ended())
    }

    fn close(&mut self) {
        self.input = None;
    }

    fn records(&self) -> &dyn Any {
        &self.records
    }
}

impl Harness {
    /// A stage of `kind` with the keys `keys` (TOML, defaults filled in as the pipeline
    /// loader does), every input wired to the harness.
    pub fn new(kind: &str, keys: &str) -> HarnessBuilder {
        static RUN: AtomicU32 = AtomicU32::new(0);
        let pipeline = format!(
            "harness_{}_{}",
            std::process::id(),
            RUN.fetch_add(1, Ordering::Relaxed)
        );
        let spec = crate::stages::kind(kind).expect("a stage kind");
        let mut config: toml::Table = toml::from_str(keys).expect("keys in TOML");
        for key in spec.keys {
            if let (false, Some(value)) = (config.contains_key(key.name), key.default.value()) {
                config.insert(key.name.to_string(), value);
            }
        }
        let inputs = spec
            .inputs
            .iter()
            .map(|p| {
                (
                    p.name.to_string(),
                    format!("{FEEDER}_{}/{}", p.name, p.name),
                )
            })
            .collect();
        HarnessBuilder {
            spec: StageSpec {
                pipeline,
                name: kind.to_string(),
                kind: kind.to_string(),
                inputs,
                config,
                upstream: BTreeMap::new(),
                readers: Vec::new(),
                latency_ms: spec.latency_ms,
            },
            readers: Vec::new(),
        }
    }
}

impl HarnessBuilder {
    /// Reads the stage's output `port` of records `T`.
    pub fn output<T: Record>(mut self, port: &str) -> Self {
        self.readers.push((
            port.to_string(),
            Box::new(PendingReader::<T>(std::marker::PhantomData)),
        ));
        self
    }

    /// Subscribes to the outputs, starts the stage and waits until it is ready.
    pub fn start(self) -> anyhow::Result<Harness> {
        let node = NodeBuilder::new()
            .config(crate::runtime::domain::config())
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("harness node: {e:?}"))?;
        let mut readers = Vec::new();
        for (port, pending) in self.readers {
            let service = lossless_name(&self.spec.pipeline, &self.spec.name, &port);
            readers.push((port, pending.open(&node, &service)?));
        }
        let (read_fd, write_fd) = pipe()?;
        let spec = self.spec.clone();
        let thread = std::thread::spawn(move || {
            let mut ctx = StageContext::new(spec, Some(write_fd))?;
            let kind = crate::stages::kind(&ctx.spec().kind).expect("a stage kind");
            (kind.run.expect("a built-in kind"))(&mut ctx)
        });
        let mut byte = 0u8;
        // SAFETY: a blocking read of one byte from our end of the pipe; EOF if the stage
        // failed before it was ready.
        let ready = unsafe { libc::read(read_fd, (&mut byte as *mut u8).cast(), 1) } == 1;
        unsafe { libc::close(read_fd) };
        let mut harness = Harness {
            spec: self.spec,
            node,
            writers: BTreeMap::new(),
            readers,
            thread: Some(thread),
        };
        if !ready {
            return Err(harness
                .join()
                .err()
                .unwrap_or_else(|| anyhow::anyhow!("the stage ended before it was ready")));
        }
        Ok(harness)
    }
}

/// An output to subscribe to once the node exists.
struct PendingReader<T: Record>(std::marker::PhantomData<T>);

trait Pending {
    fn open(&self, node: &Node<ipc::Service>, service: &str) -> anyhow::Result<Box<dyn Reader>>;
}

impl<T: Record> Pending for PendingReader<T> {
    fn open(&self, node: &Node<ipc::Service>, service: &str) -> anyhow::Result<Box<dyn Reader>> {
        Ok(Box::new(Typed::<T> {
            input: Some(Input::open(node, service, Flavour::Lossless)?),
            records: Vec::new(),
        }))
    }
}

impl Harness {
    /// Sends `records` to the stage's input `port` (numbered on from the last send).
    pub fn send<T: Record>(&mut self, port: &str, records: &[T]) -> anyhow::Result<()> {
        self.feeder::<T>(port)?.send(&mut records.to_vec())?;
        Ok(())
    }

    /// Ends the stream into input `port`, whose records are `T`.
    pub fn end_input<T: Record>(&mut self, port: &str) -> anyhow::Result<()> {
        self.feeder::<T>(port)?.end();
        Ok(())
    }

    /// The harness's writer into input `port`.
    fn feeder<T: Record>(&mut self, port: &str) -> anyhow::Result<&mut Output<T>> {
        if !self.writers.contains_key(port) {
            let stage = format!("{FEEDER}_{port}");
            let output = Output::<T>::open(&self.node, &self.spec.pipeline, &stage, port)?;
            self.writers.insert(port.to_string(), Box::new(output));
        }
        self.writers
            .get_mut(port)
            .and_then(|w| w.downcast_mut::<Output<T>>())
            .ok_or_else(|| anyhow::anyhow!("input `{port}` takes other records"))
    }

    /// Waits until every output has ended and the stage has exited; returns how it ended.
    pub fn finish(&mut self) -> anyhow::Result<Ending> {
        let deadline = Instant::now() + FINISH_TIMEOUT;
        loop {
            // A stage that failed exits without ending its outputs: its error is the answer.
            // Looked at before the poll, so the poll takes everything it sent.
            let exited = self.thread.as_ref().is_some_and(|t| t.is_finished());
            let mut all_ended = true;
            for (_, reader) in &mut self.readers {
                all_ended &= reader.poll()?;
            }
            if all_ended || exited {
                break;
            }
            if Instant::now() > deadline {
                anyhow::bail!("the stage did not end its outputs within {FINISH_TIMEOUT:?}");
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        self.join()
    }

    /// What arrived on output `port`.
    pub fn received<T: Record>(&self, port: &str) -> Vec<T> {
        self.readers
            .iter()
            .find(|(p, _)| p == port)
            .and_then(|(_, r)| r.records().downcast_ref::<Vec<T>>())
            .cloned()
            .unwrap_or_else(|| panic!("no output `{port}` of these records is read"))
    }

    fn join(&mut self) -> anyhow::Result<Ending> {
        // The stage lingers until its readers let go.
        for (_, reader) in &mut self.readers {
            reader.close();
        }
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(result)) => result,
            Some(Err(_)) => anyhow::bail!("the stage panicked"),
            None => anyhow::bail!("the stage was joined already"),
        }
    }
}

fn pipe() -> anyhow::Result<(i32, i32)> {
    let mut fds = [0; 2];
    // SAFETY: fds has room for the two descriptors.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
        return Err(std::io::Error::last_os_error().into());
    }
    Ok((fds[0], fds[1]))
}
