//! Calibration JSON (docs/formats.md): `{"T": [[..],[..],[..]], "S": [[..],[..],[..]], "b": [..],
//! "g": 9.80665, "std": {...}, "equations": {...}, ...}` meaning `a = T·E + S·(E∘E) + b`,
//! row-major. Written atomically, so a reader never sees half a file.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::calib::model::{Model, STANDARD_GRAVITY};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    #[serde(rename = "T")]
    pub t: [[f64; 3]; 3],
    #[serde(rename = "S")]
    pub s: [[f64; 3]; 3],
    pub b: [f64; 3],
    #[serde(default = "standard_gravity")]
    pub g: f64,
    /// Per-parameter standard deviations, in the layout of `T`, `S`, `b`.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub std: serde_json::Value,
    /// What the estimate rests on: counts of equations by kind, rejected ones, ...
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub equations: serde_json::Value,
    /// Anything else the writer adds (observability, model kind, ...), kept on rewrite.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn standard_gravity() -> f64 {
    STANDARD_GRAVITY
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}:{column}: {message}")]
    Parse {
        path: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{path}: `{key}` is not finite")]
    NotFinite { path: String, key: &'static str },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)]])
}

fn matrix(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| rows[r][c])
}

impl CalibrationFile {
    pub fn from_model(model: &Model, g: f64) -> Self {
        Self {
            t: rows(&model.t),
            s: rows(&model.s),
            b: [model.b.x, model.b.y, model.b.z],
            g,
            std: serde_json::Value::Null,
            equations: serde_json::Value::Null,
            extra: Default::default(),
        }
    }

    pub fn model(&self) -> Model {
        Model {
            t: matrix(&self.t),
            s: matrix(&self.s),
            b: Vector3::from(self.b),
        }
    }

    /// Parses a calibration from JSON text; `origin` names the file in errors.
    pub fn parse(origin: &Path, text: &str) -> Result<Self, CalibrationFileError> {
        let path = origin.display().to_string();
        let file: Self = serde_json::from_str(text).map_err(|e| CalibrationFileError::Parse {
            path: path.clone(),
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        })?;
        let finite = |values: &[f64]| values.iter().all(|v| v.is_finite());
        if !finite(file.t.as_flattened()) {
            return Err(CalibrationFileError::NotFinite { path, key: "T" });
        }
        if !finite(file.s.as_flattened()) {
            return Err(CalibrationFileError::NotFinite { path, key: "S" });
        }
        if !finite(&file.b) {
            return Err(CalibrationFileError::NotFinite { path, key: "b" });
        }
        if !(file.g.is_finite() && file.g > 0.0) {
            return Err(CalibrationFileError::NotFinite { path, key: "g" });
        }
        Ok(file)
    }

    pub fn load(path: &Path) -> Result<Self, CalibrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(path, &text)
    }

    /// Writes the file atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        let mut text = serde_json::to_string_pretty(self).expect("calibration serialises");
        text.push('\n');
        crate::io::atomic::write(path, text.as_bytes()).map_err(|source| {
            CalibrationFileError::Write {
                path: path.display().to_string(),
                source,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let mut model = Model::identity();
        model.t[(0, 1)] = 0.01;
        model.s[(2, 2)] = 1e-4;
        model.b = Vector3::new(0.1, -0.2, 0.3);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cal.json");
        CalibrationFile::from_model(&model, 9.81)
            .save(&path)
            .unwrap();
        let back = CalibrationFile::load(&path).unwrap();
        assert_eq!(back.model(), model);
        assert_eq!(back.g, 9.81);

        let err = CalibrationFile::parse(Path::new("c.json"), "{\"T\": [[1,0,0]],\n \"S\": 3}")
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("c.json:1:"), "{err}");
    }
}
