//! `kind = "serial"`: a sensor on a serial port (text lines or binary frames). Bad input is
//! counted by kind and dropped; a vanished device is reopened and the gap flagged. The keys
//! are those of [`crate::io::serial::SerialConfig`] (see `docs/serial.md`) plus `batch`.

use std::time::{Duration, Instant};

use crossbeam_channel::RecvTimeoutError;

use super::{KeyDefault, KeySpec, KindSpec, PortSpec, ValueType};
use crate::io::serial::{SerialConfig, SerialSource};
use crate::runtime::checkpoint::MAX_UNSAVED;
use crate::runtime::records::{flags, Record, Sample};
use crate::runtime::stage::{StageContext, STATS_PERIOD};

const fn optional(name: &'static str, value: ValueType, help: &'static str) -> KeySpec {
    KeySpec {
        name,
        default: KeyDefault::Optional(value),
        help,
    }
}

pub const SPEC: KindSpec = KindSpec {
    kind: "serial",
    summary: "reads a sensor on a serial port: text lines or binary frames",
    inputs: &[],
    outputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: false,
        help: "the device's samples, converted to m/s^2",
    }],
    keys: &[
        KeySpec {
            name: "port",
            default: KeyDefault::Required(ValueType::String),
            help: "the device, e.g. /dev/ttyACM0",
        },
        KeySpec {
            name: "rate",
            default: KeyDefault::Required(ValueType::Float),
            help: "samples per second the device sends",
        },
        optional("baud", ValueType::Integer, "baud rate (115200)"),
        optional("data_bits", ValueType::Integer, "5, 6, 7 or 8 (8)"),
        optional("parity", ValueType::String, "none, even or odd (none)"),
        optional("stop_bits", ValueType::Integer, "1 or 2 (1)"),
        optional(
            "flow_control",
            ValueType::String,
            "none, software or hardware (none)",
        ),
        optional("format", ValueType::String, "text or binary (text)"),
        optional(
            "columns",
            ValueType::Array,
            "text: which column is which: t ax ay az temp _ (from the header, else ax ay az)",
        ),
        optional(
            "timestamp",
            ValueType::String,
            "text: none, seconds, micros or millis (none: receive time smoothed by rate)",
        ),
        optional(
            "wrap_bits",
            ValueType::Integer,
            "micros/millis: the counter's width (32)",
        ),
        optional("units", ValueType::String, "m/s^2, g or counts (m/s^2)"),
        optional(
            "scale",
            ValueType::Array,
            "counts: counts per m/s^2, per axis",
        ),
        optional(
            "offset",
            ValueType::Array,
            "counts: the zero, per axis ([0, 0, 0])",
        ),
        optional(
            "reopen_initial",
            ValueType::Float,
            "seconds before the first reopen of a vanished device (0.1), doubling",
        ),
        optional(
            "reopen_max",
            ValueType::Float,
            "longest wait between reopens, seconds (5)",
        ),
        optional(
            "queue",
            ValueType::Integer,
            "samples buffered between the reader thread and the stage (8192)",
        ),
        KeySpec {
            name: "batch",
            default: KeyDefault::Integer(64),
            help: "most samples per published batch",
        },
    ],
    run: Some(run),
};

/// How long the stage blocks on the device before checking for a stop request.
const POLL: Duration = Duration::from_millis(200);

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let mut keys = ctx.spec().config.clone();
    let batch = keys
        .remove("batch")
        .and_then(|v| v.as_integer())
        .unwrap_or(64);
    let batch = super::source::check_pacing(ctx, 0.0, batch)?;
    let config: SerialConfig = keys
        .try_into()
        .map_err(|e: toml::de::Error| anyhow::anyhow!("stage `{}`: {}", ctx.name(), e.message()))?;
    let source = SerialSource::start(config)?;
    let (mut output, saved) = super::source::SourceOutput::open(ctx)?;
    // What the device sent while this stage was down is gone: number on past anything the
    // crashed process may have sent, and flag the hole.
    let mut restarted = saved.is_some();
    if let Some(saved) = saved {
        output.resume_at(saved.next_seq + MAX_UNSAVED);
    }
    ctx.ready();
    let mut pending: Vec<Sample> = Vec::with_capacity(batch);
    let mut next_stats = Instant::now() + STATS_PERIOD;
    let to_sample = |s: crate::io::line::SourceSample| {
        let mut sample = Sample::new(s.t, s.a);
        sample.temp = s.temp;
        if s.gap_before {
            sample.flags |= flags::GAP;
        }
        sample
    };
    loop {
        match source.samples().recv_timeout(POLL) {
            Ok(first) => {
                pending.push(to_sample(first));
                // Whatever else has arrived goes in the same batch.
                while pending.len() < batch {
                    match source.samples().try_recv() {
                        Ok(s) => pending.push(to_sample(s)),
                        Err(_) => break,
                    }
                }
                if std::mem::take(&mut restarted) {
                    pending[0].flags |= flags::GAP;
                }
                output.send(&mut pending)?;
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if Instant::now() >= next_stats {
            next_stats = Instant::now() + STATS_PERIOD;
            let bad = source.stats().bad.snapshot().total();
            ctx.publish_stats(&[], &[output.output().counters()], bad);
        }
        if !ctx.sleep(Duration::ZERO) {
            break;
        }
    }
    ctx.publish_stats(
        &[],
        &[output.output().counters()],
        source.stats().bad.snapshot().total(),
    );
    output.output().finish(ctx.node());
    source.stop();
    Ok(())
}
