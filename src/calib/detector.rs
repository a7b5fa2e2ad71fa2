//! Rest/motion detection from the stream.
//!
//! Two statistics over a short sliding window, both normalised by the per-axis noise
//! variance learned from the first `learn` seconds (the stream must start at rest, as imu_tk
//! also requires): the window variance, which sees jerk (imu_tk's detector, a multiple of the
//! initial rest's variance), and the shift of the window mean from the rest's mean, which sees
//! acceleration. The second is needed because a slow slide's variance is small exactly where
//! its acceleration peaks; a turn or a slide of 0.1 m/s^2 moves the mean by many noise
//! standard deviations. Every length is in seconds, so the defaults hold from 50 Hz to 10 kHz.
//!
//! Hysteresis: leave rest above `motion_ratio` (or `shift_ratio`), come back only once below
//! `rest_ratio` with a steady mean throughout `min_rest`. Minimum durations: a motion must last
//! `min_motion` (longer than the window, so a tap is not a motion) and a rest `min_rest`
//! (shorter than PX4's 1.3 s still time, because a rail calibration rests often).
//!
//! Rests are summarised conservatively: samples enter a rest only once they are older than
//! the detection latency, and the samples just before a detected motion (the window plus a
//! guard) are left to the motion, where integrating a little rest costs only noise.

use std::collections::VecDeque;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::calib::model::Reading;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DetectorConfig {
    /// Length of the variance window, s.
    pub window: f64,
    /// The initial rest from which the noise is learned, s.
    pub learn: f64,
    /// Leave rest when the window variance exceeds this multiple of the noise variance.
    pub motion_ratio: f64,
    /// Return to rest when it falls below this multiple.
    pub rest_ratio: f64,
    /// Leave rest when the window mean is this many variances of a window mean (averaged
    /// over the axes) away from the rest's mean.
    pub shift_ratio: f64,
    /// Shortest motion, s: shorter excursions are taps within a rest. Longer than the
    /// window, which a single spike keeps above threshold for its whole length.
    pub min_motion: f64,
    /// Shortest rest, s.
    pub min_rest: f64,
    /// Samples this close to a motion are not part of a rest, s.
    pub guard: f64,
    /// Lower bound of the learned noise standard deviation (a quantised sensor may read
    /// constant at rest), in reading units.
    pub noise_floor: f64,
}

impl DetectorConfig {
    /// The defaults, also those of the `segment` stage's keys.
    pub const DEFAULT: Self = Self {
        window: 0.2,
        learn: 2.0,
        motion_ratio: 4.0,
        rest_ratio: 2.0,
        shift_ratio: 16.0,
        min_motion: 0.3,
        min_rest: 1.0,
        guard: 0.1,
        noise_floor: 1e-4,
    };
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl DetectorConfig {
    /// How long after its last sample a rest is published at the latest, s: whoever
    /// consumes the samples of a motion must keep at least this much history.
    pub fn latency(&self) -> f64 {
        self.window + self.min_motion + self.guard
    }
}

/// Mean, standard deviation and extent of one rest (two of unknown temperature are equal if
/// the rest is).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct RestSummary {
    pub t0: f64,
    pub t1: f64,
    pub n: usize,
    pub mean: Vector3<f64>,
    pub std: Vector3<f64>,
    /// Mean temperature of the samples that have one, °C; NaN when none has.
    #[serde(
        default = "crate::calib::model::unknown_temperature",
        with = "crate::calib::model::nan_as_null"
    )]
    pub temp: f64,
}

impl PartialEq for RestSummary {
    fn eq(&self, other: &Self) -> bool {
        (self.t0, self.t1, self.n, self.mean, self.std)
            == (other.t0, other.t1, other.n, other.mean, other.std)
            && crate::calib::model::same_temperature(self.temp, other.temp)
    }
}

/// One detected segment, published as soon as it has ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Segment {
    Rest(RestSummary),
    /// From the last sample of the rest before to the first sample of the rest after.
    Motion {
        t0: f64,
        t1: f64,
    },
}

/// What the detector currently believes about the latest sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Activity {
    Rest,
    Motion,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
enum State {
    Rest,
    /// Above the motion threshold since `since`, not yet for `min_motion`.
    PendingMotion {
        since: f64,
    },
    Motion,
    /// Below the rest threshold; the rest would start at `start`, its mean near `anchor`.
    PendingRest {
        start: f64,
        anchor: Vector3<f64>,
    },
}

/// Running mean and variance per axis (Welford), with the time span.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
struct Accumulator {
    n: usize,
    t0: f64,
    t1: f64,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
    /// Sum and count of the temperatures known.
    #[serde(default)]
    temp_sum: f64,
    #[serde(default)]
    temp_n: usize,
}

impl Accumulator {
    fn add(&mut self, r: &Reading) {
        if self.n == 0 {
            self.t0 = r.t;
        }
        self.n += 1;
        self.t1 = r.t;
        let delta = r.a - self.mean;
        self.mean += delta / self.n as f64;
        self.m2 += delta.component_mul(&(r.a - self.mean));
        if r.temp.is_finite() {
            self.temp_sum += r.temp;
            self.temp_n += 1;
        }
    }

    fn variance(&self) -> Vector3<f64> {
        if self.n < 2 {
            Vector3::zeros()
        } else {
            self.m2 / (self.n - 1) as f64
        }
    }

    fn summary(&self) -> RestSummary {
        RestSummary {
            t0: self.t0,
            t1: self.t1,
            n: self.n,
            mean: self.mean,
            std: self.variance().map(f64::sqrt),
            temp: match self.temp_n {
                0 => f64::NAN,
                n => self.temp_sum / n as f64,
            },
        }
    }
}

/// Sums over the sliding window; recomputed from the samples once per window length so
/// that rounding from adding and removing never accumulates.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Window {
    samples: VecDeque<Reading>,
    sum: Vector3<f64>,
    sum_sq: Vector3<f64>,
    updates_since_exact: usize,
}

impl Window {
    fn push(&mut self, r: &Reading, length: f64) {
        self.samples.push_back(*r);
        self.sum += r.a;
        self.sum_sq += r.a.component_mul(&r.a);
        while self.samples.front().is_some_and(|s| s.t <= r.t - length) {
            if let Some(old) = self.samples.pop_front() {
                self.sum -= old.a;
                self.sum_sq -= old.a.component_mul(&old.a);
            }
        }
        self.updates_since_exact += 1;
        if self.updates_since_exact >= self.samples.len() {
            self.sum = self.samples.iter().map(|s| s.a).sum();
            self.sum_sq = self.samples.iter().map(|s| s.a.component_mul(&s.a)).sum();
            self.updates_since_exact = 0;
        }
    }

    fn len(&self) -> f64 {
        self.samples.len() as f64
    }

    fn mean(&self) -> Vector3<f64> {
        self.sum / self.len().max(1.0)
    }

    fn total_variance(&self) -> f64 {
        let m = self.len();
        if m < 2.0 {
            return 0.0;
        }
        let var = (self.sum_sq - self.sum.component_mul(&self.sum) / m) / (m - 1.0);
        var.iter().map(|v| v.max(0.0)).sum()
    }
}

/// Serialisable, so that the segment stage can checkpoint it mid-stream.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Detector {
    config: DetectorConfig,
    window: Window,
    /// Samples younger than the latency, not yet assigned to a rest.
    recent: VecDeque<Reading>,
    /// The initial rest while the noise is learned; `None` once learned.
    learning: Option<Accumulator>,
    /// Noise variance per axis.
    noise_variance: Vector3<f64>,
    state: State,
    rest: Accumulator,
    /// The rest being confirmed during `PendingRest`.
    candidate: Accumulator,
    last_rest_end: Option<f64>,
    /// The window mean a rest was confirmed with, its reference until it has enough samples.
    anchor: Vector3<f64>,
}

impl Detector {
    pub fn new(config: DetectorConfig) -> Self {
        Self {
            config,
            window: Window::default(),
            recent: VecDeque::new(),
            learning: Some(Accumulator::default()),
            noise_variance: Vector3::zeros(),
            state: State::Rest,
            rest: Accumulator::default(),
            candidate: Accumulator::default(),
            last_rest_end: None,
            anchor: Vector3::zeros(),
        }
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// The state at the latest sample.
    pub fn activity(&self) -> Activity {
        match self.state {
            State::Rest | State::PendingMotion { .. } => Activity::Rest,
            State::Motion | State::PendingRest { .. } => Activity::Motion,
        }
    }

    /// The learned noise standard deviation per axis, once the initial rest is learned.
    pub fn noise_std(&self) -> Option<Vector3<f64>> {
        self.learning
            .is_none()
            .then(|| self.noise_variance.map(f64::sqrt))
    }

    /// How far the window mean is from `anchor` (the mean of `anchor_n` samples), in
    /// variances of the difference, averaged over the axes.
    fn shift(&self, anchor: &Vector3<f64>, anchor_n: f64) -> f64 {
        let spread = 1.0 / self.window.len().max(1.0) + 1.0 / anchor_n.max(1.0);
        let d = self.window.mean() - anchor;
        d.component_mul(&d)
            .component_div(&(self.noise_variance * spread))
            .sum()
            / 3.0
    }

    /// Feeds one sample (times must not decrease); returns a segment that just ended.
    pub fn push(&mut self, r: &Reading) -> Option<Segment> {
        self.window.push(r, self.config.window);
        self.recent.push_back(*r);
        self.age_out(r.t - self.config.latency());

        if let Some(learning) = &mut self.learning {
            learning.add(r);
            if r.t - learning.t0 >= self.config.learn {
                let floor = self.config.noise_floor.powi(2);
                self.noise_variance = learning.variance().map(|v| v.max(floor));
                self.learning = None;
            }
            return None;
        }

        let c = self.config;
        let variance = self.window.total_variance() / self.noise_variance.sum();
        match self.state {
            State::Rest => {
                if variance > c.motion_ratio || self.shift_from_rest() > c.shift_ratio {
                    self.state = State::PendingMotion { since: r.t };
                }
                None
            }
            State::PendingMotion { since } => {
                if variance < c.rest_ratio && self.shift_from_rest() < c.shift_ratio / 2.0 {
                    self.state = State::Rest;
                    None
                } else if r.t - since >= c.min_motion {
                    self.state = State::Motion;
                    Some(self.end_rest(since - c.window - c.guard))
                } else {
                    None
                }
            }
            State::Motion => {
                if variance < c.rest_ratio {
                    self.begin_rest(r.t);
                }
                None
            }
            // No hysteresis here: the variance of a slide dips briefly wherever its
            // acceleration peaks, and a rest must be quiet throughout `min_rest`.
            State::PendingRest { .. } if variance > c.rest_ratio => {
                self.state = State::Motion;
                None
            }
            State::PendingRest { anchor, .. }
                if self.shift(&anchor, self.window.len()) > c.shift_ratio =>
            {
                // Quiet but still moving on: start over from here.
                self.begin_rest(r.t);
                None
            }
            State::PendingRest { start, .. } if r.t - start >= c.min_rest => {
                Some(self.confirm_rest(start))
            }
            State::PendingRest { .. } => None,
        }
    }

    /// The shift of the window mean from the current rest's mean (or, while too few of its
    /// samples have aged into it, from the mean it was confirmed with).
    fn shift_from_rest(&self) -> f64 {
        if self.rest.n as f64 >= self.window.len() {
            self.shift(&self.rest.mean, self.rest.n as f64)
        } else {
            self.shift(&self.anchor, self.window.len())
        }
    }

    /// A quiet window at `now`: a rest may start one window back (plus the guard).
    fn begin_rest(&mut self, now: f64) {
        self.state = State::PendingRest {
            start: now - self.config.window + self.config.guard,
            anchor: self.window.mean(),
        };
        self.candidate = Accumulator::default();
    }

    /// Ends the stream: publishes what is still open. A final rest shorter than `min_rest`
    /// still counts (the recording stopped at rest); a motion never followed by a rest
    /// gives nothing.
    pub fn finish(&mut self) -> Vec<Segment> {
        let mut segments = Vec::new();
        self.learning = None;
        match self.state {
            State::Rest => {
                self.age_out(f64::INFINITY);
                segments.push(self.end_rest(f64::INFINITY));
            }
            State::PendingMotion { since } => {
                segments.push(self.end_rest(since - self.config.window - self.config.guard));
            }
            State::PendingRest { start, .. } => {
                segments.push(self.confirm_rest(start));
                self.age_out(f64::INFINITY);
                segments.push(self.end_rest(f64::INFINITY));
            }
            State::Motion => {}
        }
        segments.retain(|s| !matches!(s, Segment::Rest(r) if r.n == 0));
        self.state = State::Motion;
        segments
    }

    /// Moves samples older than `cutoff` out of `recent`, into the rest they belong to.
    fn age_out(&mut self, cutoff: f64) {
        while let Some(sample) = self.recent.front().copied().filter(|s| s.t < cutoff) {
            self.recent.pop_front();
            match self.state {
                State::Rest | State::PendingMotion { .. } => self.rest.add(&sample),
                State::PendingRest { start, .. } if sample.t >= start => {
                    self.candidate.add(&sample)
                }
                State::Motion | State::PendingRest { .. } => {}
            }
        }
    }

    /// Closes the current rest with the samples before `cutoff`; later ones are motion.
    fn end_rest(&mut self, cutoff: f64) -> Segment {
        self.age_out(cutoff);
        self.recent.clear();
        let summary = self.rest.summary();
        self.rest = Accumulator::default();
        self.last_rest_end = Some(summary.t1);
        Segment::Rest(summary)
    }

    /// The candidate rest from `start` is confirmed: the motion before it has ended.
    fn confirm_rest(&mut self, start: f64) -> Segment {
        let first = if self.candidate.n > 0 {
            self.candidate.t0
        } else {
            self.recent
                .iter()
                .find(|s| s.t >= start)
                .map_or(start, |s| s.t)
        };
        // Samples of the rest still in `recent` join it as they age.
        if let State::PendingRest { anchor, .. } = self.state {
            self.anchor = anchor;
        }
        self.rest = self.candidate;
        self.candidate = Accumulator::default();
        self.recent.retain(|s| s.t >= start);
        self.state = State::Rest;
        Segment::Motion {
            t0: self.last_rest_end.unwrap_or(first),
            t1: first,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::testkit::{rail_slides, six_face_tumble, true_sensor, Recording};
    use crate::io::references::Reference;

    fn segments(readings: &[Reading]) -> (Vec<RestSummary>, Vec<(f64, f64)>) {
        let mut detector = Detector::new(DetectorConfig::default());
        let mut found: Vec<Segment> = readings.iter().filter_map(|r| detector.push(r)).collect();
        found.extend(detector.finish());
        let mut rests = Vec::new();
        let mut motions = Vec::new();
        for segment in found {
            match segment {
                Segment::Rest(r) => rests.push(r),
                Segment::Motion { t0, t1 } => motions.push((t0, t1)),
            }
        }
        (rests, motions)
    }

    /// Every true motion lies inside a detected one and every detected rest lies between
    /// motions, from 50 Hz to 1 kHz with the default configuration.
    #[test]
    fn finds_every_motion_from_50_hz_to_1_khz() {
        for rate in [50.0, 200.0, 1000.0] {
            let mut rec = Recording::new(true_sensor(), rate, 0.02, 7);
            rail_slides(&mut rec, 2);
            six_face_tumble(&mut rec, 3.0);
            let (rests, motions) = segments(&rec.readings);
            assert_eq!(motions.len(), rec.motions.len(), "{rate} Hz: {motions:?}");
            assert_eq!(rests.len(), motions.len() + 1, "{rate} Hz");
            for (k, (&(t0, t1), &(true0, true1))) in motions.iter().zip(&rec.motions).enumerate() {
                // A slide must be integrated whole; the ends of a turn may be left to the
                // rests where they change the reading by less than the noise (0.15 s of a
                // smooth-step turn moves gravity by < 0.01 m/s^2).
                let slack = match rec.references[k] {
                    Reference::Slide { .. } => 0.0,
                    _ => 0.15,
                };
                let context = format!("{rate} Hz motion {k}: {t0}-{t1} vs {true0}-{true1}");
                assert!(t0 <= true0 + slack && t1 >= true1 - slack, "{context}");
                // Little rest on either side: the latency before; after, the slow tail of a
                // min-jerk stop (its last 10 % moves less than 1 mm) and a window.
                assert!(true0 - t0 < 0.7 && t1 - true1 < 1.0, "{context}");
                assert!(rests[k].t1 <= t0 && rests[k + 1].t0 >= t1);
            }
            for rest in &rests {
                // Pure noise: the per-axis std of a rest is the sensor's (through T ≈ I).
                assert!(rest.std.max() < 0.025, "{rate} Hz: {rest:?}");
            }
        }
    }

    #[test]
    fn a_tap_does_not_split_a_rest() {
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, 3);
        rec.rest(5.0);
        // One sample 0.5 m/s^2 off: shorter than the minimum motion.
        let middle = rec.readings.len() / 2;
        rec.readings[middle].a.x += 0.5;
        let (rests, motions) = segments(&rec.readings);
        assert!(motions.is_empty(), "{motions:?}");
        assert_eq!(rests.len(), 1);
        assert_eq!(rests[0].n, rec.readings.len());
    }

    #[test]
    fn learns_the_noise_from_the_first_rest() {
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, 5);
        rec.rest(3.0);
        let mut detector = Detector::new(DetectorConfig::default());
        for r in &rec.readings {
            detector.push(r);
        }
        let noise = detector.noise_std().expect("learned after 2 s");
        // T ≈ I scales the noise by at most 2 %; 400 samples estimate it to a few percent.
        for axis in 0..3 {
            assert!((noise[axis] - 0.02).abs() < 0.002, "{noise}");
        }
        assert_eq!(detector.activity(), Activity::Rest);
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::calib::integrate::{Integrator, IntegratorConfig};
    use crate::calib::testkit::{rail_slides, true_sensor, Recording};

    /// Detection plus integration of a 10 kHz stream must take < 5 % of a core.
    /// Run with `cargo test --release -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing; run in release"]
    fn keeps_up_with_10_khz() {
        let mut rec = Recording::new(true_sensor(), 10_000.0, 0.02, 9);
        rail_slides(&mut rec, 2);
        let config = DetectorConfig::default();
        let mut detector = Detector::new(config);
        let mut integrator = Integrator::new(IntegratorConfig::for_detector(&config));
        let start = std::time::Instant::now();
        let mut motions = 0;
        for r in &rec.readings {
            let segment = detector.push(r);
            integrator.push_sample(r);
            if let Some(segment) = segment {
                motions += usize::from(integrator.push_segment(&segment).is_some());
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        let span = rec.readings.last().unwrap().t;
        let load = elapsed / span;
        println!(
            "{} samples ({span:.0} s at 10 kHz) in {elapsed:.3} s: {:.2} % of a core",
            rec.readings.len(),
            100.0 * load
        );
        assert!(motions >= 5);
        assert!(load < 0.05, "{:.2} % of a core", 100.0 * load);
    }
}
