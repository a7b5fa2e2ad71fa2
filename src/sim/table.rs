//! The two-axis table of the paper's check: the sensor is tilted by two angles (roll about its
//! x axis, then pitch about its y axis) on a platform that spins about the vertical with the
//! sensor at a radius `r`. The table knows the specific force it applies, so every row carries
//! its reference.
//!
//! `Train` is 24 constant-acceleration experiments (gravity projected by the angles plus the
//! centripetal `ω²r`, up to 1.5 g); `Verify` varies the angles and the spin periodically.
//! The seed selects the sensor and the run selects the motion, so a network trained on one
//! run of a seed can be checked on the other. `pose_set` selects the 24 training poses: 0 is
//! the designed grid, any other value the same grid with every pose moved at random within
//! its cell, so that a network can be checked on sessions that did not share their poses.

use std::f64::consts::PI;

use nalgebra::{Rotation3, Vector3};
use rand::RngExt;

use super::sensor::{Sensor, SensorConfig};
use super::truth::{MotionKind, MotionTime, RunSettings, Truth};
use super::{duration, positive, sample_rate, ConfigError, Stream};
use crate::calib::model::STANDARD_GRAVITY;
use crate::runtime::records::Sample;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TableRun {
    /// 24 constant-acceleration experiments.
    Train,
    /// Periodically varying acceleration.
    Verify,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TableConfig {
    /// Selects the sensor's truth and the noise.
    pub seed: u64,
    /// Selects the training poses: 0 for the designed grid, others for jittered grids.
    pub pose_set: u64,
    /// Sample rate, Hz.
    pub rate: f64,
    /// m/s^2.
    pub gravity: f64,
    pub sensor: SensorConfig,
    /// Distance of the sensor from the spin axis, metres.
    pub radius: f64,
    /// Length of each constant experiment of `Train`, seconds.
    pub experiment_duration: f64,
    /// Length of the `Verify` run, seconds.
    pub verify_duration: f64,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            pose_set: 0,
            rate: 100.0,
            gravity: STANDARD_GRAVITY,
            sensor: SensorConfig::default(),
            radius: 0.2,
            experiment_duration: 8.0,
            verify_duration: 60.0,
        }
    }
}

impl TableConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        sample_rate(self.rate)?;
        positive("gravity", self.gravity)?;
        positive("table radius", self.radius)?;
        duration("experiment duration", self.experiment_duration)?;
        duration("verify duration", self.verify_duration)?;
        Ok(())
    }
}

/// A simulated table run.
#[derive(Debug, Clone, PartialEq)]
pub struct TableScenario {
    pub rows: Vec<Sample>,
    pub truth: Truth,
}

/// The table at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TableState {
    roll: f64,
    pitch: f64,
    /// ω, rad/s.
    spin_rate: f64,
    /// dω/dt, rad/s^2.
    spin_acceleration: f64,
}

impl TableState {
    /// The specific force in the sensor frame. In the platform frame (z up the spin axis,
    /// sensor on +x) the sensor accelerates towards the axis by `ω²r` and along the tangent by
    /// `ω̇r`, and the table holds it up against gravity by `g`.
    fn specific_force(&self, radius: f64, g: f64) -> Vector3<f64> {
        let platform = Vector3::new(
            -self.spin_rate * self.spin_rate * radius,
            self.spin_acceleration * radius,
            g,
        );
        let sensor_to_platform = Rotation3::from_euler_angles(self.roll, self.pitch, 0.0);
        sensor_to_platform.inverse() * platform
    }
}

/// Centripetal accelerations of the training experiments, in g; the largest makes the
/// specific force 1.5 g (`√(1.5² − 1)`).
const SPIN_LEVELS: [f64; 4] = [0.0, 0.5, 0.8, 1.118_033_988_749_895];
const ROLLS_DEG: [f64; 6] = [0.0, 60.0, 120.0, 180.0, 240.0, 300.0];
const PITCHES_DEG: [f64; 4] = [-75.0, -25.0, 25.0, 75.0];

/// The 24 training experiments: every roll with every pitch, the spin level cycling so that
/// it is not tied to either angle. A pose set other than 0 moves each pose to a random place
/// in its grid cell (roll within its 60°, pitch within the band halfway to its neighbours).
fn training_states(config: &TableConfig) -> Vec<TableState> {
    let mut jitter = super::rng(config.pose_set, Stream::TablePoses);
    let mut offset = |half_width: f64| match config.pose_set {
        0 => 0.0,
        _ => half_width * jitter.random_range(-1.0..1.0),
    };
    let mut states = Vec::with_capacity(ROLLS_DEG.len() * PITCHES_DEG.len());
    for (i, roll) in ROLLS_DEG.iter().enumerate() {
        for (j, pitch) in PITCHES_DEG.iter().enumerate() {
            let centripetal = SPIN_LEVELS[(i + j) % SPIN_LEVELS.len()] * config.gravity;
            let roll = roll + offset(30.0);
            let pitch = pitch + offset(25.0);
            states.push(TableState {
                roll: roll.to_radians(),
                pitch: pitch.to_radians(),
                spin_rate: (centripetal / config.radius).sqrt(),
                spin_acceleration: 0.0,
            });
        }
    }
    states
}

/// The verification motion at time `t`: the angles swing sinusoidally and the spin rises and
/// falls, periods chosen incommensurate so that the run visits many combinations.
fn verification_state(t: f64, config: &TableConfig) -> TableState {
    const PITCH: (f64, f64) = (60.0, 17.0); // amplitude (degrees), period (s)
    const ROLL: (f64, f64) = (80.0, 11.0);
    const SPIN_PERIOD: f64 = 23.0;
    const SPIN_PEAK: f64 = 0.8; // centripetal at the fastest, in g
    let peak_rate = (SPIN_PEAK * config.gravity / config.radius).sqrt();
    let spin_phase = 2.0 * PI * t / SPIN_PERIOD;
    TableState {
        roll: ROLL.0.to_radians() * (2.0 * PI * t / ROLL.1 + 1.0).sin(),
        pitch: PITCH.0.to_radians() * (2.0 * PI * t / PITCH.1).sin(),
        spin_rate: peak_rate * (1.0 - spin_phase.cos()) / 2.0,
        spin_acceleration: peak_rate * (PI / SPIN_PERIOD) * spin_phase.sin(),
    }
}

/// Simulates a table run of the sensor selected by `config.seed`.
pub fn table(config: &TableConfig, run: TableRun) -> Result<TableScenario, ConfigError> {
    config.validate()?;
    let noise = match run {
        TableRun::Train => Stream::TableTrainNoise,
        TableRun::Verify => Stream::TableVerifyNoise,
    };
    let mut sensor = Sensor::draw(
        &config.sensor,
        config.rate,
        &mut super::rng(config.seed, Stream::Truth),
        super::rng(config.seed, noise),
    )?;
    let mut row = |t: f64, state: TableState| {
        let reference = state.specific_force(config.radius, config.gravity);
        let a = sensor.read(&reference);
        Sample::with_reference(t, [a.x, a.y, a.z], [reference.x, reference.y, reference.z])
    };

    let (rows, motions) = match run {
        TableRun::Train => {
            let per_experiment =
                ((config.experiment_duration * config.rate).round() as usize).max(1);
            let states = training_states(config);
            let rows: Vec<Sample> = (0..states.len() * per_experiment)
                .map(|i| row(i as f64 / config.rate, states[i / per_experiment]))
                .collect();
            let motions = (0..states.len())
                .map(|k| MotionTime {
                    kind: MotionKind::Constant,
                    t0: (k * per_experiment) as f64 / config.rate,
                    t1: ((k + 1) * per_experiment - 1) as f64 / config.rate,
                })
                .collect();
            (rows, motions)
        }
        TableRun::Verify => {
            let rows: Vec<Sample> = super::sample_times(config.rate, config.verify_duration)
                .map(|t| row(t, verification_state(t, config)))
                .collect();
            let motions = vec![MotionTime {
                kind: MotionKind::Periodic,
                t0: 0.0,
                t1: rows.last().map_or(0.0, |r| r.t),
            }];
            (rows, motions)
        }
    };
    Ok(TableScenario {
        rows,
        truth: Truth::of(
            &sensor,
            &config.sensor,
            RunSettings {
                gravity: config.gravity,
                rate: config.rate,
                seed: config.seed,
            },
            motions,
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noiseless(seed: u64, run: TableRun) -> TableScenario {
        let config = TableConfig {
            seed,
            sensor: SensorConfig::noiseless(),
            ..TableConfig::default()
        };
        table(&config, run).unwrap()
    }

    /// Gravity projected by roll φ and pitch θ, written out independently of the rotation
    /// code: `g·(−sin θ, sin φ cos θ, cos φ cos θ)`.
    fn gravity_part(roll: f64, pitch: f64, g: f64) -> Vector3<f64> {
        g * Vector3::new(
            -pitch.sin(),
            roll.sin() * pitch.cos(),
            roll.cos() * pitch.cos(),
        )
    }

    #[test]
    fn training_run_is_24_constant_experiments_up_to_one_and_a_half_g() {
        let scenario = noiseless(1, TableRun::Train);
        let g = scenario.truth.gravity;
        assert_eq!(
            scenario.rows.len(),
            24 * 800,
            "24 experiments of 8 s at 100 Hz"
        );
        assert_eq!(scenario.truth.motions.len(), 24);
        let mut per_level = [0; 4];
        for (k, state) in training_states(&TableConfig::default()).iter().enumerate() {
            let expected = scenario.rows[k * 800].reference();
            let expected = Vector3::from(expected);
            for r in &scenario.rows[k * 800..(k + 1) * 800] {
                assert_eq!(
                    Vector3::from(r.reference()),
                    expected,
                    "constant within experiment"
                );
            }
            // what is left after gravity is the centripetal part: horizontal, of ω²r
            let spin = expected - gravity_part(state.roll, state.pitch, g);
            let centripetal = state.spin_rate.powi(2) * 0.2;
            assert!((spin.norm() - centripetal).abs() < 1e-12);
            assert!(spin.dot(&gravity_part(state.roll, state.pitch, g)).abs() < 1e-9);
            let level = SPIN_LEVELS
                .iter()
                .position(|c| (c * g - centripetal).abs() < 1e-9)
                .expect("a designed spin level");
            per_level[level] += 1;
            // so the magnitude is g·√(1 + c²): 1, 1.118, 1.281, 1.5 g
            let magnitude = g * (1.0 + SPIN_LEVELS[level].powi(2)).sqrt();
            assert!((expected.norm() - magnitude).abs() < 1e-9);
        }
        assert_eq!(per_level, [6, 6, 6, 6]);
        let largest = scenario
            .rows
            .iter()
            .map(|r| Vector3::from(r.reference()).norm())
            .fold(0.0, f64::max);
        assert!((largest - 1.5 * g).abs() < 1e-9, "{largest}");
    }

    #[test]
    fn readings_map_back_to_the_references() {
        for run in [TableRun::Train, TableRun::Verify] {
            let scenario = noiseless(2, run);
            for r in &scenario.rows {
                let back = scenario.truth.model.apply(&Vector3::from(r.a()));
                assert!((back - Vector3::from(r.reference())).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn verification_varies_periodically_with_tangential_spin() {
        let scenario = noiseless(3, TableRun::Verify);
        let g = scenario.truth.gravity;
        assert_eq!(scenario.rows.len(), 6000, "60 s at 100 Hz");
        let config = TableConfig::default();
        for r in scenario.rows.iter().step_by(97) {
            let s = verification_state(r.t, &config);
            // |a|² = g² + (ω²r)² + (ω̇r)²: the three parts are orthogonal in the platform
            let expected =
                (g * g + (s.spin_rate.powi(2) * 0.2).powi(2) + (s.spin_acceleration * 0.2).powi(2))
                    .sqrt();
            assert!((Vector3::from(r.reference()).norm() - expected).abs() < 1e-9);
        }
        // it really varies: each axis swings over more than 1 g
        for axis in 0..3 {
            let values = scenario.rows.iter().map(|r| r.reference()[axis]);
            let (lo, hi) = values.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
            assert!(hi - lo > g, "axis {axis}: {lo}..{hi}");
        }
    }

    #[test]
    fn one_sensor_per_seed_across_runs() {
        let config = TableConfig {
            seed: 9,
            ..TableConfig::default()
        };
        let train = table(&config, TableRun::Train).unwrap();
        let verify = table(&config, TableRun::Verify).unwrap();
        assert_eq!(train.truth.model, verify.truth.model);
        // Fields compared one by one: an unknown temperature is NaN, never equal to itself.
        let values = |s: &TableScenario| -> Vec<_> {
            let rows = s.rows.iter();
            rows.map(|r| (r.t, r.a(), r.reference())).collect()
        };
        let again = table(&config, TableRun::Train).unwrap();
        assert_eq!(values(&train), values(&again));
        assert_eq!(train.truth, again.truth);
        let other = table(&TableConfig { seed: 10, ..config }, TableRun::Train).unwrap();
        assert_ne!(train.truth.model, other.truth.model);
        // and the rail of the same seed has the same sensor too
        let rail = super::super::rail(&super::super::RailConfig {
            seed: 9,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(rail.truth.model, train.truth.model);
    }
}
