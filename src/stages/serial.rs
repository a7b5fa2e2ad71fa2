//! `kind = "serial"`: a sensor on a serial port (text lines or binary frames). Bad input is
//! counted by kind and dropped; a vanished device is reopened and the gap flagged. The keys
//! are those of [`crate::io::serial::SerialConfig`] (see `docs/serial.md`) plus `batch`.

use std::rc::Rc;
use std::time::{Duration, Instant};

use crossbeam_channel::RecvTimeoutError;

use super::source::SourceCheckpoint;
use super::{KeyDefault, KeySpec, Keys, KindSpec, PortSpec};
use crate::io::serial::{DeviceWait, RawConfig, SerialConfig, SerialSource};
use crate::pipeline::{Access, PathKey};
use crate::runtime::checkpoint::MAX_UNSAVED;
use crate::runtime::driver::{drive, pause, stats, Ending, Stage, Step};
use crate::runtime::port::{InputEvents, Output, OutputPort};
use crate::runtime::records::{Record, Sample};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

/// The serial port's keys, then `batch`.
const KEYS: [KeySpec; RawConfig::SPECS.len() + 1] = {
    let mut keys = [KeySpec {
        name: "batch",
        default: KeyDefault::Integer(64),
        help: "most samples per published batch",
    }; RawConfig::SPECS.len() + 1];
    let mut i = 0;
    while i < RawConfig::SPECS.len() {
        keys[i] = RawConfig::SPECS[i];
        i += 1;
    }
    keys
};

pub const SPEC: KindSpec = KindSpec {
    kind: "serial",
    summary: "reads a sensor on a serial port: text lines or binary frames",
    latency_ms: 1.0,
    inputs: &[],
    outputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: false,
        help: "the device's samples, converted to m/s^2",
    }],
    keys: &KEYS,
    check: super::check::<Config>,
    paths: &[PathKey::new("port", Access::Read)],
    run: Some(run),
};

/// How long the stage blocks on the device before the driver looks for a stop request.
const POLL: Duration = Duration::from_millis(200);

/// The keys: `batch` and those of the serial port.
#[derive(serde::Deserialize)]
#[serde(try_from = "toml::Table")]
struct Config {
    batch: usize,
    serial: SerialConfig,
}

impl TryFrom<toml::Table> for Config {
    type Error = String;

    fn try_from(mut keys: toml::Table) -> Result<Self, String> {
        let batch = keys
            .remove("batch")
            .and_then(|v| v.as_integer())
            .unwrap_or(64);
        super::source::check_pacing(0.0, batch).map_err(|e| e.to_string())?;
        let serial: SerialConfig = keys
            .try_into()
            .map_err(|e: toml::de::Error| e.message().to_string())?;
        Ok(Self {
            batch: batch as usize,
            serial,
        })
    }
}

impl Keys for Config {}

struct Serial {
    /// `None` while the device is not there yet (a sensor plugged in after the start).
    source: Option<SerialSource>,
    waiting: Option<DeviceWait>,
    output: Output<Sample>,
    batch: usize,
    pending: Vec<Sample>,
    /// What the device sent while this stage was down is gone: the first batch after a
    /// restart is flagged.
    restarted: bool,
    /// The stage's latency budget, and when the last batch's first sample arrived.
    latency: Duration,
    last_batch: Option<Instant>,
    state: SourceCheckpoint,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Serial::open)
}

impl Serial {
    fn open(ctx: &StageContext, resumed: Option<SourceCheckpoint>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        // A sensor plugged in after the start is waited for (see `step`).
        let mut waiting = DeviceWait::new(config.serial);
        let source = waiting.poll()?;
        let waiting = source.is_none().then_some(waiting);
        let mut output = ctx.output::<Sample>("samples")?;
        // Number on past anything the crashed process may have sent.
        if let Some(saved) = &resumed {
            output.resume_at(saved.next_seq + MAX_UNSAVED);
        }
        Ok(Self {
            source,
            waiting,
            output,
            batch: config.batch,
            pending: Vec::with_capacity(config.batch),
            restarted: resumed.is_some(),
            latency: ctx.spec().latency(),
            last_batch: None,
            state: SourceCheckpoint { next_seq: 0 },
        })
    }
}

impl Stage for Serial {
    type State = SourceCheckpoint;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        Vec::new()
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        if self.source.is_none() {
            if let Some(waiting) = self.waiting.as_mut() {
                self.source = waiting.poll()?;
            }
            if self.source.is_none() {
                return Ok(Step::Within(POLL));
            }
            self.waiting = None;
        }
        let samples = self.source.as_ref().expect("started").samples();
        match samples.recv_timeout(POLL) {
            Ok(first) => {
                self.pending.push(first);
                // The latency budget, counted from when the last batch began: what arrives
                // until it is spent goes in the same batch (a fast sensor's samples in one
                // send, a slow one's each as it comes). Slept, not waited on the channel,
                // which would wake the stage for every sample.
                let now = Instant::now();
                if let Some(last) = self.last_batch {
                    let _ = pause((last + self.latency).saturating_duration_since(now));
                }
                self.last_batch = Some(now);
                // Whatever else has arrived goes in the same batch.
                while self.pending.len() < self.batch {
                    match samples.try_recv() {
                        Ok(s) => self.pending.push(s),
                        Err(_) => break,
                    }
                }
                Sample::flag_gap(&mut self.pending, std::mem::take(&mut self.restarted));
                self.output.send(&mut self.pending)?;
                self.pending.clear();
                Ok(Step::Within(Duration::ZERO))
            }
            Err(RecvTimeoutError::Timeout) => Ok(Step::Within(Duration::ZERO)),
            Err(RecvTimeoutError::Disconnected) => Ok(Step::Done),
        }
    }

    fn state(&mut self) -> anyhow::Result<&SourceCheckpoint> {
        self.state.next_seq = self.output.next_seq();
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        let bad = self
            .source
            .as_ref()
            .map_or(0, |s| s.stats().bad.snapshot().total());
        stats(&[], &[self.output.counters()], bad)
    }
}
