//! The simulated accelerometer. Its truth is a calibration in the model's own form: the
//! noiseless reading `E` of a specific force `a` satisfies `a = T·E + S·(E∘E) + b` exactly, so
//! a perfect calibration recovers the truth itself. A reading adds white noise, a bias that
//! walks at random, and quantisation to that `E`.

use nalgebra::{Matrix3, Vector3};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use super::thermal::DriftConfig;
use super::{non_negative, ConfigError};
use crate::calib::model::{Drift, Model};

/// How the sensor's truth is drawn and how its readings are degraded.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorConfig {
    /// White noise on each axis, standard deviation in m/s^2.
    pub noise_std: f64,
    /// More white noise, given as a density in m/s^2/√Hz (a standard deviation of
    /// `density·√rate` per sample): the Allan deviation's `N`.
    pub noise_density: f64,
    /// Bias random walk on each axis, m/s^3/√Hz (a step of `walk/√rate` per sample): the
    /// Allan deviation's `K`.
    pub bias_walk: f64,
    /// Quantisation step of the output, m/s^2; 0 for none.
    pub quantisation: f64,
    /// Largest scale error: `T_ii` is drawn in `1 ± scale_error`.
    pub scale_error: f64,
    /// Largest misalignment / cross-axis term: `T_ij` (i ≠ j) in `± misalignment`.
    pub misalignment: f64,
    /// Range of `|S_ii|`, per (m/s^2); the sign is drawn too. `S` is diagonal.
    pub second_order: [f64; 2],
    /// Largest bias: `b_i` in `± bias`, m/s^2.
    pub bias: f64,
    /// How far `T`'s diagonal and `b` drift with temperature (none by default).
    pub drift: DriftConfig,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            noise_std: 0.02,
            noise_density: 0.0,
            bias_walk: 0.0,
            quantisation: 0.001,
            scale_error: 0.02,
            misalignment: 0.01,
            second_order: [1e-4, 5e-4],
            bias: 0.2,
            drift: DriftConfig::default(),
        }
    }
}

impl SensorConfig {
    /// The default truth with perfect readings: no noise, no quantisation.
    pub fn noiseless() -> Self {
        Self {
            noise_std: 0.0,
            quantisation: 0.0,
            ..Self::default()
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        non_negative("sensor noise density", self.noise_density)?;
        non_negative("sensor bias random walk", self.bias_walk)?;
        non_negative("sensor bias range", self.bias)?;
        non_negative("sensor second-order range (low)", self.second_order[0])?;
        non_negative("sensor second-order range (high)", self.second_order[1])?;
        if self.second_order[1] < self.second_order[0] {
            return Err(ConfigError {
                name: "sensor second-order range (high)",
                requirement: "at least the low end of the range",
                value: self.second_order[1],
            });
        }
        // T stays strictly diagonally dominant, hence invertible, whatever is drawn.
        non_negative("sensor scale error range", self.scale_error)?;
        non_negative("sensor misalignment range", self.misalignment)?;
        let dominance = self.scale_error + 2.0 * self.misalignment;
        if dominance >= 0.5 {
            return Err(ConfigError {
                name: "scale error + 2 × misalignment",
                requirement: "< 0.5, so that T stays invertible",
                value: dominance,
            });
        }
        self.drift.validate()
    }

    /// Draws a true calibration within the configured ranges.
    fn draw_truth(&self, rng: &mut ChaCha8Rng) -> Model {
        let mut within = |half_width: f64| rng.random_range(-half_width..=half_width);
        let t = Matrix3::from_fn(|r, c| {
            if r == c {
                1.0 + within(self.scale_error)
            } else {
                within(self.misalignment)
            }
        });
        let b = Vector3::from_fn(|_, _| within(self.bias));
        let [low, high] = self.second_order;
        let s = Matrix3::from_diagonal(&Vector3::from_fn(|_, _| {
            let magnitude = rng.random_range(low..=high);
            if rng.random_bool(0.5) {
                magnitude
            } else {
                -magnitude
            }
        }));
        // drawn after everything else, and only when asked for, so that a sensor without
        // drift is the one its seed always gave
        let drift = &self.drift;
        let thermal = (!drift.is_none()).then(|| {
            let mut within = |half_width: f64| match half_width > 0.0 {
                true => rng.random_range(-half_width..=half_width),
                false => 0.0,
            };
            Drift {
                t_ref: drift.t_ref,
                scale: Vector3::from_fn(|_, _| within(drift.scale)),
                bias: Vector3::from_fn(|_, _| within(drift.bias)),
                bias2: Vector3::from_fn(|_, _| within(drift.curvature)),
            }
        });
        Model { t, s, b, thermal }
    }
}

/// A sensor with a known truth that turns true specific forces into readings.
#[derive(Debug)]
pub struct Sensor {
    truth: Model,
    /// `T⁻¹`, the starting point of the inversion.
    t_inverse: Matrix3<f64>,
    noise_std: f64,
    quantisation: f64,
    noise: ChaCha8Rng,
    /// Per-sample standard deviation of the noise density, m/s^2.
    density_std: f64,
    /// Per-sample standard deviation of the bias walk's step, m/s^2.
    walk_step: f64,
    /// How far the bias has walked, m/s^2.
    walked: Vector3<f64>,
}

impl Sensor {
    /// Draws the truth from `truth_rng` and the noise from `noise`, for readings at `rate` Hz.
    pub(super) fn draw(
        config: &SensorConfig,
        rate: f64,
        truth_rng: &mut ChaCha8Rng,
        noise: ChaCha8Rng,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        let truth = config.draw_truth(truth_rng);
        let mut sensor = Self::new(truth, config.noise_std, config.quantisation, noise)?;
        sensor.density_std = config.noise_density * rate.sqrt();
        sensor.walk_step = config.bias_walk / rate.sqrt();
        Ok(sensor)
    }

    /// A sensor with a given truth (`T` must be invertible), its noise drawn from `noise_seed`.
    pub fn with_truth(
        truth: Model,
        noise_std: f64,
        quantisation: f64,
        noise_seed: u64,
    ) -> Result<Self, ConfigError> {
        let noise = ChaCha8Rng::seed_from_u64(noise_seed);
        Self::new(truth, noise_std, quantisation, noise)
    }

    fn new(
        truth: Model,
        noise_std: f64,
        quantisation: f64,
        noise: ChaCha8Rng,
    ) -> Result<Self, ConfigError> {
        non_negative("sensor noise standard deviation", noise_std)?;
        non_negative("sensor quantisation step", quantisation)?;
        let t_inverse = truth.t.try_inverse().ok_or(ConfigError {
            name: "determinant of the true T",
            requirement: "non-zero",
            value: truth.t.determinant(),
        })?;
        Ok(Self {
            truth,
            t_inverse,
            noise_std,
            quantisation,
            noise,
            density_std: 0.0,
            walk_step: 0.0,
            walked: Vector3::zeros(),
        })
    }

    pub fn truth(&self) -> &Model {
        &self.truth
    }

    /// The reading `E` that the truth maps exactly onto `a`: Newton's method on
    /// `T·E + S·(E∘E) + b − a = 0`, started from the linear solution. `S` is small, so it
    /// converges to rounding in two or three steps.
    pub fn noiseless(&self, a: &Vector3<f64>) -> Vector3<f64> {
        self.noiseless_with(&self.truth, a)
    }

    /// The noiseless reading of `a` at temperature `temp`, °C (the truth's drift applied).
    pub fn noiseless_at(&self, a: &Vector3<f64>, temp: f64) -> Vector3<f64> {
        match self.truth.thermal {
            None => self.noiseless(a),
            Some(_) => self.noiseless_with(&self.truth.at(temp), a),
        }
    }

    fn noiseless_with(&self, truth: &Model, a: &Vector3<f64>) -> Vector3<f64> {
        let Model { t, s, b, .. } = truth;
        let mut e = self.t_inverse * (a - b);
        for _ in 0..8 {
            let residual = truth.apply(&e) - a;
            let jacobian = t + s * Matrix3::from_diagonal(&(2.0 * e));
            // closed-form 3×3 inverse: several times faster than an LU here
            let Some(inverse) = jacobian.try_inverse() else {
                break; // singular only for absurd readings; keep the best estimate so far
            };
            let step = inverse * residual;
            e -= step;
            if step.norm() <= 1e-15 * (1.0 + e.norm()) {
                break;
            }
        }
        e
    }

    /// One reading of the specific force `a`: noiseless reading, plus noise and the walked
    /// bias, quantised. Noise sources that are off draw nothing, so the readings of a sensor
    /// without them stay those it always gave.
    pub fn read(&mut self, a: &Vector3<f64>) -> Vector3<f64> {
        self.read_at(a, f64::NAN)
    }

    /// One reading of `a` at temperature `temp`, °C (ignored by a sensor without drift).
    pub fn read_at(&mut self, a: &Vector3<f64>, temp: f64) -> Vector3<f64> {
        let mut e = self.noiseless_at(a, temp);
        for std in [self.noise_std, self.density_std] {
            if std > 0.0 {
                for v in e.iter_mut() {
                    let z: f64 = self.noise.sample(StandardNormal);
                    *v += std * z;
                }
            }
        }
        if self.walk_step > 0.0 {
            e += self.walked;
            for w in self.walked.iter_mut() {
                let z: f64 = self.noise.sample(StandardNormal);
                *w += self.walk_step * z;
            }
        }
        if self.quantisation > 0.0 {
            e = e.map(|v| (v / self.quantisation).round() * self.quantisation);
        }
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensor(config: &SensorConfig, seed: u64) -> Sensor {
        let mut truth_rng = ChaCha8Rng::seed_from_u64(seed);
        Sensor::draw(
            config,
            100.0,
            &mut truth_rng,
            ChaCha8Rng::seed_from_u64(seed + 1),
        )
        .unwrap()
    }

    #[test]
    fn noiseless_reading_inverts_the_truth() {
        let sensor = sensor(&SensorConfig::noiseless(), 3);
        for a in [
            Vector3::new(0.0, 0.0, 9.80665),
            Vector3::new(-14.0, 3.0, 0.5),
            Vector3::new(2.0, -13.0, 11.0),
        ] {
            let e = sensor.noiseless(&a);
            // Newton converges to rounding: the residual is a few ulps of |a| ≈ 15
            assert!((sensor.truth().apply(&e) - a).norm() < 1e-9, "a = {a}");
            // and the second-order term really mattered (the inversion is not just T⁻¹)
            assert!((sensor.t_inverse * (a - sensor.truth().b) - e).norm() > 1e-4);
        }
    }

    #[test]
    fn truth_lies_within_the_configured_ranges() {
        let config = SensorConfig::default();
        for seed in 0..20 {
            let m = *sensor(&config, seed).truth();
            for r in 0..3 {
                for c in 0..3 {
                    if r == c {
                        assert!((m.t[(r, c)] - 1.0).abs() <= 0.02);
                        let s = m.s[(r, c)].abs();
                        assert!((1e-4..=5e-4).contains(&s), "S_{r}{r} = {s}");
                    } else {
                        assert!(m.t[(r, c)].abs() <= 0.01);
                        assert_eq!(m.s[(r, c)], 0.0);
                    }
                }
                assert!(m.b[r].abs() <= 0.2);
            }
        }
    }

    #[test]
    fn readings_carry_the_configured_noise_and_step() {
        let mut sensor = sensor(&SensorConfig::default(), 5);
        let a = Vector3::new(1.0, -2.0, 9.8);
        let clean = sensor.noiseless(&a);
        let n = 20_000;
        let mut sum_sq = 0.0;
        for _ in 0..n {
            let e = sensor.read(&a);
            for i in 0..3 {
                let steps = e[i] / 0.001;
                assert!(
                    (steps - steps.round()).abs() < 1e-6,
                    "not on the 1 mm/s^2 grid"
                );
                sum_sq += (e[i] - clean[i]).powi(2);
            }
        }
        // quantisation adds step²/12 ≈ 8e-8 to the 4e-4 variance; 60000 values give the
        // standard deviation to about 0.3 %, so 2 % is a wide but failing-capable bound
        let std = (sum_sq / (3 * n) as f64).sqrt();
        assert!((std - 0.02).abs() < 0.0004, "std {std}");
    }

    #[test]
    fn bad_configs_are_refused() {
        let mut truth_rng = ChaCha8Rng::seed_from_u64(0);
        let noise = || ChaCha8Rng::seed_from_u64(1);
        let bad = SensorConfig {
            noise_std: -1.0,
            ..SensorConfig::default()
        };
        let err = Sensor::draw(&bad, 100.0, &mut truth_rng, noise()).unwrap_err();
        assert_eq!(
            err.to_string(),
            "sensor noise standard deviation must be finite and >= 0, got -1"
        );
        let bad = SensorConfig {
            scale_error: 0.3,
            misalignment: 0.2,
            ..SensorConfig::default()
        };
        assert!(Sensor::draw(&bad, 100.0, &mut truth_rng, noise()).is_err());
        let singular = Model {
            t: Matrix3::zeros(),
            ..Model::identity()
        };
        assert!(Sensor::with_truth(singular, 0.0, 0.0, 1).is_err());
    }
}
