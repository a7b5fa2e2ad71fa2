//! The calibration model `a = T·E + S·(E∘E) + b` (docs/method.md §1).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Standard gravity, m/s^2: the default `g` of a calibration.
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// One reading of the sensor: time in seconds and the three axes in source units (m/s^2
/// after the source's conversion).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Reading {
    pub t: f64,
    pub a: Vector3<f64>,
}

impl Reading {
    pub fn new(t: f64, a: [f64; 3]) -> Self {
        Self {
            t,
            a: Vector3::from(a),
        }
    }
}

/// The parameters of the model. The identity calibration is `T = I, S = 0, b = 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    /// Scale factors on the diagonal, misalignment and cross-axis sensitivity off it.
    pub t: Matrix3<f64>,
    /// Second-order scale factors (diagonal unless the `full` model is used).
    pub s: Matrix3<f64>,
    /// Bias, m/s^2.
    pub b: Vector3<f64>,
}

impl Default for Model {
    fn default() -> Self {
        Self::identity()
    }
}

impl Model {
    pub fn identity() -> Self {
        Self {
            t: Matrix3::identity(),
            s: Matrix3::zeros(),
            b: Vector3::zeros(),
        }
    }

    /// The specific force for reading `e`: `T·e + S·(e∘e) + b`.
    pub fn apply(&self, e: &Vector3<f64>) -> Vector3<f64> {
        self.t * e + self.s * e.component_mul(e) + self.b
    }
}
