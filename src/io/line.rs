//! Text lines from a serial device: `ax ay az`, `t,ax,ay,az,temp`, ... (see docs/serial.md).
//!
//! A [`LineDecoder`] splits the byte stream into lines and hands each to a stateful
//! [`LineParser`], which detects headers, converts units, and turns device counters or receive
//! times into the stream's time. Bad input is returned as a [`BadInput`] for the caller to count;
//! nothing here panics or stops on any byte sequence.

use crate::io::csv::{fields, Units};
use crate::runtime::records::Sample;

/// A sample decoded from a device: `t` on the stream's clock (never decreasing, continuous
/// across reconnects), `a` in m/s^2, `temp` NaN when the device sends none, flagged GAP when
/// samples may be missing right before it (the device was reopened or restarted).
pub fn device_sample(t: f64, a: [f64; 3], temp: f64, gap_before: bool) -> Sample {
    let mut sample = Sample::new(t, a);
    sample.temp = temp;
    Sample::flag_gap(std::slice::from_mut(&mut sample), gap_before);
    sample
}

/// Why a line or a frame was dropped. Each variant is one kind of count.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BadInput {
    #[error("expected {expected} fields, found {found}")]
    FieldCount { expected: usize, found: usize },
    #[error("field {field} is not a valid number")]
    Parse { field: usize },
    #[error("a text line that is not a header naming ax, ay, az{}", if *.needs_t { " and t" } else { "" })]
    Header { needs_t: bool },
    #[error("line longer than {MAX_LINE} bytes")]
    Overlong,
    #[error("time goes backwards by {by} s")]
    TimeBackwards { by: f64 },
    #[error("frame CRC mismatch")]
    Crc,
    #[error("frame length {0} matches no payload layout")]
    FrameLength(u8),
    #[error("{bytes} bytes of garbage between frames")]
    Garbage { bytes: usize },
}

/// Longest accepted line, in bytes; longer ones are dropped whole.
pub const MAX_LINE: usize = 256;
/// Most columns a line format may name.
pub const MAX_COLUMNS: usize = 16;

/// What one column of a line holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Column {
    T,
    Ax,
    Ay,
    Az,
    Temp,
    /// A column to ignore.
    #[serde(rename = "_")]
    Skip,
}

/// What the device's time column holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Timestamp {
    /// No time column: receive time, smoothed by the known sample rate.
    None,
    /// Seconds, as a decimal number.
    Seconds,
    /// An integer microsecond counter that wraps at `2^wrap_bits` (Arduino `micros()`: 32).
    Micros { wrap_bits: u32 },
    /// An integer millisecond counter that wraps at `2^wrap_bits` (Arduino `millis()`: 32).
    Millis { wrap_bits: u32 },
}

/// How to read the lines of a device.
#[derive(Debug, Clone, PartialEq)]
pub struct LineFormat {
    /// What each column holds. `None`: taken from a header line when the device sends one,
    /// else `ax ay az` (no timestamp) or `t ax ay az`.
    pub columns: Option<Vec<Column>>,
    pub units: Units,
    pub timestamp: Timestamp,
}

impl Default for LineFormat {
    fn default() -> Self {
        Self {
            columns: None,
            units: Units::MetresPerSecond2,
            timestamp: Timestamp::None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FormatError {
    #[error("`columns` must name each of ax, ay, az once and t, temp at most once")]
    Columns,
    #[error("`columns` has more than {MAX_COLUMNS} entries")]
    TooManyColumns,
    #[error("`columns` has a `t` column but `timestamp` is \"none\"")]
    UnexpectedTime,
    #[error("`timestamp` needs a `t` column in `columns`")]
    MissingTime,
    #[error("`wrap_bits` must be 1..=64, not {0}")]
    WrapBits(u32),
    #[error("`scale` must be finite and non-zero and `offset` finite")]
    Scale,
    #[error("`rate` must be a positive number of samples per second, not {0}")]
    Rate(f64),
}

impl LineFormat {
    /// Checks the format for a device sampling at `rate` Hz.
    pub fn check(&self, rate: f64) -> Result<(), FormatError> {
        check_rate(rate)?;
        check_units(&self.units)?;
        if let Timestamp::Micros { wrap_bits } | Timestamp::Millis { wrap_bits } = self.timestamp {
            if !(1..=64).contains(&wrap_bits) {
                return Err(FormatError::WrapBits(wrap_bits));
            }
        }
        if let Some(columns) = &self.columns {
            let layout = Layout::new(columns).ok_or(FormatError::Columns)?;
            let timed = self.timestamp != Timestamp::None;
            match (layout.has_t, timed) {
                (true, false) => return Err(FormatError::UnexpectedTime),
                (false, true) => return Err(FormatError::MissingTime),
                _ => {}
            }
        }
        Ok(())
    }
}

pub(crate) fn check_rate(rate: f64) -> Result<(), FormatError> {
    if rate.is_finite() && rate > 0.0 {
        Ok(())
    } else {
        Err(FormatError::Rate(rate))
    }
}

pub(crate) fn check_units(units: &Units) -> Result<(), FormatError> {
    match units {
        Units::Counts { scale, offset }
            if scale.iter().any(|s| !s.is_finite() || *s == 0.0)
                || offset.iter().any(|o| !o.is_finite()) =>
        {
            Err(FormatError::Scale)
        }
        _ => Ok(()),
    }
}

/// Columns checked once: exactly one of each axis, at most one t and temp.
#[derive(Debug, Clone, PartialEq)]
struct Layout {
    columns: Vec<Column>,
    has_t: bool,
}

impl Layout {
    fn new(columns: &[Column]) -> Option<Self> {
        let count = |c: Column| columns.iter().filter(|&&x| x == c).count();
        let valid = columns.len() <= MAX_COLUMNS
            && [Column::Ax, Column::Ay, Column::Az]
                .iter()
                .all(|&c| count(c) == 1)
            && count(Column::T) <= 1
            && count(Column::Temp) <= 1;
        valid.then(|| Self {
            columns: columns.to_vec(),
            has_t: count(Column::T) == 1,
        })
    }

    fn default_for(timestamp: Timestamp) -> Self {
        let axes = [Column::Ax, Column::Ay, Column::Az];
        let columns = if timestamp == Timestamp::None {
            axes.to_vec()
        } else {
            [Column::T].into_iter().chain(axes).collect()
        };
        Self::new(&columns).expect("the default columns are valid")
    }

    /// Reads a header line's names; a `t` column counts only when the device sends time.
    fn from_header(line: &str, timed: bool) -> Option<Self> {
        let columns: Vec<Column> = fields(line)
            .map(|name| match name.to_ascii_lowercase().as_str() {
                "t" | "time" if timed => Column::T,
                "ax" => Column::Ax,
                "ay" => Column::Ay,
                "az" => Column::Az,
                "temp" => Column::Temp,
                _ => Column::Skip,
            })
            .collect();
        Self::new(&columns).filter(|layout| layout.has_t == timed)
    }
}

/// Unwraps a counter that wraps at `2^bits` into a running total of ticks. Steps of more than
/// half the range are read as going backwards.
#[derive(Debug, Clone)]
pub(crate) struct Counter {
    mask: u64,
    seconds_per_tick: f64,
    last: Option<(u64, i128)>,
}

impl Counter {
    pub(crate) fn new(bits: u32, seconds_per_tick: f64) -> Self {
        Self {
            mask: u64::MAX >> (64 - bits.clamp(1, 64)),
            seconds_per_tick,
            last: None,
        }
    }

    /// Seconds since the counter's zero, or `None` if `raw` is out of the counter's range.
    pub(crate) fn seconds(&mut self, raw: u64) -> Option<f64> {
        if raw > self.mask {
            return None;
        }
        let total = match self.last {
            None => i128::from(raw),
            Some((last_raw, total)) => {
                let step = raw.wrapping_sub(last_raw) & self.mask;
                let signed = if step > self.mask / 2 {
                    i128::from(step) - i128::from(self.mask) - 1
                } else {
                    i128::from(step)
                };
                total + signed
            }
        };
        self.last = Some((raw, total));
        Some(total as f64 * self.seconds_per_tick)
    }
}

/// A device whose clock jumps back by more than this has restarted: re-anchor, mark a gap.
const RESTART_SECONDS: f64 = 1.0;

/// Places device times on the stream's clock: drops samples that go backwards, and re-anchors
/// after a gap or a device restart so that time continues with the elapsed receive time.
#[derive(Debug, Clone, Default)]
pub(crate) struct Timeline {
    offset: f64,
    /// The last sample's stream time and receive time.
    last: Option<(f64, f64)>,
    gap_pending: bool,
}

impl Timeline {
    /// Samples may be missing before the next one.
    pub(crate) fn gap(&mut self) {
        self.gap_pending = true;
    }

    /// The stream time of a sample taken at `device_t` and received at `received`, and whether
    /// a gap comes before it.
    pub(crate) fn place(&mut self, device_t: f64, received: f64) -> Result<(f64, bool), BadInput> {
        let mut t = device_t + self.offset;
        let mut gap = false;
        if let Some((last_t, last_received)) = self.last {
            let restarted = t < last_t - RESTART_SECONDS;
            if self.gap_pending || restarted {
                let expected = last_t + (received - last_received).max(0.0);
                if t < last_t || (t - expected).abs() > RESTART_SECONDS {
                    self.offset = expected - device_t;
                    t = expected;
                }
                gap = true;
            } else if t < last_t {
                return Err(BadInput::TimeBackwards { by: last_t - t });
            }
        }
        self.gap_pending = false;
        self.last = Some((t, received));
        Ok((t, gap))
    }
}

/// Receive times are late by a varying latency; this follows them loosely at the known rate.
#[derive(Debug, Clone)]
struct ReceiveClock {
    period: f64,
    last: Option<f64>,
    resync: bool,
}

/// Each sample moves the clock this fraction of the way to its receive time (time constant:
/// 100 samples), but never by more than half a period, so the clock never runs backwards.
const CLOCK_GAIN: f64 = 0.01;

impl ReceiveClock {
    fn new(rate: f64) -> Self {
        Self {
            period: 1.0 / rate,
            last: None,
            resync: false,
        }
    }

    fn stamp(&mut self, received: f64) -> f64 {
        let half = 0.5 * self.period;
        let t = match self.last {
            None => received,
            Some(last) => {
                let predicted = last + self.period;
                let error = received - predicted;
                // Receive times this far ahead mean lost samples: jump to them.
                let lost = error > (20.0 * self.period).max(0.25);
                if self.resync || lost {
                    received.max(last + half)
                } else {
                    predicted + (CLOCK_GAIN * error).clamp(-half, half)
                }
            }
        };
        self.resync = false;
        self.last = Some(t);
        t
    }

    /// After a gap the next sample is stamped with its receive time.
    fn resync(&mut self) {
        self.resync = true;
    }
}

/// What one line turned out to be.
enum Line<'a> {
    Blank,
    Header(&'a str),
    /// This many fields, the first `MAX_COLUMNS` of them stored.
    Data(usize),
}

/// Parses lines one at a time; keeps the header, the counter and the clock between them.
#[derive(Debug, Clone)]
pub struct LineParser {
    format: LineFormat,
    layout: Layout,
    counter: Option<Counter>,
    clock: ReceiveClock,
    timeline: Timeline,
}

impl LineParser {
    /// A parser for a device sampling at `rate` Hz.
    pub fn new(format: LineFormat, rate: f64) -> Result<Self, FormatError> {
        format.check(rate)?;
        let layout = match &format.columns {
            Some(columns) => Layout::new(columns).ok_or(FormatError::Columns)?,
            None => Layout::default_for(format.timestamp),
        };
        let counter = match format.timestamp {
            Timestamp::Micros { wrap_bits } => Some(Counter::new(wrap_bits, 1e-6)),
            Timestamp::Millis { wrap_bits } => Some(Counter::new(wrap_bits, 1e-3)),
            Timestamp::None | Timestamp::Seconds => None,
        };
        Ok(Self {
            format,
            layout,
            counter,
            clock: ReceiveClock::new(rate),
            timeline: Timeline::default(),
        })
    }

    /// Samples may be missing before the next line (the device was reopened).
    pub fn gap(&mut self) {
        self.timeline.gap();
        self.clock.resync();
    }

    /// One line (without its line break) received at `received` seconds. `Ok(None)` for blank
    /// lines, `#` comments and headers.
    pub fn parse(&mut self, line: &[u8], received: f64) -> Result<Option<Sample>, BadInput> {
        // Invalid UTF-8 becomes U+FFFD, which no number or column name contains.
        let text = String::from_utf8_lossy(line);
        let mut values = [""; MAX_COLUMNS];
        match split(&text, &mut values) {
            Line::Blank => Ok(None),
            Line::Header(header) => self.header(header).map(|()| None),
            Line::Data(found) => self.data(&values, found, received).map(Some),
        }
    }

    fn header(&mut self, line: &str) -> Result<(), BadInput> {
        let timed = self.format.timestamp != Timestamp::None;
        let layout = Layout::from_header(line, timed).ok_or(BadInput::Header { needs_t: timed })?;
        // Configured columns win; the device's header is then only checked.
        if self.format.columns.is_none() {
            self.layout = layout;
        }
        Ok(())
    }

    fn data(
        &mut self,
        values: &[&str; MAX_COLUMNS],
        found: usize,
        received: f64,
    ) -> Result<Sample, BadInput> {
        let columns = &self.layout.columns;
        if found != columns.len() {
            return Err(BadInput::FieldCount {
                expected: columns.len(),
                found,
            });
        }
        let number = |i: usize| -> Result<f64, BadInput> {
            values[i]
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or(BadInput::Parse { field: i + 1 })
        };
        let mut raw = [0.0; 3];
        let mut temp = f64::NAN;
        let mut t_field = None;
        for (i, column) in columns.iter().enumerate() {
            match column {
                Column::Ax => raw[0] = number(i)?,
                Column::Ay => raw[1] = number(i)?,
                Column::Az => raw[2] = number(i)?,
                Column::Temp => temp = number(i)?,
                Column::T => t_field = Some(i),
                Column::Skip => {}
            }
        }
        let device_t = match (t_field, &mut self.counter) {
            (Some(i), Some(counter)) => values[i]
                .parse::<u64>()
                .ok()
                .and_then(|raw| counter.seconds(raw))
                .ok_or(BadInput::Parse { field: i + 1 })?,
            (Some(i), None) => number(i)?,
            (None, _) => self.clock.stamp(received),
        };
        let (t, gap_before) = self.timeline.place(device_t, received)?;
        Ok(device_sample(
            t,
            self.format.units.convert(raw),
            temp,
            gap_before,
        ))
    }
}

/// Splits a line into `values` (a count beyond their number is still reported).
fn split<'a>(text: &'a str, values: &mut [&'a str; MAX_COLUMNS]) -> Line<'a> {
    let text = text.trim();
    if text.is_empty() || text.starts_with('#') {
        return Line::Blank;
    }
    let mut found = 0;
    for field in fields(text) {
        if let Some(slot) = values.get_mut(found) {
            *slot = field;
        }
        found += 1;
    }
    if values[0].parse::<f64>().is_err() {
        return Line::Header(text);
    }
    Line::Data(found)
}

/// Splits a byte stream into lines (`\n`, optionally `\r\n`) and parses each.
#[derive(Debug, Clone)]
pub struct LineDecoder {
    parser: LineParser,
    /// The start of a line whose end has not arrived yet.
    partial: Vec<u8>,
    /// The current line outgrew `MAX_LINE`: drop it up to its end.
    overlong: bool,
}

impl LineDecoder {
    pub fn new(parser: LineParser) -> Self {
        Self {
            parser,
            partial: Vec::with_capacity(MAX_LINE),
            overlong: false,
        }
    }

    /// Bytes received at `received` seconds; `sink` gets each sample or bad line, in order.
    pub fn push(
        &mut self,
        mut bytes: &[u8],
        received: f64,
        mut sink: impl FnMut(Result<Sample, BadInput>),
    ) {
        while let Some(end) = bytes.iter().position(|&b| b == b'\n') {
            let (head, rest) = (&bytes[..end], &bytes[end + 1..]);
            bytes = rest;
            if self.overlong || self.partial.len() + head.len() > MAX_LINE {
                self.overlong = false;
                self.partial.clear();
                sink(Err(BadInput::Overlong));
                continue;
            }
            let line = if self.partial.is_empty() {
                head
            } else {
                self.partial.extend_from_slice(head);
                &self.partial
            };
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            if let Some(result) = self.parser.parse(line, received).transpose() {
                sink(result);
            }
            self.partial.clear();
        }
        if !self.overlong && self.partial.len() + bytes.len() <= MAX_LINE {
            self.partial.extend_from_slice(bytes);
        } else {
            self.overlong = true;
            self.partial.clear();
        }
    }

    /// Samples may be missing before the next line: the partial line is dropped.
    pub fn gap(&mut self) {
        self.partial.clear();
        self.overlong = false;
        self.parser.gap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::model::STANDARD_GRAVITY;
    use proptest::prelude::*;

    fn parser(format: LineFormat, rate: f64) -> LineParser {
        LineParser::new(format, rate).expect("valid format")
    }

    fn timed(timestamp: Timestamp) -> LineFormat {
        LineFormat {
            timestamp,
            ..LineFormat::default()
        }
    }

    fn sample(p: &mut LineParser, line: &str, received: f64) -> Sample {
        match p.parse(line.as_bytes(), received) {
            Ok(Some(s)) => s,
            other => panic!("`{line}` gave {other:?}"),
        }
    }

    const MICROS32: Timestamp = Timestamp::Micros { wrap_bits: 32 };

    #[test]
    fn bare_axes_need_only_a_rate() {
        let mut p = parser(LineFormat::default(), 100.0);
        for k in 0..50 {
            let s = sample(&mut p, "0.5 -1.25 9.75", k as f64 / 100.0);
            assert_eq!(s.a(), [0.5, -1.25, 9.75]);
            assert!(s.temp.is_nan());
            assert!(!s.gap());
            // Receive times exactly on the rate's grid leave nothing to smooth.
            assert!((s.t - k as f64 / 100.0).abs() < 1e-12, "t {} at {k}", s.t);
        }
    }

    #[test]
    fn receive_jitter_is_smoothed_by_the_rate() {
        let mut p = parser(LineFormat::default(), 100.0);
        // Deterministic latencies in 1..5 ms: a period of 10 ms seen with up to 4 ms jitter.
        let mut state = 12345u64;
        let mut latency = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            0.001 + 0.004 * ((state >> 11) as f64 / (1u64 << 53) as f64)
        };
        let times: Vec<f64> = (0..3000)
            .map(|k| sample(&mut p, "0 0 9.8", k as f64 * 0.01 + latency()).t)
            .collect();
        for (k, pair) in times.windows(2).enumerate().skip(500) {
            let dt = pair[1] - pair[0];
            // Each step corrects at most 1% of a <= 4 ms error: 40 µs.
            assert!((dt - 0.01).abs() < 50e-6, "dt {dt} at {k}");
            // The smoothed clock sits within the latency band of the true time.
            let lag = pair[1] - (k + 1) as f64 * 0.01;
            assert!((0.0005..0.0055).contains(&lag), "lag {lag} at {k}");
        }
    }

    #[test]
    fn header_selects_and_orders_columns() {
        let mut p = parser(timed(MICROS32), 100.0);
        assert_eq!(
            p.parse(b"az;x ay, ax temp T", 0.0),
            Err(BadInput::Header { needs_t: true })
        );
        assert_eq!(p.parse(b"az,ay,ax,temp,t", 0.0), Ok(None));
        let s = sample(&mut p, "9.5,0.25,-0.5,23.5,1000000", 0.0);
        assert_eq!(s.a(), [-0.5, 0.25, 9.5]);
        assert_eq!(s.temp, 23.5);
        assert_eq!(s.t, 1.0);
        // The default t-first layout no longer applies.
        assert_eq!(
            p.parse(b"2000000 1 2 3", 0.0),
            Err(BadInput::FieldCount {
                expected: 5,
                found: 4
            })
        );
    }

    #[test]
    fn configured_columns_ignore_the_header() {
        let format = LineFormat {
            columns: Some(vec![Column::Skip, Column::Ax, Column::Ay, Column::Az]),
            ..LineFormat::default()
        };
        let mut p = parser(format, 10.0);
        assert_eq!(p.parse(b"ax ay az", 0.0), Ok(None));
        assert_eq!(sample(&mut p, "7 1 2 3", 0.0).a(), [1.0, 2.0, 3.0]);
    }

    #[test]
    fn units_convert_g_and_counts() {
        let mut g = parser(
            LineFormat {
                units: Units::G,
                ..LineFormat::default()
            },
            10.0,
        );
        assert_eq!(
            sample(&mut g, "0 0 1", 0.0).a(),
            [0.0, 0.0, STANDARD_GRAVITY]
        );
        let counts = Units::Counts {
            scale: [1000.0, 2000.0, 4000.0],
            offset: [10.0, -20.0, 0.0],
        };
        let mut c = parser(
            LineFormat {
                units: counts,
                ..LineFormat::default()
            },
            10.0,
        );
        assert_eq!(sample(&mut c, "1010 1980 -4000", 0.0).a(), [1.0, 1.0, -1.0]);
    }

    #[test]
    fn counters_unwrap() {
        let mut p = parser(timed(MICROS32), 1000.0);
        let top = (1u64 << 32) - 1000;
        let first = sample(&mut p, &format!("{top} 0 0 0"), 0.0).t;
        let after = sample(&mut p, "500 0 0 0", 0.0).t;
        assert!(
            (after - first - 1500e-6).abs() < 1e-9,
            "step {}",
            after - first
        );

        let mut ms = parser(timed(Timestamp::Millis { wrap_bits: 16 }), 100.0);
        let first = sample(&mut ms, "65530 0 0 0", 0.0).t;
        let after = sample(&mut ms, "4 0 0 0", 0.0).t;
        assert!(
            (after - first - 0.010).abs() < 1e-9,
            "step {}",
            after - first
        );
        assert_eq!(
            ms.parse(b"65536 0 0 0", 0.0),
            Err(BadInput::Parse { field: 1 })
        );
    }

    #[test]
    fn bad_lines_are_reported_by_kind() {
        let mut p = parser(timed(Timestamp::Seconds), 100.0);
        assert_eq!(sample(&mut p, "1.0 0 0 0", 0.0).t, 1.0);
        let cases: [(&[u8], BadInput); 6] = [
            (
                b"1.1 0 0",
                BadInput::FieldCount {
                    expected: 4,
                    found: 3,
                },
            ),
            (
                b"1.1 0 0 0 0",
                BadInput::FieldCount {
                    expected: 4,
                    found: 5,
                },
            ),
            (b"1.1 0 x 0", BadInput::Parse { field: 3 }),
            (b"1.1 0 0 inf", BadInput::Parse { field: 4 }),
            (b"1.1 0 \xff 0", BadInput::Parse { field: 3 }),
            (b"MPU6050 ready", BadInput::Header { needs_t: true }),
        ];
        for (line, bad) in cases {
            assert_eq!(
                p.parse(line, 0.0),
                Err(bad),
                "{}",
                String::from_utf8_lossy(line)
            );
        }
        assert!(matches!(
            p.parse(b"0.75 0 0 0", 0.0),
            Err(BadInput::TimeBackwards { by }) if (by - 0.25).abs() < 1e-12
        ));
        assert_eq!(p.parse(b"  # comment", 0.0), Ok(None));
        assert_eq!(p.parse(b"", 0.0), Ok(None));
        // Nothing above disturbed the stream.
        assert_eq!(sample(&mut p, "1.01 0 0 0", 0.0).t, 1.01);
    }

    #[test]
    fn a_restarted_device_continues_the_time_after_a_gap() {
        let mut p = parser(timed(MICROS32), 100.0);
        let before = sample(&mut p, "50000000 0 0 0", 10.0);
        assert_eq!(before.t, 50.0);
        // The device rebooted (counter from zero) without the port closing: 2 s later.
        let restarted = sample(&mut p, "1000 0 0 0", 12.0);
        assert!(restarted.gap());
        assert!((restarted.t - 52.0).abs() < 1e-9, "t {}", restarted.t);
        let next = sample(&mut p, "11000 0 0 0", 12.01);
        assert!(!next.gap());
        assert!((next.t - 52.01).abs() < 1e-9);
        // A reopen whose device clock kept running keeps the device's time.
        p.gap();
        let reopened = sample(&mut p, "3011000 0 0 0", 15.0);
        assert!(reopened.gap());
        assert!((reopened.t - 55.01).abs() < 1e-9, "t {}", reopened.t);
    }

    #[test]
    fn the_decoder_splits_lines_across_chunks() {
        let mut d = LineDecoder::new(parser(LineFormat::default(), 100.0));
        let mut out = Vec::new();
        let long = vec![b'1'; MAX_LINE + 1];
        let mut stream = b"1 2 3\r\n4 5".to_vec();
        stream.extend_from_slice(b" 6\n");
        stream.extend_from_slice(&long);
        stream.extend_from_slice(b"\n7 8 9\n1 2");
        for chunk in stream.chunks(4) {
            d.push(chunk, 0.0, |r| out.push(r.map(|s| s.a())));
        }
        assert_eq!(
            out,
            vec![
                Ok([1.0, 2.0, 3.0]),
                Ok([4.0, 5.0, 6.0]),
                Err(BadInput::Overlong),
                Ok([7.0, 8.0, 9.0]),
            ]
        );
        // A gap drops the partial line `1 2`.
        d.gap();
        out.clear();
        d.push(b" 3\n", 1.0, |r| out.push(r.map(|s| s.a())));
        assert_eq!(
            out,
            vec![Err(BadInput::FieldCount {
                expected: 3,
                found: 1
            })]
        );
    }

    #[test]
    fn formats_are_checked() {
        let with_columns = |columns: Vec<Column>, timestamp| LineFormat {
            columns: Some(columns),
            timestamp,
            ..LineFormat::default()
        };
        use Column::*;
        let cases = [
            (
                with_columns(vec![Ax, Ay], Timestamp::None),
                FormatError::Columns,
            ),
            (
                with_columns(vec![Ax, Ay, Az, Ax], Timestamp::None),
                FormatError::Columns,
            ),
            (
                with_columns(vec![T, Ax, Ay, Az], Timestamp::None),
                FormatError::UnexpectedTime,
            ),
            (
                with_columns(vec![Ax, Ay, Az], Timestamp::Seconds),
                FormatError::MissingTime,
            ),
            (
                timed(Timestamp::Micros { wrap_bits: 65 }),
                FormatError::WrapBits(65),
            ),
        ];
        for (format, error) in cases {
            assert_eq!(LineParser::new(format, 100.0).err(), Some(error));
        }
        assert_eq!(
            LineParser::new(LineFormat::default(), 0.0).err(),
            Some(FormatError::Rate(0.0))
        );
    }

    proptest! {
        // Failures are reported, not saved into the source tree.
        #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

        #[test]
        fn no_input_panics_and_time_never_decreases(
            chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..64), 0..32),
            timed_format in any::<bool>(),
        ) {
            let format = if timed_format { timed(Timestamp::Millis { wrap_bits: 8 }) } else { LineFormat::default() };
            let mut d = LineDecoder::new(parser(format, 50.0));
            let mut last = f64::NEG_INFINITY;
            for (i, chunk) in chunks.iter().enumerate() {
                d.push(chunk, i as f64 * 0.01, |r| if let Ok(s) = r {
                    assert!(s.t >= last && s.t.is_finite() && s.a().iter().all(|v| v.is_finite()));
                    last = s.t;
                });
            }
        }

        #[test]
        fn printed_values_parse_back_exactly(
            rows in prop::collection::vec((0u32..1_000_000, any::<[f64; 3]>(), -40.0..85.0f64), 1..40),
            chunk in 1usize..50,
        ) {
            let format = LineFormat {
                columns: Some(vec![Column::T, Column::Ax, Column::Ay, Column::Az, Column::Temp]),
                timestamp: MICROS32,
                ..LineFormat::default()
            };
            let mut d = LineDecoder::new(parser(format, 100.0));
            let mut text = String::new();
            let mut expected = Vec::new();
            let mut micros = 0u64;
            for (step, a, temp) in rows.iter().filter(|(_, a, _)| a.iter().all(|v| v.is_finite())) {
                micros += u64::from(*step);
                // `{:?}` keeps extreme values short (exponent notation); both round-trip.
                text += &format!("{micros},{:?},{:?},{:?},{temp}\n", a[0], a[1], a[2]);
                expected.push((micros as f64 * 1e-6, *a, *temp));
            }
            let mut got = Vec::new();
            for piece in text.as_bytes().chunks(chunk) {
                d.push(piece, 0.0, |r| got.push(r.map(|s| (s.t, s.a(), s.temp))));
            }
            prop_assert_eq!(got, expected.into_iter().map(Ok).collect::<Vec<_>>());
        }
    }
}
