//! The stage process: what the launcher tells a stage, its ports, and the loop that blocks on
//! its inputs. Built-in stages and users' own executables (`kind = "command"`) use the same
//! [`StageContext`], so a custom stage is an ordinary Rust program (see
//! `examples/lowpass`).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::checkpoint::{Checkpoint, MAX_UNSAVED, RUN_DIR_ENV};
use super::port::{lossless_name, Flavour, Input, Output, PortCounters, PortError};
use super::records::{Record, Sample};
use super::status::{StageStats, StatsWriter};

/// Environment variable carrying the [`StageSpec`] as JSON.
pub const SPEC_ENV: &str = "CALFLOW_STAGE_SPEC";
/// Environment variable naming the file descriptor on which a stage says it is ready.
pub const READY_FD_ENV: &str = "CALFLOW_READY_FD";
/// Environment variable listing (comma-separated) the stages that had finished when this
/// one was started.
pub const FINISHED_ENV: &str = "CALFLOW_FINISHED";

/// How often a stage publishes its counters for `calflow list`.
pub const STATS_PERIOD: Duration = Duration::from_secs(1);

/// Everything a stage process needs to know, handed over by the launcher.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageSpec {
    pub pipeline: String,
    pub name: String,
    pub kind: String,
    /// Input port name → producer as `stage/port`.
    pub inputs: BTreeMap<String, String>,
    /// The stage's own keys from the pipeline file (after `--set`), minus kind and inputs.
    pub config: toml::Table,
}

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("{SPEC_ENV} is not set: a stage is started by `calflow run`, not by hand")]
    NoSpec,
    #[error("{SPEC_ENV} is not a valid stage description: {0}")]
    BadSpec(String),
    #[error("cannot create the iceoryx2 node of stage `{stage}`: {detail}")]
    Node { stage: String, detail: String },
    #[error("stage `{stage}`: {message}")]
    Config { stage: String, message: String },
    #[error("stage `{stage}` has no input `{port}` wired in the pipeline")]
    NoInput { stage: String, port: String },
    #[error(transparent)]
    Port(#[from] PortError),
    #[error("stage `{stage}`: wait failed: {detail}")]
    Wait { stage: String, detail: String },
}

/// Why a stage's wait loop returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The handler said it is done (its inputs ended).
    Finished,
    /// SIGINT or SIGTERM: flush and exit.
    Terminated,
}

/// What woke the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Input `i` (index into the listeners passed to [`StageContext::wait_loop`]) has news.
    Input(usize),
    /// The periodic tick.
    Tick,
}

/// Whether to keep waiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

impl Flow {
    /// Stop once the stream a stage follows has ended.
    pub fn stop_if(ended: bool) -> Self {
        if ended {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

/// A stage's view of the pipeline: its spec, its iceoryx2 node, its ports.
pub struct StageContext {
    spec: StageSpec,
    node: Node<ipc::Service>,
    ready_fd: Option<i32>,
    stats: RefCell<StatsWriter>,
}

impl StageContext {
    /// Reads the spec the launcher put in the environment.
    pub fn from_env() -> Result<Self, StageError> {
        let json = std::env::var(SPEC_ENV).map_err(|_| StageError::NoSpec)?;
        let spec: StageSpec =
            serde_json::from_str(&json).map_err(|e| StageError::BadSpec(e.to_string()))?;
        let ready_fd = std::env::var(READY_FD_ENV)
            .ok()
            .and_then(|v| v.parse().ok());
        Self::new(spec, ready_fd)
    }

    pub fn new(spec: StageSpec, ready_fd: Option<i32>) -> Result<Self, StageError> {
        let node_error = |detail: String| StageError::Node {
            stage: spec.name.clone(),
            detail,
        };
        let node_name = NodeName::new(&format!("calflow/{}/{}", spec.pipeline, spec.name))
            .map_err(|e| node_error(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| node_error(format!("{e:?}")))?;
        let stats = StatsWriter::open(&node, &spec.pipeline, &spec.name)?;
        Ok(Self {
            spec,
            node,
            ready_fd,
            stats: RefCell::new(stats),
        })
    }

    pub fn spec(&self) -> &StageSpec {
        &self.spec
    }

    pub fn name(&self) -> &str {
        &self.spec.name
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The stage's keys, deserialised into its configuration type.
    pub fn config<T: serde::de::DeserializeOwned>(&self) -> Result<T, StageError> {
        self.spec
            .config
            .clone()
            .try_into()
            .map_err(|e: toml::de::Error| StageError::Config {
                stage: self.spec.name.clone(),
                message: e.message().to_string(),
            })
    }

    /// Whether input `port` is wired in the pipeline.
    pub fn has_input(&self, port: &str) -> bool {
        self.spec.inputs.contains_key(port)
    }

    /// Subscribes to the producer wired to input `port`, on its lossless edge.
    pub fn input<T: Record>(&self, port: &str) -> Result<Input<T>, StageError> {
        let producer = self
            .spec
            .inputs
            .get(port)
            .ok_or_else(|| StageError::NoInput {
                stage: self.spec.name.clone(),
                port: port.into(),
            })?;
        let (stage, out_port) = producer.split_once('/').unwrap_or((producer, "samples"));
        let service = lossless_name(&self.spec.pipeline, stage, out_port);
        let input = Input::open(&self.node, &service, Flavour::Lossless)?;
        let finished = std::env::var(FINISHED_ENV).unwrap_or_default();
        if finished.split(',').any(|name| name == stage) {
            tracing::warn!(
                producer = stage,
                "restarted after its producer finished: what it sent meanwhile is lost"
            );
            input.writer_finished();
        }
        Ok(input)
    }

    /// This stage's checkpoint in the run directory (see [`Checkpoint`]).
    pub fn checkpoint<S: Serialize + serde::de::DeserializeOwned>(&self) -> Checkpoint<S> {
        let run_dir = std::env::var_os(RUN_DIR_ENV).map(std::path::PathBuf::from);
        Checkpoint::new(run_dir.as_deref(), &self.spec.name)
    }

    /// Creates this stage's output `port`.
    pub fn output<T: Record>(&self, port: &str) -> Result<Output<T>, StageError> {
        Ok(Output::open(
            &self.node,
            &self.spec.pipeline,
            &self.spec.name,
            port,
        )?)
    }

    /// Tells the launcher that every port exists, so the stages upstream may start sending.
    pub fn ready(&mut self) {
        if let Some(fd) = self.ready_fd.take() {
            // SAFETY: the fd was handed to us by the launcher for exactly this one write.
            unsafe {
                libc::write(fd, b"r".as_ptr().cast(), 1);
                libc::close(fd);
            }
        }
    }

    /// Publishes the stage's counters for `calflow list`.
    pub fn publish_stats(&self, inputs: &[PortCounters], outputs: &[PortCounters], bad_input: u64) {
        self.stats
            .borrow_mut()
            .publish(StageStats::collect(inputs, outputs, bad_input));
    }

    /// Sleeps for `duration` unless a termination request arrives (then returns false).
    pub fn sleep(&self, duration: Duration) -> bool {
        self.node.wait(duration).is_ok()
    }

    /// Blocks until one of `listeners` fires or `tick` passes, and calls `on_wake` for each.
    /// Nothing spins: an idle stage sleeps in the WaitSet.
    pub fn wait_loop(
        &self,
        listeners: &[&Listener<ipc::Service>],
        tick: Duration,
        mut on_wake: impl FnMut(Wake) -> anyhow::Result<Flow>,
    ) -> anyhow::Result<Ending> {
        let wait_error = |detail: String| StageError::Wait {
            stage: self.spec.name.clone(),
            detail,
        };
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| wait_error(format!("{e:?}")))?;
        let guards = listeners
            .iter()
            .map(|l| waitset.attach_notification(*l))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| wait_error(format!("{e:?}")))?;
        let tick_guard = waitset
            .attach_interval(tick)
            .map_err(|e| wait_error(format!("{e:?}")))?;
        let mut failure = None;
        let mut finished = false;
        let result = waitset
            .wait_and_process(|id| {
                let wake = if id.has_event_from(&tick_guard) {
                    Some(Wake::Tick)
                } else {
                    guards
                        .iter()
                        .position(|g| id.has_event_from(g))
                        .map(Wake::Input)
                };
                let Some(wake) = wake else {
                    return CallbackProgression::Continue;
                };
                match on_wake(wake) {
                    Ok(Flow::Continue) => CallbackProgression::Continue,
                    Ok(Flow::Stop) => {
                        finished = true;
                        CallbackProgression::Stop
                    }
                    Err(e) => {
                        failure = Some(e);
                        CallbackProgression::Stop
                    }
                }
            })
            .map_err(|e| wait_error(format!("{e:?}")))?;
        if let Some(e) = failure {
            return Err(e);
        }
        Ok(match result {
            _ if finished => Ending::Finished,
            _ => Ending::Terminated,
        })
    }
}

/// A stage that turns a stream of samples into another, one batch at a time: the small trait
/// a custom stage implements (see `examples/lowpass`).
pub trait Filter {
    /// Appends the output for `batch` to `out`. `lost` counts samples missing just before the
    /// batch (a gap upstream); a filter usually resets its state then.
    fn process(&mut self, batch: &[Sample], lost: u64, out: &mut Vec<Sample>)
        -> anyhow::Result<()>;

    /// Called once when the input has ended, to emit anything still held.
    fn finish(&mut self, _out: &mut Vec<Sample>) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Runs `filter` between the input `samples` and the output `samples` until the input ends
/// or the process is asked to stop.
pub fn run_filter(ctx: &mut StageContext, filter: &mut dyn Filter) -> anyhow::Result<()> {
    let input = ctx.input::<Sample>("samples")?;
    let mut output = ctx.output::<Sample>("samples")?;
    // A filter may emit more or fewer samples than it reads, so its output has numbering of
    // its own: a restarted filter numbers on past anything its predecessor may have sent,
    // so readers take nothing new for something they already had.
    let mut checkpoint = ctx.checkpoint::<u64>();
    let (next_seq, mut restarted) = checkpoint.load_or_start(|| 0)?;
    if restarted {
        output.resume_at(next_seq + MAX_UNSAVED);
    }
    ctx.ready();
    let mut buffer = Vec::with_capacity(super::port::Qos::MAX_BATCH);
    // Whether the input ended or the process was asked to stop, the filter then flushes.
    ctx.wait_loop(&[input.listener()], STATS_PERIOD, |wake| {
        let mut send_error = None;
        input.drain(|batch, lost| {
            buffer.clear();
            if let Err(e) = filter.process(batch, lost, &mut buffer) {
                send_error = Some(e);
                return;
            }
            if lost > 0 || restarted {
                if let Some(first) = buffer.first_mut() {
                    first.flags |= super::records::flags::GAP;
                    restarted = false;
                }
            }
            if let Err(e) = output.send(&mut buffer) {
                send_error = Some(e.into());
            }
            if let Err(e) = checkpoint.save_if_due(buffer.len(), &output.next_seq()) {
                send_error = Some(e.into());
            }
        })?;
        if let Some(e) = send_error {
            return Err(e);
        }
        if wake == Wake::Tick {
            ctx.publish_stats(&[input.counters()], &[output.counters()], 0);
        }
        Ok(Flow::stop_if(input.ended()))
    })?;
    buffer.clear();
    filter.finish(&mut buffer)?;
    output.send(&mut buffer)?;
    ctx.publish_stats(&[input.counters()], &[output.counters()], 0);
    output.finish(ctx.node());
    Ok(())
}
