//! The overlapping Allan deviation of a stream, exact and in bounded memory.
//!
//! With `S_n = Σ_{i<n} y_i` the running sum of the samples (the phase, in units of the sample
//! period), the overlapping Allan variance at the averaging factor `m` (τ = m·τ0) over `N`
//! samples is
//!
//! ```text
//! σ²(mτ0) = Σ_{k=0}^{N-2m} (S_{k+2m} − 2·S_{k+m} + S_k)² / (2·m²·(N + 1 − 2m))
//! ```
//!
//! Each new sample adds one term per factor, built from the newest running sum and the ones
//! `m` and `2m` samples back, so a ring of the last `2·m_max + 1` sums serves every factor:
//! memory is `8·(2·m_max + 1)` bytes per axis however long the recording, and the work per
//! sample is one term per factor. The first sample is subtracted from every sample before
//! summing: the second difference does not see a constant, and the sums stay small enough
//! that rounding does not eat the difference over a day of samples.

/// Axes of a reading.
pub const AXES: usize = 3;

/// Factors per decade of τ: log-spaced, as the deviation changes slowly in log-log.
const PER_DECADE: f64 = 8.0;

/// How far a sample interval may stray from the mean interval before it counts as a gap.
const INTERVAL_TOLERANCE: f64 = 0.5;

/// The averaging factors `m` up to `max_factor`: [`PER_DECADE`] per decade, rounded to
/// integers, each once (so 1, 2, 3, 4, 6, 7, 10, 13, ...).
pub fn log_spaced_factors(max_factor: usize) -> Vec<usize> {
    let mut factors: Vec<usize> = Vec::new();
    let mut k = 0.0;
    loop {
        let m = 10f64.powf(k / PER_DECADE).round() as usize;
        if m > max_factor {
            break;
        }
        if factors.last() != Some(&m) {
            factors.push(m);
        }
        k += 1.0;
    }
    factors
}

/// The running sums of the overlapping estimator, for every factor at once.
#[derive(Debug, Clone)]
pub struct AllanAccumulator {
    factors: Vec<usize>,
    /// The last `2·m_max + 1` running sums; `ring[newest]` is `S_n`.
    ring: Vec<[f64; AXES]>,
    newest: usize,
    /// Samples taken so far (`n`; the ring holds `S_0 ..= S_n`, the latest of them).
    samples: u64,
    offset: [f64; AXES],
    /// `Σ (second difference)²` per factor and axis.
    sums: Vec<[f64; AXES]>,
}

impl AllanAccumulator {
    /// An accumulator for averaging factors up to `max_factor` (at least 1).
    pub fn new(max_factor: usize) -> Self {
        let factors = log_spaced_factors(max_factor.max(1));
        let longest = *factors.last().expect("1 is always a factor");
        Self {
            ring: vec![[0.0; AXES]; 2 * longest + 1],
            newest: 0,
            samples: 0,
            offset: [0.0; AXES],
            sums: vec![[0.0; AXES]; factors.len()],
            factors,
        }
    }

    /// Bytes held, whatever the number of samples: the bound docs/noise.md states.
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of_val(self.ring.as_slice())
            + std::mem::size_of_val(self.sums.as_slice())
            + std::mem::size_of_val(self.factors.as_slice())
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    pub fn factors(&self) -> &[usize] {
        &self.factors
    }

    pub fn push(&mut self, y: [f64; AXES]) {
        if self.samples == 0 {
            self.offset = y;
        }
        let capacity = self.ring.len();
        let previous = self.ring[self.newest];
        self.newest = if self.newest + 1 == capacity {
            0
        } else {
            self.newest + 1
        };
        let mut sum = previous;
        for axis in 0..AXES {
            sum[axis] += y[axis] - self.offset[axis];
        }
        self.ring[self.newest] = sum;
        self.samples += 1;
        let back = |steps: usize| {
            let i = self.newest + capacity - steps;
            if i >= capacity {
                i - capacity
            } else {
                i
            }
        };
        for (m, total) in self.factors.iter().zip(self.sums.iter_mut()) {
            if self.samples < 2 * *m as u64 {
                break; // the factors ascend: no longer one has a term yet
            }
            let middle = self.ring[back(*m)];
            let oldest = self.ring[back(2 * m)];
            for axis in 0..AXES {
                let d = sum[axis] - 2.0 * middle[axis] + oldest[axis];
                total[axis] += d * d;
            }
        }
    }

    /// The deviation so far, τ in units of `sample_period` seconds: every factor with at
    /// least one term.
    pub fn curve(&self, sample_period: f64) -> Curve {
        let n = self.samples;
        let points = self
            .factors
            .iter()
            .zip(&self.sums)
            .take_while(|(m, _)| n >= 2 * **m as u64)
            .map(|(&m, sums)| {
                let terms = (n + 1 - 2 * m as u64) as f64;
                let scale = 2.0 * (m as f64).powi(2) * terms;
                Point {
                    tau: m as f64 * sample_period,
                    factor: m,
                    adev: sums.map(|s| (s / scale).sqrt()),
                    error: relative_error(n, m),
                }
            })
            .collect();
        Curve {
            sample_period,
            samples: n,
            points,
        }
    }
}

/// The relative standard deviation of an overlapping Allan deviation at factor `m` over `n`
/// samples, in the simple form `1/√(2·(n/m − 1))`: that of the non-overlapping estimator,
/// whose `n/m` clusters are independent. The overlapping one is at least as good, so this
/// errs on the side of a wider interval.
pub fn relative_error(n: u64, m: usize) -> f64 {
    let clusters = n as f64 / m as f64;
    1.0 / (2.0 * (clusters - 1.0)).max(1.0).sqrt()
}

/// One τ of the deviation.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Point {
    /// Averaging time, s.
    pub tau: f64,
    /// τ in sample periods.
    pub factor: usize,
    /// Allan deviation per axis, in the samples' units (m/s² for acceleration).
    pub adev: [f64; AXES],
    /// Relative standard deviation of each `adev` ([`relative_error`]).
    pub error: f64,
}

/// The deviation at every τ reached so far.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Curve {
    /// τ0, s.
    pub sample_period: f64,
    pub samples: u64,
    pub points: Vec<Point>,
}

/// A sample interval that breaks the even spacing the deviation needs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TimingError {
    #[error(
        "time does not advance ({t} s after {last} s): the deviation needs evenly spaced samples"
    )]
    NotAdvancing { t: f64, last: f64 },
    #[error("gap of {interval:.6} s before t = {t} s where samples come every {mean:.6} s: the deviation needs an unbroken recording")]
    Gap { t: f64, interval: f64, mean: f64 },
}

/// A recording fed to the accumulator with its timing checked: the deviation is that of
/// evenly spaced samples, so an interval far from the mean is refused rather than folded in.
/// The accumulator is sized from the first interval: factors up to `max_tau` seconds.
#[derive(Debug, Clone)]
pub struct Recording {
    max_tau: f64,
    accumulator: Option<AllanAccumulator>,
    first: Option<(f64, [f64; AXES])>,
    samples: u64,
    last_t: f64,
}

impl Recording {
    pub fn new(max_tau: f64) -> Self {
        Self {
            max_tau,
            accumulator: None,
            first: None,
            samples: 0,
            last_t: 0.0,
        }
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The averaging factors, once the first interval has sized them.
    pub fn factors(&self) -> &[usize] {
        self.accumulator.as_ref().map_or(&[], |a| a.factors())
    }

    pub fn memory_bytes(&self) -> usize {
        self.accumulator.as_ref().map_or(0, |a| a.memory_bytes())
    }

    /// The mean sample interval so far, s (0 before the second sample).
    pub fn sample_period(&self) -> f64 {
        match (self.samples, self.first) {
            (2.., Some((t0, _))) => (self.last_t - t0) / (self.samples - 1) as f64,
            _ => 0.0,
        }
    }

    pub fn duration(&self) -> f64 {
        self.first.map_or(0.0, |(t0, _)| self.last_t - t0)
    }

    /// Adds a sample taken at `t` s.
    pub fn push(&mut self, t: f64, y: [f64; AXES]) -> Result<(), TimingError> {
        let Some((t0, y0)) = self.first else {
            self.first = Some((t, y));
            self.samples = 1;
            self.last_t = t;
            return Ok(());
        };
        let interval = t - self.last_t;
        if interval.is_nan() || interval <= 0.0 {
            return Err(TimingError::NotAdvancing {
                t,
                last: self.last_t,
            });
        }
        let mean = self.sample_period();
        if self.samples >= 2 && (interval - mean).abs() > INTERVAL_TOLERANCE * mean {
            return Err(TimingError::Gap { t, interval, mean });
        }
        let accumulator = self.accumulator.get_or_insert_with(|| {
            // a hair over, so that a τ of exactly `max_tau` is not lost to rounding
            let max_factor =
                (self.max_tau / (t - t0) * (1.0 + 1e-9)).clamp(1.0, (u32::MAX / 4) as f64);
            let mut accumulator = AllanAccumulator::new(max_factor as usize);
            accumulator.push(y0);
            accumulator
        });
        accumulator.push(y);
        self.samples += 1;
        self.last_t = t;
        Ok(())
    }

    pub fn curve(&self) -> Curve {
        let period = self.sample_period();
        match &self.accumulator {
            Some(accumulator) => accumulator.curve(period),
            None => Curve {
                sample_period: period,
                samples: self.samples,
                points: Vec::new(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::ChaCha8Rng;
    use rand::{RngExt, SeedableRng};
    use rand_distr::StandardNormal;

    /// The overlapping Allan deviation straight from its definition over the whole series
    /// (phase from the cumulative sum, every term summed at once).
    fn batch(y: &[f64], m: usize) -> f64 {
        let mut phase = vec![0.0];
        for v in y {
            phase.push(phase.last().unwrap() + v);
        }
        let terms = phase.len() - 2 * m;
        let sum: f64 = (0..terms)
            .map(|k| (phase[k + 2 * m] - 2.0 * phase[k + m] + phase[k]).powi(2))
            .sum();
        (sum / (2.0 * (m * m) as f64 * terms as f64)).sqrt()
    }

    fn series(seed: u64, n: usize) -> Vec<[f64; AXES]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut walk = [0.0; AXES];
        (0..n)
            .map(|_| {
                [0, 1, 2].map(|axis| {
                    let z: f64 = rng.sample(StandardNormal);
                    let w: f64 = rng.sample(StandardNormal);
                    walk[axis] += 0.01 * w;
                    9.8 * (axis == 2) as u8 as f64 + 0.02 * z + walk[axis]
                })
            })
            .collect()
    }

    #[test]
    fn streaming_equals_the_batch_definition() {
        let samples = series(1, 5000);
        let mut acc = AllanAccumulator::new(1000);
        for y in &samples {
            acc.push(*y);
        }
        let curve = acc.curve(0.01);
        // every factor up to n/2 is reached, the longest capped at 1000
        assert_eq!(curve.points.last().unwrap().factor, 1000);
        assert!(curve.points.len() > 20);
        for point in &curve.points {
            for axis in 0..AXES {
                let column: Vec<f64> = samples.iter().map(|y| y[axis]).collect();
                let expected = batch(&column, point.factor);
                let relative = (point.adev[axis] - expected).abs() / expected;
                assert!(
                    relative < 1e-9,
                    "m {} axis {axis}: {} vs {expected}",
                    point.factor,
                    point.adev[axis]
                );
            }
            assert!((point.tau - point.factor as f64 * 0.01).abs() < 1e-12);
        }
    }

    #[test]
    fn a_short_series_has_only_the_factors_it_reaches() {
        let mut acc = AllanAccumulator::new(100);
        for y in series(2, 9) {
            acc.push(y);
        }
        let factors: Vec<usize> = acc.curve(1.0).points.iter().map(|p| p.factor).collect();
        assert_eq!(factors, [1, 2, 3, 4]);
        assert_eq!(AllanAccumulator::new(0).curve(1.0).points, []);
    }

    #[test]
    fn memory_is_bounded_by_the_longest_factor() {
        let mut acc = AllanAccumulator::new(1000);
        let before = acc.memory_bytes();
        for y in series(3, 20_000) {
            acc.push(y);
        }
        assert_eq!(acc.memory_bytes(), before);
        // the ring dominates: 24 bytes per running sum of three axes, 2·1000 + 1 of them
        assert!(before >= 24 * 2001 && before < 24 * 2001 + 4096, "{before}");
    }

    #[test]
    fn factors_are_log_spaced_and_distinct() {
        let factors = log_spaced_factors(1_000_000);
        assert_eq!(&factors[..4], &[1, 2, 3, 4]);
        assert_eq!(*factors.last().unwrap(), 1_000_000);
        assert!(factors.windows(2).all(|w| w[0] < w[1]));
        assert!(factors.len() < 60, "{}", factors.len());
    }

    #[test]
    fn gaps_and_backward_time_are_refused() {
        let mut rec = Recording::new(10.0);
        assert_eq!(rec.curve().points, []);
        for k in 0..10 {
            rec.push(k as f64 * 0.01, [0.0; AXES]).unwrap();
        }
        assert!((rec.sample_period() - 0.01).abs() < 1e-12);
        assert_eq!(
            *rec.factors().last().unwrap(),
            1000,
            "sized for τ up to 10 s at 100 Hz"
        );
        let gap = rec.push(0.11, [0.0; AXES]).unwrap_err();
        assert!(matches!(gap, TimingError::Gap { .. }), "{gap}");
        let back = rec.push(0.05, [0.0; AXES]).unwrap_err();
        assert!(matches!(back, TimingError::NotAdvancing { .. }), "{back}");
        rec.push(0.10, [0.0; AXES]).unwrap();
        assert_eq!(rec.samples(), 11);
        assert_eq!(rec.curve().samples, 11);
    }
}
