//! What `calflow list` reads: each stage's counters and the launcher's view of its stages,
//! both published with history 1 so a reader that joins late gets the latest at once.

use std::time::{Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::*;

use super::port::{Flavour, Output, PortCounters, PortError};
use super::records::{field, seq_accessors, Field, Record, Value};

/// Name of the port on which every stage publishes its [`StageStats`].
pub const STATS_PORT: &str = "_stats";
/// Pseudo-stage name under which the launcher publishes [`LauncherStatus`].
pub const LAUNCHER: &str = "_launcher";
/// Port of the launcher's status.
pub const STATUS_PORT: &str = "status";

pub(crate) fn unix_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// A stage's counters, summed over its ports, with rates over the last period.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("calflow::StageStats")]
pub struct StageStats {
    pub seq: u64,
    /// Wall-clock time, seconds since the Unix epoch.
    pub t: f64,
    pub records_in: u64,
    pub records_out: u64,
    pub gaps: u64,
    pub lost: u64,
    pub bad_input: u64,
    pub rate_in: f64,
    pub rate_out: f64,
    /// Samples corrected by extrapolation, outside the temperature range of the thermal
    /// calibration in use (`correct`), since the stage last started.
    pub extrapolated: u64,
}

impl StageStats {
    pub fn collect(inputs: &[PortCounters], outputs: &[PortCounters], bad_input: u64) -> Self {
        Self {
            records_in: inputs.iter().map(|c| c.records).sum(),
            records_out: outputs.iter().map(|c| c.records).sum(),
            gaps: inputs.iter().map(|c| c.gaps).sum(),
            lost: inputs.iter().map(|c| c.lost).sum(),
            bad_input,
            ..Self::default()
        }
    }
}

impl Record for StageStats {
    const TYPE_NAME: &'static str = "calflow::StageStats";
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t
    }
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer};
        vec![
            field("seq", Integer(self.seq)),
            field("t", Fixed(self.t, 3)),
            field("records_in", Integer(self.records_in)),
            field("records_out", Integer(self.records_out)),
            field("gaps", Integer(self.gaps)),
            field("lost", Integer(self.lost)),
            field("bad_input", Integer(self.bad_input)),
            field("rate_in", Fixed(self.rate_in, 1)),
            field("rate_out", Fixed(self.rate_out, 1)),
        ]
    }
}

/// Publishes a stage's [`StageStats`], computing the rates from the previous publication.
pub struct StatsWriter {
    output: Output<StageStats>,
    previous: Option<(Instant, StageStats)>,
}

impl StatsWriter {
    pub fn open(node: &Node<ipc::Service>, pipeline: &str, stage: &str) -> Result<Self, PortError> {
        Ok(Self {
            output: Output::open(node, pipeline, stage, STATS_PORT)?,
            previous: None,
        })
    }

    pub fn publish(&mut self, mut stats: StageStats) {
        let now = Instant::now();
        stats.t = unix_time();
        if let Some((then, before)) = &self.previous {
            let dt = now.duration_since(*then).as_secs_f64().max(1e-6);
            stats.rate_in = (stats.records_in - before.records_in) as f64 / dt;
            stats.rate_out = (stats.records_out - before.records_out) as f64 / dt;
        }
        self.previous = Some((now, stats));
        // Statistics are best effort: never let them stop a stage.
        let _ = self.output.send(&mut [stats]);
    }
}

/// Maximum stages in one pipeline (the launcher's status record is fixed-size).
pub const MAX_STAGES: usize = 32;

/// State of a stage process as the launcher sees it.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageState {
    Starting = 0,
    Running = 1,
    /// Crashed; waiting out its back-off before the next start.
    Restarting = 2,
    /// Exited cleanly (its input ended).
    Finished = 3,
    /// Crashed too often, or could not be started.
    Failed = 4,
    Stopping = 5,
}

impl StageState {
    pub fn from_u32(value: u32) -> Option<Self> {
        use StageState::*;
        [Starting, Running, Restarting, Finished, Failed, Stopping]
            .into_iter()
            .find(|s| *s as u32 == value)
    }

    pub fn label(self) -> &'static str {
        match self {
            StageState::Starting => "starting",
            StageState::Running => "running",
            StageState::Restarting => "restarting",
            StageState::Finished => "finished",
            StageState::Failed => "failed",
            StageState::Stopping => "stopping",
        }
    }
}

/// One stage in the launcher's status.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("calflow::StageStatus")]
pub struct StageStatus {
    /// Stage name, UTF-8, NUL-padded.
    pub name: [u8; 32],
    /// Stage kind, UTF-8, NUL-padded.
    pub kind: [u8; 32],
    pub pid: u32,
    /// A [`StageState`].
    pub state: u32,
    pub restarts: u32,
    /// Last exit: code, or -signal; 0 when none.
    pub last_exit: i32,
}

/// Copies `text` into a NUL-padded fixed field, cutting it if it is too long.
pub fn fixed_text<const N: usize>(text: &str) -> [u8; N] {
    let mut out = [0; N];
    let bytes = text.as_bytes();
    let n = bytes.len().min(N);
    out[..n].copy_from_slice(&bytes[..n]);
    out
}

/// A rate for the view: whole numbers, but a low-rate stage (the estimator: an equation every
/// few seconds) with its decimal, so that it does not read as idle.
pub fn rate_text(per_second: f64) -> String {
    if per_second > 0.0 && per_second < 10.0 {
        format!("{per_second:.1}")
    } else {
        format!("{per_second:.0}")
    }
}

/// Reads a NUL-padded fixed field.
pub fn text_of(field: &[u8]) -> String {
    let end = field.iter().position(|b| *b == 0).unwrap_or(field.len());
    String::from_utf8_lossy(&field[..end]).into_owned()
}

/// The launcher's view of its pipeline.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("calflow::LauncherStatus")]
pub struct LauncherStatus {
    pub seq: u64,
    pub t: f64,
    pub launcher_pid: u32,
    pub stage_count: u32,
    pub stages: [StageStatus; MAX_STAGES],
}

impl Default for LauncherStatus {
    fn default() -> Self {
        Self {
            seq: 0,
            t: 0.0,
            launcher_pid: std::process::id(),
            stage_count: 0,
            stages: [StageStatus::default(); MAX_STAGES],
        }
    }
}

impl LauncherStatus {
    pub fn stamp(&mut self) {
        self.t = unix_time();
    }

    pub fn stages(&self) -> &[StageStatus] {
        &self.stages[..(self.stage_count as usize).min(MAX_STAGES)]
    }
}

impl Record for LauncherStatus {
    const TYPE_NAME: &'static str = "calflow::LauncherStatus";
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t
    }
    /// One row per status: each stage as `name:state:pid:restarts:last_exit`.
    fn fields(&self) -> Vec<Field> {
        let stages = self.stages().iter().map(|s| {
            let state = StageState::from_u32(s.state).map_or("?", |s| s.label());
            let name = text_of(&s.name);
            format!("{name}:{state}:{}:{}:{}", s.pid, s.restarts, s.last_exit)
        });
        vec![
            field("seq", Value::Integer(self.seq)),
            field("t", Value::Fixed(self.t, 3)),
            field("stages", Value::Names(stages.collect())),
        ]
    }
}

/// Reads the latest record of a public stream, waiting up to `timeout` for its history.
pub fn latest<T: Record>(
    node: &Node<ipc::Service>,
    service: &str,
    timeout: std::time::Duration,
) -> Result<Option<T>, PortError> {
    let input = super::port::Input::<T>::open_existing(node, service, Flavour::Public)?;
    Ok(wait_for_latest(&[Some(&input)], timeout).remove(0))
}

/// The latest record of each of `services` (`None` for a stream that is gone or silent),
/// waiting up to `timeout` in all.
pub fn latest_of_each<T: Record>(
    node: &Node<ipc::Service>,
    services: &[String],
    timeout: std::time::Duration,
) -> Vec<Option<T>> {
    let inputs: Vec<_> = services
        .iter()
        .map(|s| super::port::Input::<T>::open_existing(node, s, Flavour::Public).ok())
        .collect();
    let refs: Vec<_> = inputs.iter().map(Option::as_ref).collect();
    wait_for_latest(&refs, timeout)
}

/// The latest record on each input that has one, waiting up to `timeout` for those that
/// have none yet.
pub fn wait_for_latest<T: Record>(
    inputs: &[Option<&super::port::Input<T>>],
    timeout: std::time::Duration,
) -> Vec<Option<T>> {
    let deadline = Instant::now() + timeout;
    let mut latest: Vec<Option<T>> = vec![None; inputs.len()];
    loop {
        for (input, slot) in inputs.iter().zip(latest.iter_mut()) {
            if let Some(input) = input {
                let _ = input.drain(|batch, _| *slot = batch.last().copied().or(*slot));
            }
        }
        let missing = inputs
            .iter()
            .zip(&latest)
            .find(|(input, value)| input.is_some() && value.is_none());
        let left = deadline.saturating_duration_since(Instant::now());
        match missing {
            // The history arrives with the writer's next publication; block until then.
            Some((Some(input), _)) if !left.is_zero() => {
                let _ = input.listener().timed_wait(|_| {}, left);
            }
            _ => return latest,
        }
    }
}

/// Whether a public stream exists and a live process writes it.
pub fn has_writer<T: Record>(node: &Node<ipc::Service>, service: &str) -> bool {
    let Ok(name) = ServiceName::new(service) else {
        return false;
    };
    node.service_builder(&name)
        .publish_subscribe::<[T]>()
        .open()
        .map(|s| s.dynamic_config().number_of_publishers() > 0)
        .unwrap_or(false)
}
