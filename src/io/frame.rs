//! The binary frame for high sample rates (specification: docs/serial.md).
//!
//! ```text
//! 0xA5 0x5A | len: u8 | payload: len bytes | crc: u16
//! ```
//!
//! All fields little-endian. The CRC is CRC-16/CCITT-FALSE (polynomial 0x1021, initial value
//! 0xFFFF, no reflection, no final XOR) over `len` and the payload. The payload starts with a
//! `u32` microsecond counter (wrapping at 2^32); its length selects one of four layouts:
//!
//! | len | after the counter                                  |
//! |-----|----------------------------------------------------|
//! | 10  | `ax ay az: i16`                                    |
//! | 12  | `ax ay az: i16`, `temp: i16` in 0.01 °C            |
//! | 16  | `ax ay az: f32`                                    |
//! | 20  | `ax ay az: f32`, `temp: f32` in °C                 |
//!
//! The axes are converted with the source's `units` (raw counts for i16 usually).

use crate::io::csv::Units;
use crate::io::line::{device_sample, BadInput, Counter, Timeline};
use crate::runtime::records::Sample;

pub const SYNC: [u8; 2] = [0xA5, 0x5A];
/// Sync, length byte and CRC around the payload.
const OVERHEAD: usize = 5;

/// The values of one frame, as the device sends them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Values {
    Int {
        a: [i16; 3],
        /// Hundredths of a degree Celsius.
        temp_centi: Option<i16>,
    },
    Float {
        a: [f32; 3],
        temp: Option<f32>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The device's microsecond counter.
    pub micros: u32,
    pub values: Values,
}

/// CRC-16/CCITT-FALSE.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &byte in bytes {
        crc ^= u16::from(byte) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// Appends the frame's bytes to `out`.
pub fn encode(frame: &Frame, out: &mut Vec<u8>) {
    let mut payload = Vec::with_capacity(20);
    payload.extend_from_slice(&frame.micros.to_le_bytes());
    match frame.values {
        Values::Int { a, temp_centi } => {
            a.iter()
                .chain(&temp_centi)
                .for_each(|v| payload.extend_from_slice(&v.to_le_bytes()));
        }
        Values::Float { a, temp } => {
            a.iter()
                .chain(&temp)
                .for_each(|v| payload.extend_from_slice(&v.to_le_bytes()));
        }
    }
    let start = out.len();
    out.extend_from_slice(&SYNC);
    out.push(payload.len() as u8);
    out.extend_from_slice(&payload);
    let crc = crc16(&out[start + SYNC.len()..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// Reads a payload whose CRC has been checked; `None` if its length is no known layout.
fn decode_payload(payload: &[u8]) -> Option<Frame> {
    let u16_at = |i: usize| [payload[i], payload[i + 1]];
    let u32_at = |i: usize| [payload[i], payload[i + 1], payload[i + 2], payload[i + 3]];
    let int = |i: usize| i16::from_le_bytes(u16_at(4 + 2 * i));
    let float = |i: usize| f32::from_le_bytes(u32_at(4 + 4 * i));
    let values = match payload.len() {
        10 => Values::Int {
            a: [int(0), int(1), int(2)],
            temp_centi: None,
        },
        12 => Values::Int {
            a: [int(0), int(1), int(2)],
            temp_centi: Some(int(3)),
        },
        16 => Values::Float {
            a: [float(0), float(1), float(2)],
            temp: None,
        },
        20 => Values::Float {
            a: [float(0), float(1), float(2)],
            temp: Some(float(3)),
        },
        _ => return None,
    };
    Some(Frame {
        micros: u32::from_le_bytes(u32_at(0)),
        values,
    })
}

fn known_length(len: u8) -> bool {
    matches!(len, 10 | 12 | 16 | 20)
}

/// Finds frames in a byte stream that may hold garbage, split anywhere.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    units: Units,
    /// Bytes not yet consumed: at most a partial frame between calls.
    buffer: Vec<u8>,
    counter: Counter,
    timeline: Timeline,
    /// Garbage bytes skipped since the last sync.
    skipped: usize,
    /// The skipped bytes are the rest of a rejected frame, already counted as such.
    after_reject: bool,
}

impl FrameDecoder {
    pub fn new(units: Units) -> Self {
        Self {
            units,
            buffer: Vec::with_capacity(4096),
            counter: Counter::new(32, 1e-6),
            timeline: Timeline::default(),
            skipped: 0,
            after_reject: false,
        }
    }

    /// Bytes received at `received` seconds; `sink` gets each sample or bad frame, in order.
    pub fn push(
        &mut self,
        bytes: &[u8],
        received: f64,
        mut sink: impl FnMut(Result<Sample, BadInput>),
    ) {
        self.buffer.extend_from_slice(bytes);
        let mut pos = 0;
        while pos < self.buffer.len() {
            let rest = &self.buffer[pos..];
            let Some(start) = rest.windows(2).position(|w| w == SYNC) else {
                // Keep a last 0xA5: it may begin a sync.
                let keep = usize::from(rest.last() == Some(&SYNC[0]));
                self.skipped += rest.len() - keep;
                pos += rest.len() - keep;
                break;
            };
            self.skipped += start;
            pos += start;
            if self.skipped > 0 && !self.after_reject {
                sink(Err(BadInput::Garbage {
                    bytes: self.skipped,
                }));
            }
            self.skipped = 0;
            self.after_reject = false;

            let rest = &self.buffer[pos..];
            let Some(&len) = rest.get(SYNC.len()) else {
                break;
            };
            if !known_length(len) {
                sink(Err(BadInput::FrameLength(len)));
                self.reject(&mut pos);
                continue;
            }
            let size = usize::from(len) + OVERHEAD;
            let Some(frame) = rest.get(..size) else {
                break;
            };
            let checked = &frame[SYNC.len()..size - 2];
            let crc = u16::from_le_bytes([frame[size - 2], frame[size - 1]]);
            match decode_payload(&checked[1..]).filter(|_| crc16(checked) == crc) {
                Some(frame) => {
                    sink(self.sample(&frame, received));
                    pos += size;
                }
                None => {
                    sink(Err(BadInput::Crc));
                    self.reject(&mut pos);
                }
            }
        }
        self.buffer.drain(..pos);
    }

    /// A false or damaged frame: look for the next sync from the byte after this one.
    fn reject(&mut self, pos: &mut usize) {
        *pos += 1;
        self.skipped = 1;
        self.after_reject = true;
    }

    fn sample(&mut self, frame: &Frame, received: f64) -> Result<Sample, BadInput> {
        let (raw, temp) = match frame.values {
            Values::Int { a, temp_centi } => (
                a.map(f64::from),
                temp_centi.map_or(f64::NAN, |c| f64::from(c) / 100.0),
            ),
            Values::Float { a, temp } => {
                // Field 1 is the counter; NaN or infinite floats are as bad as unreadable text.
                let values = a.iter().chain(&temp);
                if let Some(i) = values.clone().position(|v| !v.is_finite()) {
                    return Err(BadInput::Parse { field: i + 2 });
                }
                (a.map(f64::from), temp.map_or(f64::NAN, f64::from))
            }
        };
        let device_t = self
            .counter
            .seconds(u64::from(frame.micros))
            .expect("a u32 fits the 32-bit counter");
        let (t, gap_before) = self.timeline.place(device_t, received)?;
        Ok(device_sample(t, self.units.convert(raw), temp, gap_before))
    }

    /// Samples may be missing before the next frame: a partial frame is dropped.
    pub fn gap(&mut self) {
        self.buffer.clear();
        self.skipped = 0;
        self.after_reject = false;
        self.timeline.gap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn float_frame(micros: u32, a: [f32; 3]) -> Frame {
        Frame {
            micros,
            values: Values::Float { a, temp: None },
        }
    }

    fn bytes_of(frames: &[Frame]) -> Vec<u8> {
        let mut out = Vec::new();
        frames.iter().for_each(|f| encode(f, &mut out));
        out
    }

    fn decode_all(stream: &[u8], chunk: usize) -> Vec<Result<Sample, BadInput>> {
        let mut decoder = FrameDecoder::new(Units::MetresPerSecond2);
        let mut out = Vec::new();
        for piece in stream.chunks(chunk.max(1)) {
            decoder.push(piece, 0.0, |r| out.push(r));
        }
        out
    }

    #[test]
    fn crc_matches_the_standard_check_value() {
        // The catalogue check value of CRC-16/CCITT-FALSE over "123456789".
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn a_frame_has_the_documented_bytes() {
        let mut out = Vec::new();
        let frame = Frame {
            micros: 0x0403_0201,
            values: Values::Int {
                a: [1, -1, 0x0102],
                temp_centi: None,
            },
        };
        encode(&frame, &mut out);
        let body = [
            10, 0x01, 0x02, 0x03, 0x04, 0x01, 0x00, 0xFF, 0xFF, 0x02, 0x01,
        ];
        let crc = crc16(&body).to_le_bytes();
        let mut expected = vec![0xA5, 0x5A];
        expected.extend_from_slice(&body);
        expected.extend_from_slice(&crc);
        assert_eq!(out, expected);
    }

    #[test]
    fn all_layouts_round_trip() {
        let frames = [
            Frame {
                micros: 1_000,
                values: Values::Int {
                    a: [100, -200, 16384],
                    temp_centi: None,
                },
            },
            Frame {
                micros: 2_000,
                values: Values::Int {
                    a: [i16::MIN, i16::MAX, 0],
                    temp_centi: Some(2350),
                },
            },
            float_frame(3_000, [0.5, -9.80665, 1e-3]),
            Frame {
                micros: 4_000,
                values: Values::Float {
                    a: [1.0, 2.0, 3.0],
                    temp: Some(-12.25),
                },
            },
        ];
        let units = Units::Counts {
            scale: [100.0; 3],
            offset: [0.0; 3],
        };
        let mut decoder = FrameDecoder::new(units);
        let mut out = Vec::new();
        decoder.push(&bytes_of(&frames), 0.0, |r| {
            out.push(r.expect("a good frame"))
        });
        let times: Vec<f64> = out.iter().map(|s| s.t).collect();
        assert_eq!(times, [1e-3, 2e-3, 3e-3, 4e-3]);
        assert_eq!(out[0].a(), [1.0, -2.0, 163.84]);
        assert!(out[0].temp.is_nan());
        assert_eq!(out[1].a(), [-327.68, 327.67, 0.0]);
        assert_eq!(out[1].temp, 23.5);
        // f32 values are converted exactly, then scaled.
        assert_eq!(
            out[2].a(),
            [
                0.005,
                f64::from(-9.80665f32) / 100.0,
                f64::from(1e-3f32) / 100.0
            ]
        );
        assert_eq!(out[3].temp, -12.25);
    }

    #[test]
    fn garbage_and_damaged_frames_are_counted_once_each() {
        let good: Vec<Frame> = (0..4)
            .map(|k| float_frame(k * 1000, [k as f32; 3]))
            .collect();
        let mut damaged = bytes_of(&[float_frame(1500, [7.0; 3])]);
        damaged[6] ^= 0x40;
        let mut bad_length = bytes_of(&[float_frame(2500, [8.0; 3])]);
        bad_length[2] = 17;
        let mut stream = b"noise".to_vec();
        stream.extend(bytes_of(&good[..1]));
        stream.extend(&damaged);
        stream.extend(bytes_of(&good[1..2]));
        stream.extend([0x5A, 0xA5, 0x00, 0xA5]); // a false and a split sync among garbage
        stream.extend(bytes_of(&good[2..3]));
        stream.extend(&bad_length);
        stream.extend(bytes_of(&good[3..]));
        for chunk in [1, 3, 7, stream.len()] {
            let out = decode_all(&stream, chunk);
            let kinds: Vec<_> = out
                .iter()
                .map(|r| match r {
                    Ok(s) => Ok(s.a()[0]),
                    Err(e) => Err(e.clone()),
                })
                .collect();
            assert_eq!(
                kinds,
                vec![
                    Err(BadInput::Garbage { bytes: 5 }),
                    Ok(0.0),
                    Err(BadInput::Crc),
                    Ok(1.0),
                    Err(BadInput::Garbage { bytes: 4 }),
                    Ok(2.0),
                    Err(BadInput::FrameLength(17)),
                    Ok(3.0),
                ],
                "chunks of {chunk}"
            );
        }
    }

    #[test]
    fn non_finite_floats_are_rejected() {
        let frames = [
            float_frame(0, [0.0, f32::NAN, 0.0]),
            float_frame(1, [0.0, 0.0, f32::INFINITY]),
        ];
        let out = decode_all(&bytes_of(&frames), 64);
        assert_eq!(
            out,
            vec![
                Err(BadInput::Parse { field: 3 }),
                Err(BadInput::Parse { field: 4 })
            ]
        );
    }

    #[test]
    fn a_gap_drops_the_partial_frame() {
        let mut decoder = FrameDecoder::new(Units::MetresPerSecond2);
        let stream = bytes_of(&[float_frame(5_000_000, [1.0; 3]), float_frame(10, [2.0; 3])]);
        let mut out = Vec::new();
        decoder.push(&stream[..21 + 10], 1.0, |r| out.push(r));
        decoder.gap();
        // The device restarted its counter: time continues with the receive clock.
        decoder.push(&stream[21..], 3.0, |r| out.push(r));
        let samples: Vec<Sample> = out.into_iter().map(|r| r.expect("good")).collect();
        assert_eq!(samples.len(), 2);
        assert!(samples[1].gap());
        assert!((samples[1].t - 7.0).abs() < 1e-9, "t {}", samples[1].t);
    }

    proptest! {
        #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

        #[test]
        fn no_input_panics(bytes in prop::collection::vec(any::<u8>(), 0..512), chunk in 1usize..40) {
            let mut stream = bytes;
            // Plant syncs so that length and CRC paths are exercised too.
            for i in (0..stream.len().saturating_sub(2)).step_by(37) {
                stream[i] = SYNC[0];
                stream[i + 1] = SYNC[1];
            }
            decode_all(&stream, chunk);
        }

        /// Also: NaN and infinite f32 values are rejected, not passed on.
        #[test]
        fn every_frame_among_garbage_arrives_in_order(
            pieces in prop::collection::vec(
                (prop::collection::vec(any::<u8>().prop_filter("no sync", |b| *b != SYNC[0]), 0..20),
                 any::<[f32; 3]>(), any::<bool>()),
                1..30),
            chunk in 1usize..64,
        ) {
            let mut stream = Vec::new();
            let mut expected = Vec::new();
            for (k, (garbage, a, int)) in pieces.iter().enumerate() {
                if !garbage.is_empty() {
                    expected.push(Err(BadInput::Garbage { bytes: garbage.len() }));
                }
                stream.extend(garbage);
                let micros = k as u32 * 500;
                let values = if *int {
                    Values::Int { a: a.map(|v| v as i16), temp_centi: Some(k as i16) }
                } else {
                    Values::Float { a: *a, temp: None }
                };
                encode(&Frame { micros, values }, &mut stream);
                let raw = match values {
                    Values::Int { a, .. } => a.map(f64::from),
                    Values::Float { a, .. } => a.map(f64::from),
                };
                expected.push(match raw.iter().position(|v| !v.is_finite()) {
                    Some(i) => Err(BadInput::Parse { field: i + 2 }),
                    None => Ok(([micros as f64 * 1e-6], raw.map(|v| v.to_bits()))),
                });
            }
            let got: Vec<_> = decode_all(&stream, chunk)
                .into_iter()
                .map(|r| r.map(|s| ([s.t], s.a().map(f64::to_bits))))
                .collect();
            prop_assert_eq!(got, expected);
        }
    }
}
