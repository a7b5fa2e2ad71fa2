//! The stage process: what the launcher tells a stage and its ports. Built-in stages and
//! users' own executables (`kind = "command"`) use the same [`StageContext`] and the same
//! driver ([`super::driver`]), so a custom stage is an ordinary Rust program (see
//! `examples/lowpass`).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::process::ExitCode;

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::checkpoint::{Checkpoint, RUN_DIR_ENV};
use super::driver::{exit, Ending};
use super::port::{lossless_name, Flavour, Input, Output, PortError};
use super::records::Record;
use super::status::{StageStats, StatsWriter};

/// Environment variable carrying the [`StageSpec`] as JSON.
pub const SPEC_ENV: &str = "CALFLOW_STAGE_SPEC";
/// Environment variable naming the file descriptor on which a stage says it is ready.
pub const READY_FD_ENV: &str = "CALFLOW_READY_FD";
/// Environment variable listing (comma-separated) the stages that had finished when this
/// one was started.
pub const FINISHED_ENV: &str = "CALFLOW_FINISHED";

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
    /// Input port name → the keys of the stage producing it (a stage may depend on its
    /// producer's settings: `integrate` on the detector's latency).
    #[serde(default)]
    pub upstream: BTreeMap<String, toml::Table>,
    /// The stages that read this one's outputs: a finished stage stays until they have
    /// finished too, so that one restarted meanwhile still finds what it missed.
    #[serde(default)]
    pub readers: Vec<String>,
    /// How long a record may wait for company before this stage takes it (a stage with
    /// inputs), or before it is sent (a source), ms: one wake for many records. 0 is at once.
    #[serde(default)]
    pub latency_ms: f64,
}

impl StageSpec {
    /// [`StageSpec::latency_ms`] as a duration (none for a value the pipeline loader would
    /// have refused).
    pub fn latency(&self) -> std::time::Duration {
        std::time::Duration::try_from_secs_f64(self.latency_ms / 1e3).unwrap_or_default()
    }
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

/// A stage's view of the pipeline: its spec, its iceoryx2 node, its ports.
pub struct StageContext {
    spec: StageSpec,
    node: Node<ipc::Service>,
    ready_fd: Option<i32>,
    ready: bool,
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
            .config(crate::runtime::domain::config())
            .name(&node_name)
            // The driver handles SIGTERM itself (see `driver::terminated`).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| node_error(format!("{e:?}")))?;
        let stats = StatsWriter::open(&node, &spec.pipeline, &spec.name)?;
        Ok(Self {
            spec,
            node,
            ready_fd,
            ready: false,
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

    /// The stage's keys, deserialised into its configuration type and checked.
    pub fn config<K: crate::stages::Keys>(&self) -> Result<K, StageError> {
        K::parse(&self.spec.config).map_err(|e| StageError::Config {
            stage: self.spec.name.clone(),
            message: e.to_string(),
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

    /// Creates this stage's output `port`. It keeps a replay ring only if another stage of
    /// the pipeline reads this one (see [`Output::open_keeping`]).
    pub fn output<T: Record>(&self, port: &str) -> Result<Output<T>, StageError> {
        Ok(Output::open_keeping(
            &self.node,
            &self.spec.pipeline,
            &self.spec.name,
            port,
            !self.spec.readers.is_empty(),
        )?)
    }

    /// Tells the launcher that every port exists, so the stages upstream may start sending.
    pub fn ready(&mut self) {
        self.ready = true;
        if let Some(fd) = self.ready_fd.take() {
            // SAFETY: the fd was handed to us by the launcher for exactly this one write.
            unsafe {
                libc::write(fd, b"r".as_ptr().cast(), 1);
                libc::close(fd);
            }
        }
    }

    /// Whether [`StageContext::ready`] was called.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// Publishes the stage's counters for `calflow list`.
    pub fn publish_stats(&self, stats: StageStats) {
        self.stats.borrow_mut().publish(stats);
    }
}

/// The main function of a stage process, built-in or a user's: reads what the launcher
/// handed over, runs `body` (usually [`super::driver::drive`]) and exits with the code that
/// tells the launcher how it ended (see [`exit`]). Errors are logged in one line.
pub fn main(body: impl FnOnce(&mut StageContext) -> anyhow::Result<Ending>) -> ExitCode {
    ExitCode::from(exit_code(body) as u8)
}

/// What [`main`] does, returning the exit code.
pub fn exit_code(body: impl FnOnce(&mut StageContext) -> anyhow::Result<Ending>) -> i32 {
    let code = |c: i32| c;
    if let Err(e) = super::driver::handle_termination() {
        tracing::error!("cannot handle signals: {e}");
        return code(exit::FATAL);
    }
    let mut ctx = match StageContext::from_env() {
        Ok(ctx) => ctx,
        Err(e) => {
            tracing::error!("{e}");
            return code(exit::FATAL);
        }
    };
    match body(&mut ctx) {
        Ok(Ending::Finished) => code(exit::FINISHED),
        Ok(Ending::Terminated) => code(exit::TERMINATED),
        Err(e) => {
            let line = crate::io::text::error_line(&e);
            // What fails before the ports are up fails again on a restart.
            let fatal = !ctx.is_ready() || e.chain().any(|c| c.is::<super::driver::Fatal>());
            // The reason of an error that ends the run is the launcher's last line: said once.
            if !(fatal && super::checkpoint::leave_fatal_reason(ctx.name(), &line)) {
                tracing::error!("{line}");
            }
            code(if fatal { exit::FATAL } else { exit::FAILED })
        }
    }
}
