// Parse cost per sample of the serial line and frame decoders (`cargo bench --bench parse`).
//
// Decodes a prepared stream in 4 KiB reads, as the reader thread does, and prints the best of
// several runs in nanoseconds per sample, with the link speed that cost could keep up with.

use std::hint::black_box;
use std::time::Instant;

use calflow::io::csv::Units;
use calflow::io::frame::{encode, Frame, FrameDecoder, Values};
use calflow::io::line::{LineDecoder, LineFormat, LineParser, Timestamp};

const SAMPLES: usize = 200_000;
const RUNS: usize = 5;
const READ: usize = 4096;

/// Best time per sample, in seconds, of decoding `stream` with a decoder from `make`.
fn best<D>(
    stream: &[u8],
    mut make: impl FnMut() -> D,
    push: impl Fn(&mut D, &[u8]) -> usize,
) -> f64 {
    (0..RUNS)
        .map(|_| {
            let mut decoder = make();
            let start = Instant::now();
            let good: usize = stream
                .chunks(READ)
                .map(|chunk| push(&mut decoder, chunk))
                .sum();
            assert_eq!(good, SAMPLES, "every sample decodes");
            start.elapsed().as_secs_f64() / SAMPLES as f64
        })
        .fold(f64::INFINITY, f64::min)
}

fn report(name: &str, stream: &[u8], seconds: f64) {
    let bytes_per_sample = stream.len() as f64 / SAMPLES as f64;
    // 10 bits per byte on the wire (8N1).
    let baud = bytes_per_sample * 10.0 / seconds;
    println!(
        "{name}: {:.0} ns/sample ({bytes_per_sample:.1} bytes/sample; keeps up with {:.1} Mbaud)",
        seconds * 1e9,
        baud / 1e6
    );
}

pub fn main() {
    let mut text = String::new();
    for k in 0..SAMPLES {
        let a = [k as f64 * 1e-4, -0.123456, 9.80665 - k as f64 * 1e-6];
        text += &format!("{},{:.6},{:.6},{:.6}\n", 1000 * k, a[0], a[1], a[2]);
    }
    let format = LineFormat {
        timestamp: Timestamp::Micros { wrap_bits: 32 },
        ..LineFormat::default()
    };
    let lines = best(
        text.as_bytes(),
        || LineDecoder::new(LineParser::new(format.clone(), 1000.0).expect("valid format")),
        |decoder, chunk| {
            let mut good = 0;
            decoder.push(chunk, 0.0, |r| good += usize::from(black_box(r).is_ok()));
            good
        },
    );
    report("text lines `t,ax,ay,az`", text.as_bytes(), lines);

    let mut frames = Vec::new();
    for k in 0..SAMPLES {
        let a = [k as f32 * 1e-4, -0.123456, 9.80665];
        let values = Values::Float {
            a,
            temp: Some(25.0),
        };
        encode(
            &Frame {
                micros: 500 * k as u32,
                values,
            },
            &mut frames,
        );
    }
    let binary = best(
        &frames,
        || FrameDecoder::new(Units::MetresPerSecond2),
        |decoder, chunk| {
            let mut good = 0;
            decoder.push(chunk, 0.0, |r| good += usize::from(black_box(r).is_ok()));
            good
        },
    );
    report("binary frames (f32 + temp)", &frames, binary);
}
