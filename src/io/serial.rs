//! A serial-port source: a reader thread decodes lines or frames into [`Sample`]s on a
//! bounded channel, counts bad input by kind, and reopens a vanished device with backoff.
//!
//! Pipeline keys (all but `port` and `rate` optional; see docs/serial.md):
//!
//! ```toml
//! port = "/dev/ttyACM0"
//! baud = 115200
//! data_bits = 8             # 5 6 7 8
//! parity = "none"           # none even odd
//! stop_bits = 1             # 1 2
//! flow_control = "none"     # none software hardware
//! rate = 100.0              # samples per second the device sends
//! format = "text"           # text binary
//! columns = ["t", "ax", "ay", "az", "temp"]   # text: t ax ay az temp _ (default: header)
//! timestamp = "micros"      # text: none seconds micros millis
//! wrap_bits = 32            # micros/millis counters
//! units = "counts"          # m/s^2 g counts
//! scale = [16384.0, 16384.0, 16384.0]          # counts per m/s^2 (with units = "counts")
//! offset = [0.0, 0.0, 0.0]
//! reopen_initial = 0.1      # seconds before the first reopen attempt, doubling up to
//! reopen_max = 5.0
//! queue = 8192              # samples buffered for a slow consumer
//! ```

use std::io::{ErrorKind, Read};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, SendTimeoutError, Sender};
use serde::Deserialize;
use serialport::{DataBits, FlowControl, Parity, StopBits, TTYPort};

use crate::io::csv::Units;
use crate::io::frame::FrameDecoder;
use crate::io::line::{
    check_rate, check_units, BadInput, Column, FormatError, LineDecoder, LineFormat, LineParser,
    Timestamp,
};
use crate::runtime::records::Sample;
use crate::stages::{KeyDefault, ValueType};

/// What the device sends.
#[derive(Debug, Clone, PartialEq)]
pub enum Format {
    Text(LineFormat),
    Binary { units: Units },
}

/// A serial source, as the pipeline file configures it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "RawConfig")]
pub struct SerialConfig {
    pub port: String,
    pub baud: u32,
    pub data_bits: DataBits,
    pub parity: Parity,
    pub stop_bits: StopBits,
    pub flow_control: FlowControl,
    /// Samples per second the device sends.
    pub rate: f64,
    pub format: Format,
    pub reopen_initial: Duration,
    pub reopen_max: Duration,
    /// Capacity of the sample channel.
    pub queue: usize,
}

impl SerialConfig {
    /// A text source at 115200 baud, 8N1, with header detection and no timestamps.
    pub fn new(port: impl Into<String>, rate: f64) -> Self {
        Self {
            port: port.into(),
            baud: 115_200,
            data_bits: DataBits::Eight,
            parity: Parity::None,
            stop_bits: StopBits::One,
            flow_control: FlowControl::None,
            rate,
            format: Format::Text(LineFormat::default()),
            reopen_initial: Duration::from_millis(100),
            reopen_max: Duration::from_secs(5),
            queue: 8192,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(rename_all = "lowercase")]
enum RawFormat {
    Text,
    Binary,
}

#[derive(Debug, Deserialize)]
#[serde(rename_all = "lowercase")]
enum RawTimestamp {
    None,
    Seconds,
    Micros,
    Millis,
}

#[derive(Debug, Clone, Copy, Deserialize)]
enum RawUnits {
    #[serde(rename = "m/s^2")]
    MetresPerSecond2,
    #[serde(rename = "g")]
    G,
    #[serde(rename = "counts")]
    Counts,
}

#[derive(Debug, Deserialize)]
#[serde(rename_all = "lowercase")]
enum RawParity {
    None,
    Even,
    Odd,
}

#[derive(Debug, Deserialize)]
#[serde(rename_all = "lowercase")]
enum RawFlowControl {
    None,
    Software,
    Hardware,
}

crate::stages::stage_keys! {
    /// The pipeline keys as written; [`SerialConfig`] is this, checked. Its `SPECS` are all
    /// the `serial` stage's keys but `batch`.
    pub(crate) struct RawConfig {
        port: String = KeyDefault::Required(ValueType::String),
            "the device, e.g. /dev/ttyACM0";
        rate: f64 = KeyDefault::Required(ValueType::Float),
            "samples per second the device sends";
        baud: Option<u32> = KeyDefault::Optional(ValueType::Integer),
            "baud rate (115200)";
        data_bits: Option<u8> = KeyDefault::Optional(ValueType::Integer),
            "5, 6, 7 or 8 (8)";
        parity: Option<RawParity> = KeyDefault::Optional(ValueType::String),
            "none, even or odd (none)";
        stop_bits: Option<u8> = KeyDefault::Optional(ValueType::Integer),
            "1 or 2 (1)";
        flow_control: Option<RawFlowControl> = KeyDefault::Optional(ValueType::String),
            "none, software or hardware (none)";
        format: Option<RawFormat> = KeyDefault::Optional(ValueType::String),
            "text or binary (text)";
        columns: Option<Vec<Column>> = KeyDefault::Optional(ValueType::Array),
            "text: which column is which: t ax ay az temp _ (from the header, else ax ay az)";
        timestamp: Option<RawTimestamp> = KeyDefault::Optional(ValueType::String),
            "text: none, seconds, micros or millis (none: receive time smoothed by rate)";
        wrap_bits: Option<u32> = KeyDefault::Optional(ValueType::Integer),
            "micros/millis: the counter's width (32)";
        units: Option<RawUnits> = KeyDefault::Optional(ValueType::String),
            "m/s^2, g or counts (m/s^2)";
        scale: Option<[f64; 3]> = KeyDefault::Optional(ValueType::Array),
            "counts: counts per m/s^2, per axis";
        offset: Option<[f64; 3]> = KeyDefault::Optional(ValueType::Array),
            "counts: the zero, per axis ([0, 0, 0])";
        reopen_initial: Option<f64> = KeyDefault::Optional(ValueType::Float),
            "seconds before the first reopen of a vanished device (0.1), doubling";
        reopen_max: Option<f64> = KeyDefault::Optional(ValueType::Float),
            "longest wait between reopens, seconds (5)";
        queue: Option<usize> = KeyDefault::Optional(ValueType::Integer),
            "samples buffered between the reader thread and the stage (8192)";
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("`data_bits` must be 5, 6, 7 or 8, not {0}")]
    DataBits(u8),
    #[error("`stop_bits` must be 1 or 2, not {0}")]
    StopBits(u8),
    #[error("`baud` must be positive")]
    Baud,
    #[error("`{0}` applies only to format = \"text\"")]
    TextOnly(&'static str),
    #[error("`scale` is required with units = \"counts\"")]
    MissingScale,
    #[error("`{0}` applies only to units = \"counts\"")]
    CountsOnly(&'static str),
    #[error("`wrap_bits` applies only to timestamp = \"micros\" or \"millis\"")]
    WrapBitsUnused,
    #[error("`reopen_initial` and `reopen_max` must be positive seconds, initial <= max")]
    Reopen,
    #[error("`queue` must be at least 1")]
    Queue,
}

impl TryFrom<RawConfig> for SerialConfig {
    type Error = ConfigError;

    fn try_from(raw: RawConfig) -> Result<Self, ConfigError> {
        let data_bits = match raw.data_bits.unwrap_or(8) {
            5 => DataBits::Five,
            6 => DataBits::Six,
            7 => DataBits::Seven,
            8 => DataBits::Eight,
            other => return Err(ConfigError::DataBits(other)),
        };
        let stop_bits = match raw.stop_bits.unwrap_or(1) {
            1 => StopBits::One,
            2 => StopBits::Two,
            other => return Err(ConfigError::StopBits(other)),
        };
        let baud = raw.baud.unwrap_or(115_200);
        if baud == 0 {
            return Err(ConfigError::Baud);
        }
        let units = match raw.units.unwrap_or(RawUnits::MetresPerSecond2) {
            RawUnits::MetresPerSecond2 | RawUnits::G => {
                if raw.scale.is_some() {
                    return Err(ConfigError::CountsOnly("scale"));
                }
                if raw.offset.is_some() {
                    return Err(ConfigError::CountsOnly("offset"));
                }
                if matches!(raw.units, Some(RawUnits::G)) {
                    Units::G
                } else {
                    Units::MetresPerSecond2
                }
            }
            RawUnits::Counts => Units::Counts {
                scale: raw.scale.ok_or(ConfigError::MissingScale)?,
                offset: raw.offset.unwrap_or([0.0; 3]),
            },
        };
        check_units(&units)?;
        check_rate(raw.rate)?;
        let format = match raw.format.unwrap_or(RawFormat::Text) {
            RawFormat::Binary => {
                if raw.columns.is_some() {
                    return Err(ConfigError::TextOnly("columns"));
                }
                if raw.timestamp.is_some() {
                    return Err(ConfigError::TextOnly("timestamp"));
                }
                if raw.wrap_bits.is_some() {
                    return Err(ConfigError::TextOnly("wrap_bits"));
                }
                Format::Binary { units }
            }
            RawFormat::Text => {
                let wrap_bits = raw.wrap_bits.unwrap_or(32);
                let timestamp = match raw.timestamp.unwrap_or(RawTimestamp::None) {
                    RawTimestamp::Micros => Timestamp::Micros { wrap_bits },
                    RawTimestamp::Millis => Timestamp::Millis { wrap_bits },
                    _ if raw.wrap_bits.is_some() => return Err(ConfigError::WrapBitsUnused),
                    RawTimestamp::None => Timestamp::None,
                    RawTimestamp::Seconds => Timestamp::Seconds,
                };
                let format = LineFormat {
                    columns: raw.columns,
                    units,
                    timestamp,
                };
                format.check(raw.rate)?;
                Format::Text(format)
            }
        };
        let seconds = |s: f64| Duration::try_from_secs_f64(s).ok().filter(|d| !d.is_zero());
        let (Some(reopen_initial), Some(reopen_max)) = (
            seconds(raw.reopen_initial.unwrap_or(0.1)),
            seconds(raw.reopen_max.unwrap_or(5.0)),
        ) else {
            return Err(ConfigError::Reopen);
        };
        if reopen_initial > reopen_max {
            return Err(ConfigError::Reopen);
        }
        let queue = raw.queue.unwrap_or(8192);
        if queue == 0 {
            return Err(ConfigError::Queue);
        }
        Ok(Self {
            port: raw.port,
            baud,
            data_bits,
            parity: match raw.parity.unwrap_or(RawParity::None) {
                RawParity::None => Parity::None,
                RawParity::Even => Parity::Even,
                RawParity::Odd => Parity::Odd,
            },
            stop_bits,
            flow_control: match raw.flow_control.unwrap_or(RawFlowControl::None) {
                RawFlowControl::None => FlowControl::None,
                RawFlowControl::Software => FlowControl::Software,
                RawFlowControl::Hardware => FlowControl::Hardware,
            },
            rate: raw.rate,
            format,
            reopen_initial,
            reopen_max,
            queue,
        })
    }
}

/// Bad input so far, by kind.
#[derive(Debug, Default)]
pub struct BadInputCounts {
    pub field_count: AtomicU64,
    pub parse: AtomicU64,
    pub header: AtomicU64,
    pub overlong: AtomicU64,
    pub time_backwards: AtomicU64,
    pub crc: AtomicU64,
    pub frame_length: AtomicU64,
    /// Stretches of garbage between frames (not bytes).
    pub garbage: AtomicU64,
}

/// A copy of [`BadInputCounts`] at one moment.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct BadInputSnapshot {
    pub field_count: u64,
    pub parse: u64,
    pub header: u64,
    pub overlong: u64,
    pub time_backwards: u64,
    pub crc: u64,
    pub frame_length: u64,
    pub garbage: u64,
}

impl BadInputSnapshot {
    pub fn total(&self) -> u64 {
        self.field_count
            + self.parse
            + self.header
            + self.overlong
            + self.time_backwards
            + self.crc
            + self.frame_length
            + self.garbage
    }
}

impl BadInputCounts {
    pub fn record(&self, bad: &BadInput) {
        let counter = match bad {
            BadInput::FieldCount { .. } => &self.field_count,
            BadInput::Parse { .. } => &self.parse,
            BadInput::Header { .. } => &self.header,
            BadInput::Overlong => &self.overlong,
            BadInput::TimeBackwards { .. } => &self.time_backwards,
            BadInput::Crc => &self.crc,
            BadInput::FrameLength(_) => &self.frame_length,
            BadInput::Garbage { .. } => &self.garbage,
        };
        counter.fetch_add(1, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> BadInputSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        BadInputSnapshot {
            field_count: get(&self.field_count),
            parse: get(&self.parse),
            header: get(&self.header),
            overlong: get(&self.overlong),
            time_backwards: get(&self.time_backwards),
            crc: get(&self.crc),
            frame_length: get(&self.frame_length),
            garbage: get(&self.garbage),
        }
    }
}

/// Counters of a running source, readable at any time from any thread.
#[derive(Debug, Default)]
pub struct SerialStats {
    /// Samples decoded and handed to the channel.
    pub samples: AtomicU64,
    pub bad: BadInputCounts,
    /// Successful reopens after the device went away.
    pub reconnects: AtomicU64,
    pub connected: AtomicBool,
}

/// A copy of [`SerialStats`] at one moment.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StatsSnapshot {
    pub samples: u64,
    pub bad: BadInputSnapshot,
    pub reconnects: u64,
    pub connected: bool,
}

impl SerialStats {
    pub fn snapshot(&self) -> StatsSnapshot {
        StatsSnapshot {
            samples: self.samples.load(Ordering::Relaxed),
            bad: self.bad.snapshot(),
            reconnects: self.reconnects.load(Ordering::Relaxed),
            connected: self.connected.load(Ordering::Relaxed),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    /// `reason` is the whole explanation (not a `source`, which would print it twice).
    #[error("{port}: cannot open: {reason}")]
    Open { port: String, reason: String },
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("cannot start the serial reader thread: {0}")]
    Thread(std::io::Error),
}

/// How long a blocked read or send waits before checking for `stop`.
const POLL: Duration = Duration::from_millis(100);

/// A running serial source. Samples arrive on [`SerialSource::samples`]; dropping the source
/// stops it.
pub struct SerialSource {
    samples: Receiver<Sample>,
    stats: Arc<SerialStats>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SerialSource {
    /// Opens the port (failing if it cannot be opened now) and starts the reader thread.
    /// Without device timestamps, `t` counts seconds from this call.
    pub fn start(config: SerialConfig) -> Result<Self, SerialError> {
        let decoder = Decoder::new(&config)?;
        let port = open(&config).map_err(|e| SerialError::Open {
            port: config.port.clone(),
            reason: open_failure(&config.port, &e),
        })?;
        let (sender, samples) = crossbeam_channel::bounded(config.queue);
        let stats = Arc::new(SerialStats::default());
        stats.connected.store(true, Ordering::Relaxed);
        let stop = Arc::new(AtomicBool::new(false));
        let reader = Reader {
            config,
            decoder,
            sender,
            stats: Arc::clone(&stats),
            stop: Arc::clone(&stop),
            epoch: Instant::now(),
            log: BadInputLog::default(),
        };
        let thread = std::thread::Builder::new()
            .name("serial-reader".into())
            .spawn(move || reader.run(port))
            .map_err(SerialError::Thread)?;
        Ok(Self {
            samples,
            stats,
            stop,
            thread: Some(thread),
        })
    }

    /// Decoded samples, in order. Disconnected once the source has stopped.
    pub fn samples(&self) -> &Receiver<Sample> {
        &self.samples
    }

    pub fn stats(&self) -> &Arc<SerialStats> {
        &self.stats
    }

    /// Stops the reader thread and waits for it (at most about 100 ms).
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            if thread.join().is_err() {
                tracing::error!("serial reader thread panicked");
            }
        }
    }
}

impl Drop for SerialSource {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn open(config: &SerialConfig) -> serialport::Result<TTYPort> {
    serialport::new(config.port.as_str(), config.baud)
        .data_bits(config.data_bits)
        .parity(config.parity)
        .stop_bits(config.stop_bits)
        .flow_control(config.flow_control)
        .timeout(POLL)
        .open_native()
}

enum Decoder {
    Text(LineDecoder),
    Binary(FrameDecoder),
}

impl Decoder {
    fn new(config: &SerialConfig) -> Result<Self, FormatError> {
        Ok(match &config.format {
            Format::Text(format) => Decoder::Text(LineDecoder::new(LineParser::new(
                format.clone(),
                config.rate,
            )?)),
            Format::Binary { units } => {
                check_units(units)?;
                Decoder::Binary(FrameDecoder::new(*units))
            }
        })
    }

    fn push(&mut self, bytes: &[u8], received: f64, sink: impl FnMut(Result<Sample, BadInput>)) {
        match self {
            Decoder::Text(d) => d.push(bytes, received, sink),
            Decoder::Binary(d) => d.push(bytes, received, sink),
        }
    }

    fn gap(&mut self) {
        match self {
            Decoder::Text(d) => d.gap(),
            Decoder::Binary(d) => d.gap(),
        }
    }
}

/// Logs bad input at most `BURST` times per `WINDOW`, then says how many it left out.
#[derive(Debug, Default)]
struct BadInputLog {
    window_start: Option<Instant>,
    logged: u32,
    suppressed: u64,
}

const BURST: u32 = 5;
const WINDOW: Duration = Duration::from_secs(10);

impl BadInputLog {
    fn log(&mut self, port: &str, bad: &BadInput) {
        let now = Instant::now();
        let expired = self
            .window_start
            .is_none_or(|start| now.duration_since(start) >= WINDOW);
        if expired {
            if self.suppressed > 0 {
                tracing::warn!(port, "{} more bad inputs not logged", self.suppressed);
            }
            *self = Self {
                window_start: Some(now),
                ..Self::default()
            };
        }
        if self.logged < BURST {
            self.logged += 1;
            tracing::warn!(port, "dropped bad input: {bad}");
        } else {
            self.suppressed += 1;
        }
    }
}

/// The reader thread's state.
struct Reader {
    config: SerialConfig,
    decoder: Decoder,
    sender: Sender<Sample>,
    stats: Arc<SerialStats>,
    stop: Arc<AtomicBool>,
    epoch: Instant,
    log: BadInputLog,
}

impl Reader {
    fn run(mut self, mut port: TTYPort) {
        let mut buffer = vec![0u8; 16 * 1024];
        loop {
            match self.read_until_lost(&mut port, &mut buffer) {
                Lost::Stopped => return,
                Lost::Device(reason) => {
                    tracing::warn!(port = %self.config.port, "device lost ({reason}); reopening");
                }
            }
            self.stats.connected.store(false, Ordering::Relaxed);
            drop(port);
            self.decoder.gap();
            port = match self.reopen() {
                Some(port) => port,
                None => return,
            };
            self.stats.connected.store(true, Ordering::Relaxed);
            self.stats.reconnects.fetch_add(1, Ordering::Relaxed);
            tracing::info!(port = %self.config.port, "device reopened");
        }
    }

    /// Reads and decodes until the device goes away or the source stops.
    fn read_until_lost(&mut self, port: &mut TTYPort, buffer: &mut [u8]) -> Lost {
        while !self.stop.load(Ordering::Relaxed) {
            let n = match port.read(buffer) {
                Ok(0) => return Lost::Device("end of file".into()),
                Ok(n) => n,
                Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::Interrupted) => {
                    continue
                }
                Err(e) => return Lost::Device(e.to_string()),
            };
            let received = self.epoch.elapsed().as_secs_f64();
            let mut halted = false;
            let Self {
                decoder,
                sender,
                stats,
                stop,
                log,
                config,
                ..
            } = self;
            decoder.push(&buffer[..n], received, |result| match result {
                Ok(sample) if !halted => {
                    halted = !send(sender, sample, stop);
                    if !halted {
                        stats.samples.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Ok(_) => {}
                Err(bad) => {
                    stats.bad.record(&bad);
                    log.log(&config.port, &bad);
                }
            });
            if halted {
                return Lost::Stopped;
            }
        }
        Lost::Stopped
    }

    /// Reopens the port with doubling waits; `None` if the source stopped first.
    fn reopen(&mut self) -> Option<TTYPort> {
        let mut wait = self.config.reopen_initial;
        loop {
            let deadline = Instant::now() + wait;
            while Instant::now() < deadline {
                if self.stop.load(Ordering::Relaxed) {
                    return None;
                }
                std::thread::sleep(POLL.min(deadline.saturating_duration_since(Instant::now())));
            }
            match open(&self.config) {
                Ok(port) => return Some(port),
                Err(e) => tracing::debug!(port = %self.config.port, "reopen failed: {e}"),
            }
            wait = (wait * 2).min(self.config.reopen_max);
        }
    }
}

enum Lost {
    Stopped,
    Device(String),
}

/// Blocks while the channel is full (the calibration path loses no sample); `false` once the
/// source is stopping or nobody listens.
fn send(sender: &Sender<Sample>, mut sample: Sample, stop: &AtomicBool) -> bool {
    loop {
        match sender.send_timeout(sample, POLL) {
            Ok(()) => return true,
            Err(SendTimeoutError::Timeout(back)) if !stop.load(Ordering::Relaxed) => sample = back,
            Err(_) => return false,
        }
    }
}

/// Why a device cannot be opened, in words an operator can act on: for a permission denied,
/// the group that owns the device, to join.
pub fn open_failure(port: &str, e: &serialport::Error) -> String {
    let denied = matches!(
        e.kind(),
        serialport::ErrorKind::Io(ErrorKind::PermissionDenied)
    ) || e.description.contains("ermission denied");
    if denied {
        return match device_group(Path::new(port)) {
            Some(group) => format!(
                "permission denied: the device belongs to group `{group}`; join it \
                 (`sudo usermod -aG {group} $USER`, then log in again)"
            ),
            None => "permission denied".into(),
        };
    }
    e.description.clone()
}

/// The name of the group owning `path` (the device a link points to).
pub fn device_group(path: &Path) -> Option<String> {
    use std::os::unix::fs::MetadataExt;
    let gid = std::fs::metadata(path).ok()?.gid();
    // SAFETY: getgrgid returns a pointer to static storage or null; read at once.
    unsafe {
        let group = libc::getgrgid(gid);
        if group.is_null() || (*group).gr_name.is_null() {
            return Some(gid.to_string());
        }
        Some(
            std::ffi::CStr::from_ptr((*group).gr_name)
                .to_string_lossy()
                .into_owned(),
        )
    }
}

/// A source waiting for its device, polled: [`DeviceWait::poll`] starts it once the device
/// exists, and says every few seconds that it waits.
pub struct DeviceWait {
    config: SerialConfig,
    since: Instant,
    next_say: Instant,
}

impl DeviceWait {
    pub fn new(config: SerialConfig) -> Self {
        let now = Instant::now();
        Self {
            config,
            since: now,
            next_say: now,
        }
    }

    /// The source, once its device is there; any failure to open but its absence is an error.
    pub fn poll(&mut self) -> Result<Option<SerialSource>, SerialError> {
        if Path::new(&self.config.port).exists() {
            match SerialSource::start(self.config.clone()) {
                Ok(source) => {
                    tracing::info!(
                        port = %self.config.port,
                        "device present after {:.0} s",
                        self.since.elapsed().as_secs_f64()
                    );
                    return Ok(Some(source));
                }
                Err(SerialError::Open { .. }) if !Path::new(&self.config.port).exists() => {}
                Err(e) => return Err(e),
            }
        }
        if Instant::now() >= self.next_say {
            tracing::warn!(
                "waiting for {} ({:.0} s)",
                self.config.port,
                self.since.elapsed().as_secs_f64()
            );
            self.next_say += WAIT_REPORT;
        }
        Ok(None)
    }
}

/// How often a source waiting for its device says so.
const WAIT_REPORT: Duration = Duration::from_secs(5);

#[cfg(test)]
mod open_failure_tests {
    use super::*;

    #[test]
    fn a_denied_open_names_the_group_to_join_once() {
        let e = serialport::Error::new(
            serialport::ErrorKind::Io(ErrorKind::PermissionDenied),
            "Permission denied",
        );
        let group = device_group(Path::new("/dev/null")).unwrap();
        let said = open_failure("/dev/null", &e);
        assert!(said.contains(&format!("group `{group}`")), "{said}");
        assert_eq!(said.matches("ermission denied").count(), 1, "{said}");
        let e = serialport::Error::new(serialport::ErrorKind::NoDevice, "No such device");
        assert_eq!(open_failure("/dev/x", &e), "No such device");
        let full = SerialError::Open {
            port: "/dev/x".into(),
            reason: open_failure("/dev/x", &e),
        };
        assert_eq!(
            format!("{:#}", anyhow::Error::from(full)),
            "/dev/x: cannot open: No such device"
        );
    }
}
