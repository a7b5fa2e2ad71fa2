//! A static recording: the sensor left at rest with one face up, as for its noise figures
//! (docs/noise.md). Its truth carries the noise density and bias random walk it was given.

use nalgebra::Vector3;

use super::sensor::{Sensor, SensorConfig};
use super::truth::{RunSettings, Truth};
use super::{duration, positive, sample_rate, ConfigError, Stream};
use crate::calib::model::{Reading, STANDARD_GRAVITY};

#[derive(Debug, Clone, PartialEq)]
pub struct RestConfig {
    /// Selects the sensor's truth and the noise.
    pub seed: u64,
    /// Sample rate, Hz.
    pub rate: f64,
    /// Length of the recording, s.
    pub duration: f64,
    /// m/s^2, felt on +z.
    pub gravity: f64,
    pub sensor: SensorConfig,
}

impl Default for RestConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            rate: 100.0,
            duration: 3600.0,
            gravity: STANDARD_GRAVITY,
            sensor: SensorConfig::default(),
        }
    }
}

/// A simulated static recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RestScenario {
    pub readings: Vec<Reading>,
    pub truth: Truth,
}

/// Simulates the sensor of `config.seed` resting `+z` up for `config.duration` seconds.
pub fn rest(config: &RestConfig) -> Result<RestScenario, ConfigError> {
    sample_rate(config.rate)?;
    duration("recording duration", config.duration)?;
    positive("gravity", config.gravity)?;
    let mut sensor = Sensor::draw(
        &config.sensor,
        config.rate,
        &mut super::rng(config.seed, Stream::Truth),
        super::rng(config.seed, Stream::RestNoise),
    )?;
    let up = Vector3::new(0.0, 0.0, config.gravity);
    let readings = super::sample_times(config.rate, config.duration)
        .map(|t| Reading {
            t,
            a: sensor.read(&up),
            temp: f64::NAN,
        })
        .collect();
    Ok(RestScenario {
        readings,
        truth: Truth::of(
            &sensor,
            &config.sensor,
            RunSettings {
                gravity: config.gravity,
                rate: config.rate,
                seed: config.seed,
            },
            Vec::new(),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(noise_density: f64, bias_walk: f64) -> RestConfig {
        RestConfig {
            seed: 7,
            duration: 600.0,
            sensor: SensorConfig {
                noise_std: 0.0,
                quantisation: 0.0,
                noise_density,
                bias_walk,
                ..SensorConfig::default()
            },
            ..RestConfig::default()
        }
    }

    /// White noise of density N has a per-sample spread N·√rate; the walk's steps add up
    /// to a spread that grows as K·√t.
    #[test]
    fn density_and_walk_have_their_per_sample_sizes() {
        let white = rest(&config(2e-3, 0.0)).unwrap();
        let mean = white.readings.iter().map(|r| r.a.x).sum::<f64>() / 60_000.0;
        let var = white
            .readings
            .iter()
            .map(|r| (r.a.x - mean).powi(2))
            .sum::<f64>()
            / 60_000.0;
        // 60 000 samples give the spread to 0.3 %
        assert!(
            (var.sqrt() / (2e-3 * 10.0) - 1.0).abs() < 0.02,
            "{}",
            var.sqrt()
        );

        let walk = rest(&config(0.0, 1e-3)).unwrap();
        let steps: Vec<f64> = walk
            .readings
            .windows(2)
            .map(|w| w[1].a.y - w[0].a.y)
            .collect();
        let step_var = steps.iter().map(|s| s * s).sum::<f64>() / steps.len() as f64;
        assert!(
            (step_var.sqrt() / (1e-3 / 10.0) - 1.0).abs() < 0.02,
            "{}",
            step_var.sqrt()
        );
        assert_eq!(walk.truth.bias_walk, 1e-3);
        assert!(walk.truth.motions.is_empty());
    }

    #[test]
    fn off_by_default_and_refused_when_negative() {
        assert_eq!(SensorConfig::default().noise_density, 0.0);
        assert_eq!(SensorConfig::default().bias_walk, 0.0);
        let err = rest(&config(-1.0, 0.0)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "sensor noise density must be finite and >= 0, got -1"
        );
        let long = RestConfig {
            duration: 7200.0,
            ..RestConfig::default()
        };
        assert!(rest(&long).is_err());
    }
}
