//! What a simulated run really was: the sensor's true calibration, in the calibration-file
//! layout so that an estimate can be compared with it directly, plus the run's settings and
//! when each motion happened.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::calib::model::Model;
use crate::io::calibration_file::{CalibrationFile, CalibrationFileError};

/// What happened in a motion window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MotionKind {
    /// A slide along a rail, from rest to rest.
    Slide,
    /// A turn of the fixture onto another face.
    Turn,
    /// One constant-acceleration experiment on the two-axis table.
    Constant,
    /// The table's periodically varying acceleration.
    Periodic,
}

/// A motion window `[t0, t1]` in seconds; outside such windows the sensor rests.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionTime {
    pub kind: MotionKind,
    pub t0: f64,
    pub t1: f64,
}

/// The truth of a simulated run.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    pub model: Model,
    /// Gravity used by the simulation, m/s^2.
    pub gravity: f64,
    pub noise_std: f64,
    /// White-noise density, m/s^2/√Hz, on top of `noise_std`.
    pub noise_density: f64,
    /// Bias random walk, m/s^3/√Hz.
    pub bias_walk: f64,
    pub quantisation: f64,
    /// Sample rate, Hz.
    pub rate: f64,
    pub seed: u64,
    pub motions: Vec<MotionTime>,
}

/// What every simulated run is made with besides its sensor's settings.
#[derive(Debug, Clone, Copy)]
pub struct RunSettings {
    pub gravity: f64,
    pub rate: f64,
    pub seed: u64,
}

/// The fields a truth file adds to the calibration-file layout.
#[derive(Debug, Serialize, Deserialize)]
struct Extra {
    noise_std: f64,
    // absent from truth files written before the simulator had them: zero
    #[serde(default)]
    noise_density: f64,
    #[serde(default)]
    bias_walk: f64,
    quantisation: f64,
    rate: f64,
    seed: u64,
    motions: Vec<MotionTime>,
}

#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    #[error(transparent)]
    File(#[from] CalibrationFileError),
    #[error("{path}: not a simulator truth file: {message}")]
    Fields { path: String, message: String },
}

impl Truth {
    /// The truth of a run of `sensor` drawn with `settings` (its seed), at `gravity` and
    /// `rate`, with the times of its `motions`.
    pub fn of(
        sensor: &super::sensor::Sensor,
        settings: &super::sensor::SensorConfig,
        run: RunSettings,
        motions: Vec<MotionTime>,
    ) -> Self {
        Self {
            model: *sensor.truth(),
            gravity: run.gravity,
            noise_std: settings.noise_std,
            noise_density: settings.noise_density,
            bias_walk: settings.bias_walk,
            quantisation: settings.quantisation,
            rate: run.rate,
            seed: run.seed,
            motions,
        }
    }

    /// The truth in the calibration-file layout, with the run's settings as extra keys.
    pub fn to_file(&self) -> CalibrationFile {
        let mut file = CalibrationFile::from_model(&self.model, self.gravity);
        let extra = Extra {
            noise_std: self.noise_std,
            noise_density: self.noise_density,
            bias_walk: self.bias_walk,
            quantisation: self.quantisation,
            rate: self.rate,
            seed: self.seed,
            motions: self.motions.clone(),
        };
        if let serde_json::Value::Object(map) =
            serde_json::to_value(extra).expect("numbers and strings always serialise")
        {
            file.extra = map;
        }
        file
    }

    /// Reads back a truth file.
    pub fn from_file(origin: &Path, file: &CalibrationFile) -> Result<Self, TruthError> {
        let extra: Extra = serde_json::from_value(serde_json::Value::Object(file.extra.clone()))
            .map_err(|e| TruthError::Fields {
                path: origin.display().to_string(),
                message: e.to_string(),
            })?;
        Ok(Self {
            model: file.model(),
            gravity: file.g,
            noise_std: extra.noise_std,
            noise_density: extra.noise_density,
            bias_walk: extra.bias_walk,
            quantisation: extra.quantisation,
            rate: extra.rate,
            seed: extra.seed,
            motions: extra.motions,
        })
    }

    pub fn load(path: &Path) -> Result<Self, TruthError> {
        Self::from_file(path, &CalibrationFile::load(path)?)
    }

    /// Writes the truth file atomically.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        self.to_file().save(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn round_trip() {
        let mut model = Model::identity();
        model.t[(1, 0)] = 0.004;
        model.s[(0, 0)] = -3e-4;
        model.b = Vector3::new(0.1, 0.05, -0.15);
        let truth = Truth {
            model,
            gravity: 9.81,
            noise_std: 0.02,
            noise_density: 1e-3,
            bias_walk: 2e-4,
            quantisation: 0.001,
            rate: 200.0,
            seed: u64::MAX,
            motions: vec![MotionTime {
                kind: MotionKind::Slide,
                t0: 6.0,
                t1: 8.25,
            }],
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("truth.json");
        truth.save(&path).unwrap();
        assert_eq!(Truth::load(&path).unwrap(), truth);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"kind\": \"slide\""), "{text}");

        let bare = dir.path().join("cal.json");
        CalibrationFile::from_model(&model, 9.81)
            .save(&bare)
            .unwrap();
        let err = Truth::load(&bare).unwrap_err().to_string();
        assert!(
            err.contains("cal.json: not a simulator truth file"),
            "{err}"
        );
    }
}
