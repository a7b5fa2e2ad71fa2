//! Integration of each motion into the regressors of docs/method.md §2:
//!
//! ```text
//! P = ∫ (t1 − τ)·ΔE dτ,  P2 = ∫ (t1 − τ)·ΔQ dτ,  V = ∫ ΔE dτ,  V2 = ∫ ΔQ dτ
//! ```
//!
//! with `ΔE = E − E_r`, `ΔQ = E∘E − E_r∘E_r` and `E_r` the count-weighted mean of the rests
//! before and after. Trapezoidal weights follow the actual sample times, so a stream with
//! jitter or gaps is integrated as it was sampled. Everything is f64.

use std::collections::VecDeque;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::calib::detector::{DetectorConfig, RestSummary, Segment};
use crate::calib::model::Reading;

/// The integrals of one motion and their noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionRegressors {
    pub t0: f64,
    pub t1: f64,
    /// Samples integrated.
    pub samples: usize,
    pub p: Vector3<f64>,
    pub p2: Vector3<f64>,
    pub v: Vector3<f64>,
    pub v2: Vector3<f64>,
    pub rest_before: RestSummary,
    pub rest_after: RestSummary,
    /// `E_r`, the reading at rest that the motion is measured from.
    pub rest_reading: Vector3<f64>,
    /// Standard deviation of `P` per axis from white sensor noise (samples and `E_r`).
    pub sigma_p: Vector3<f64>,
    /// Standard deviation of `V` per axis.
    pub sigma_v: Vector3<f64>,
    /// Whether every sample of the motion was integrated. One that misses some (samples lost
    /// in a gap, or gone from the lookback) gives no equation: its integrals are wrong.
    pub complete: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IntegratorConfig {
    /// History kept while no motion is open, s; must exceed the detector's latency.
    pub lookback: f64,
    /// Lower bound of the noise standard deviation used for `sigma_p`/`sigma_v`.
    pub noise_floor: f64,
}

impl IntegratorConfig {
    /// A configuration matching a detector, with a second of slack for stage hand-over.
    pub fn for_detector(detector: &DetectorConfig) -> Self {
        Self {
            lookback: detector.latency() + 1.0,
            noise_floor: detector.noise_floor,
        }
    }
}

impl Default for IntegratorConfig {
    fn default() -> Self {
        Self::for_detector(&DetectorConfig::default())
    }
}

/// Buffers the samples of the current motion and integrates it once the rest after it is
/// known. Feed it every sample and, right after the sample that produced it, every segment of
/// the detector.
/// Serialisable, so that the integrate stage can checkpoint it mid-stream.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Integrator {
    config: IntegratorConfig,
    buffer: VecDeque<Reading>,
    /// While a motion is open (its rest before is known), samples from here on are kept.
    open_from: Option<f64>,
    last_rest: Option<RestSummary>,
    /// A motion waiting for its rest after: its samples, the rest before, and whether the
    /// samples are all there.
    pending: Option<(Vec<Reading>, RestSummary, bool)>,
}

impl Integrator {
    pub fn new(config: IntegratorConfig) -> Self {
        Self {
            config,
            buffer: VecDeque::new(),
            open_from: None,
            last_rest: None,
            pending: None,
        }
    }

    pub fn push_sample(&mut self, r: &Reading) {
        self.buffer.push_back(*r);
        let keep_from = self.open_from.unwrap_or(r.t - self.config.lookback);
        while self.buffer.front().is_some_and(|s| s.t < keep_from) {
            self.buffer.pop_front();
        }
    }

    /// Takes a segment; returns the regressors of the motion that the rest `segment` ends.
    pub fn push_segment(&mut self, segment: &Segment) -> Option<MotionRegressors> {
        match *segment {
            Segment::Motion { t0, t1 } => {
                let samples: Vec<Reading> = self
                    .buffer
                    .iter()
                    .filter(|s| s.t >= t0 && s.t <= t1)
                    .copied()
                    .collect();
                let complete = self.buffer.front().is_some_and(|s| s.t <= t0);
                if !complete {
                    tracing::warn!(t0, t1, "motion without its first samples: no equation");
                }
                while self.buffer.front().is_some_and(|s| s.t < t1) {
                    self.buffer.pop_front();
                }
                self.open_from = None;
                self.pending = self.last_rest.map(|before| (samples, before, complete));
                None
            }
            Segment::Rest(rest) => {
                self.open_from = Some(rest.t1);
                self.last_rest = Some(rest);
                let (samples, before, complete) = self.pending.take()?;
                let regressors = integrate(&samples, &before, &rest, self.config.noise_floor);
                Some(MotionRegressors {
                    complete,
                    ..regressors
                })
            }
        }
    }

    /// Samples were lost before the next one: the motion they belong to, found later by its
    /// start, gives no equation. The rests (the detector's) and the numbering go on.
    pub fn lose_samples(&mut self) {
        self.buffer.clear();
    }
}

/// The regressors of the samples of one motion between two rests.
pub fn integrate(
    samples: &[Reading],
    before: &RestSummary,
    after: &RestSummary,
    noise_floor: f64,
) -> MotionRegressors {
    let rest_n = (before.n + after.n).max(1) as f64;
    let rest_reading = (before.mean * before.n as f64 + after.mean * after.n as f64) / rest_n;
    let rest_square = rest_reading.component_mul(&rest_reading);
    let noise = pooled_std(before, after).map(|s| s.max(noise_floor));
    let t0 = samples.first().map_or(before.t1, |s| s.t);
    let t1 = samples.last().map_or(after.t0, |s| s.t);

    let (mut p, mut p2, mut v, mut v2) = (
        Vector3::zeros(),
        Vector3::zeros(),
        Vector3::zeros(),
        Vector3::zeros(),
    );
    // Noise: Var = σ²·(Σ w² + (Σ w)²/n_rest) for weights w, the second term from E_r.
    let (mut wv_sum, mut wv_sq, mut wp_sum, mut wp_sq) = (0.0, 0.0, 0.0, 0.0);
    for (k, s) in samples.iter().enumerate() {
        let previous = if k > 0 { samples[k - 1].t } else { s.t };
        let next = samples.get(k + 1).map_or(s.t, |n| n.t);
        let w = (next - previous) / 2.0;
        let wp = w * (t1 - s.t);
        let de = s.a - rest_reading;
        let dq = s.a.component_mul(&s.a) - rest_square;
        v += de * w;
        v2 += dq * w;
        p += de * wp;
        p2 += dq * wp;
        wv_sum += w;
        wv_sq += w * w;
        wp_sum += wp;
        wp_sq += wp * wp;
    }
    let sigma = |sq: f64, sum: f64| noise * (sq + sum * sum / rest_n).sqrt();
    MotionRegressors {
        t0,
        t1,
        samples: samples.len(),
        p,
        p2,
        v,
        v2,
        rest_before: *before,
        rest_after: *after,
        rest_reading,
        sigma_p: sigma(wp_sq, wp_sum),
        sigma_v: sigma(wv_sq, wv_sum),
        complete: true,
    }
}

/// The noise standard deviation per axis of two rests together.
pub fn pooled_std(a: &RestSummary, b: &RestSummary) -> Vector3<f64> {
    let dof = |r: &RestSummary| r.n.saturating_sub(1) as f64;
    let total = (dof(a) + dof(b)).max(1.0);
    ((a.std.component_mul(&a.std) * dof(a) + b.std.component_mul(&b.std) * dof(b)) / total)
        .map(f64::sqrt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::testkit::Rng;

    fn rest(t0: f64, t1: f64, n: usize, mean: Vector3<f64>, std: f64) -> RestSummary {
        RestSummary {
            t0,
            t1,
            n,
            mean,
            std: Vector3::repeat(std),
            temp: f64::NAN,
        }
    }

    /// A constant step of acceleration over jittered sample times: the trapezoid rule is exact
    /// for the (linear) integrand of P and the (constant) one of V.
    #[test]
    fn integrates_non_uniform_samples_exactly() {
        let at_rest = Vector3::new(0.1, -0.2, 9.8);
        let step = Vector3::new(0.3, 0.0, -0.1);
        let mut rng = Rng::new(1);
        let mut t = 0.0;
        let mut samples = Vec::new();
        while t < 2.0 {
            samples.push(Reading {
                t,
                a: at_rest + step,
                temp: f64::NAN,
            });
            t += 0.005 * (0.5 + rng.uniform());
        }
        let duration = samples.last().unwrap().t;
        let before = rest(-3.0, 0.0, 100, at_rest, 0.0);
        let after = rest(duration, duration + 3.0, 100, at_rest, 0.0);
        let m = integrate(&samples, &before, &after, 0.0);
        assert!((m.v - step * duration).norm() < 1e-12, "{}", m.v);
        assert!(
            (m.p - step * duration * duration / 2.0).norm() < 1e-12,
            "{}",
            m.p
        );
        let q = (at_rest + step).component_mul(&(at_rest + step)) - at_rest.component_mul(&at_rest);
        assert!((m.v2 - q * duration).norm() < 1e-10);
    }

    /// `sigma_p` and `sigma_v` are the actual spread of P and V over pure-noise motions.
    #[test]
    fn noise_figures_match_the_spread() {
        let mut rng = Rng::new(2);
        let (noise, rate, n_rest) = (0.02, 200.0, 400);
        let (mut sum_p, mut sum_v) = (0.0, 0.0);
        let trials = 400;
        let mut last = None;
        for _ in 0..trials {
            let mut mean_of =
                |n: usize| (0..n).map(|_| noise * rng.normal()).sum::<f64>() / n as f64;
            let before = rest(
                -2.0,
                0.0,
                n_rest,
                Vector3::new(mean_of(n_rest), 0.0, 0.0),
                noise,
            );
            let after = rest(
                2.0,
                4.0,
                n_rest,
                Vector3::new(mean_of(n_rest), 0.0, 0.0),
                noise,
            );
            let samples: Vec<Reading> = (0..=(2.0 * rate) as usize)
                .map(|k| Reading::new(k as f64 / rate, [noise * rng.normal(), 0.0, 0.0]))
                .collect();
            let m = integrate(&samples, &before, &after, 0.0);
            sum_p += m.p.x * m.p.x;
            sum_v += m.v.x * m.v.x;
            last = Some(m);
        }
        let m = last.unwrap();
        let (spread_p, spread_v) = (
            (sum_p / trials as f64).sqrt(),
            (sum_v / trials as f64).sqrt(),
        );
        // 400 trials estimate a standard deviation to ±3.5 % (1σ); allow 4σ.
        assert!(
            (spread_p / m.sigma_p.x - 1.0).abs() < 0.14,
            "{spread_p} vs {}",
            m.sigma_p.x
        );
        assert!(
            (spread_v / m.sigma_v.x - 1.0).abs() < 0.14,
            "{spread_v} vs {}",
            m.sigma_v.x
        );
    }

    /// A rest, a one-second push of 1 m/s² along x from t = 2 s, a rest; each segment handed
    /// over when the detector would publish it, a latency after its end. `gap_at`: the
    /// sample index before which samples were lost.
    fn one_motion(gap_at: Option<usize>) -> MotionRegressors {
        let mut integrator = Integrator::new(IntegratorConfig::default());
        let at_rest = Vector3::new(0.0, 0.0, 9.8);
        let feed_until = |integrator: &mut Integrator, from: usize, to: usize| {
            for k in from..to {
                if gap_at == Some(k) {
                    integrator.lose_samples();
                }
                let t = k as f64 * 0.01;
                let a = if (2.0..3.0).contains(&t) {
                    at_rest + Vector3::x()
                } else {
                    at_rest
                };
                integrator.push_sample(&Reading {
                    t,
                    a,
                    temp: f64::NAN,
                });
            }
        };
        let before = rest(0.0, 1.5, 150, at_rest, 0.01);
        let after = rest(3.5, 6.0, 250, at_rest, 0.01);
        feed_until(&mut integrator, 0, 210);
        assert!(integrator.push_segment(&Segment::Rest(before)).is_none());
        feed_until(&mut integrator, 210, 460);
        assert!(integrator
            .push_segment(&Segment::Motion { t0: 1.5, t1: 3.5 })
            .is_none());
        feed_until(&mut integrator, 460, 600);
        let m = integrator
            .push_segment(&Segment::Rest(after))
            .expect("regressors");
        assert_eq!((m.rest_before, m.rest_after), (before, after));
        m
    }

    #[test]
    fn integrator_pairs_each_motion_with_its_rests() {
        let m = one_motion(None);
        assert_eq!((m.t0, m.t1, m.complete), (1.5, 3.5, true));
        // One second of 1 m/s^2 (trapezoid edges: ±0.01 s): V ≈ 1 m/s.
        assert!((m.v.x - 1.0).abs() < 0.011, "{}", m.v);
    }

    /// Samples lost inside a motion (here its first half second) make it incomplete: it is
    /// still handed on, in its place, but says that it must give no equation.
    #[test]
    fn a_motion_with_lost_samples_is_incomplete() {
        assert!(!one_motion(Some(200)).complete);
        // Lost during the rest before, long before the motion: nothing of it is missing.
        assert!(one_motion(Some(20)).complete);
    }
}
