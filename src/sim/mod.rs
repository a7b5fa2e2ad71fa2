//! The simulator: a sensor with a known true calibration, slid along the rail and tumbled
//! (`rail`), tilted and spun on a two-axis table (`table`), or left at rest (`rest`). Everything is drawn from one
//! seed, so a run can be repeated exactly and its result checked against the truth.

mod profile;
pub mod rail;
pub mod rest;
pub mod sensor;
pub mod table;
pub mod thermal;
pub mod truth;

pub use rail::{rail, Axis, RailConfig, Scenario};
pub use rest::{rest, RestConfig, RestScenario};
pub use sensor::{Sensor, SensorConfig};
pub use table::{table, TableConfig, TableRun, TableScenario};
pub use thermal::{DriftConfig, Profile, CHAMBER_RATE, WARM_UP_TAU};
pub use truth::{MotionKind, MotionTime, Truth, TruthError};

use rand::rngs::ChaCha8Rng;
use rand::SeedableRng;

/// A configuration value the simulator cannot work with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{name} must be {requirement}, got {value}")]
pub struct ConfigError {
    pub name: &'static str,
    pub requirement: &'static str,
    pub value: f64,
}

fn positive(name: &'static str, value: f64) -> Result<(), ConfigError> {
    require(name, value, "finite and > 0", value > 0.0)
}

fn non_negative(name: &'static str, value: f64) -> Result<(), ConfigError> {
    require(name, value, "finite and >= 0", value >= 0.0)
}

/// The run lengths and rates allowed: generous for any experiment, small enough that a typo
/// cannot ask for more memory than the machine has.
const MAX_RATE: f64 = 100_000.0;
const MAX_DURATION: f64 = 3600.0;

fn sample_rate(value: f64) -> Result<(), ConfigError> {
    let holds = value > 0.0 && value <= MAX_RATE;
    require("sample rate", value, "finite, > 0 and <= 100000 Hz", holds)
}

fn duration(name: &'static str, value: f64) -> Result<(), ConfigError> {
    let holds = value > 0.0 && value <= MAX_DURATION;
    require(name, value, "finite, > 0 and <= 3600 s", holds)
}

fn require(
    name: &'static str,
    value: f64,
    requirement: &'static str,
    holds: bool,
) -> Result<(), ConfigError> {
    if value.is_finite() && holds {
        Ok(())
    } else {
        Err(ConfigError {
            name,
            requirement,
            value,
        })
    }
}

/// Independent random streams of one seed: the sensor's truth does not depend on the motion
/// or the run, so table-train and table-verify of one seed see the same sensor.
#[derive(Debug, Clone, Copy)]
enum Stream {
    Truth = 0,
    RailMotion = 1,
    RailNoise = 2,
    TableTrainNoise = 3,
    TableVerifyNoise = 4,
    TablePoses = 5,
    RestNoise = 6,
}

fn rng(seed: u64, stream: Stream) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream as u64);
    rng
}

/// Sample times `0, 1/rate, 2/rate, ...` over `[0, duration)`, computed from the index so
/// that long runs do not drift.
fn sample_times(rate: f64, duration: f64) -> impl Iterator<Item = f64> {
    let count = (duration * rate).round() as usize;
    (0..count).map(move |k| k as f64 / rate)
}
