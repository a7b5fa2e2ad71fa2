//! The calibration model `a = T·E + S·(E∘E) + b` (docs/method.md §1), and its thermal form
//! `a = T(ΔT)·E + S·(E∘E) + b(ΔT)` with `ΔT = temp − T_ref` (docs/thermal.md).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Standard gravity, m/s^2: the default `g` of a calibration.
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// One reading of the sensor: time in seconds, the three axes in source units (m/s^2
/// after the source's conversion) and the temperature, °C (NaN when the source has none).
/// Two readings of unknown temperature are equal if the rest is.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Reading {
    pub t: f64,
    pub a: Vector3<f64>,
    // absent from states saved before readings carried it: unknown
    #[serde(default = "unknown_temperature", with = "nan_as_null")]
    pub temp: f64,
}

/// The temperature of a reading whose source gives none.
pub fn unknown_temperature() -> f64 {
    f64::NAN
}

/// Whether two temperatures are the same, an unknown one (NaN) the same as another.
pub fn same_temperature(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

impl PartialEq for Reading {
    fn eq(&self, other: &Self) -> bool {
        self.t == other.t && self.a == other.a && same_temperature(self.temp, other.temp)
    }
}

/// A temperature that may be unknown, kept in JSON state as `null` (JSON has no NaN).
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        match value.is_finite() {
            // As an Option throughout: a binary form (the checkpoints') tags it.
            true => serializer.serialize_some(value),
            false => serializer.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NAN))
    }
}

impl Reading {
    pub fn new(t: f64, a: [f64; 3]) -> Self {
        Self::with_temp(t, a, f64::NAN)
    }

    pub fn with_temp(t: f64, a: [f64; 3], temp: f64) -> Self {
        Self {
            t,
            a: Vector3::from(a),
            temp,
        }
    }
}

/// How the calibration moves with temperature: `T_ii(ΔT) = T_ii + scale_i·ΔT` and
/// `b_i(ΔT) = b_i + bias_i·ΔT + bias2_i·ΔT²`, with `ΔT = temp − t_ref`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Drift {
    /// The temperature `T`, `S` and `b` hold at, °C.
    pub t_ref: f64,
    /// Slope of each scale factor (the diagonal of `T`), 1/°C.
    pub scale: Vector3<f64>,
    /// Slope of the bias, m/s^2/°C.
    pub bias: Vector3<f64>,
    /// Curvature of the bias, m/s^2/°C² (zero for a linear thermal model).
    pub bias2: Vector3<f64>,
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
    /// How `T` and `b` move with temperature; `None`: they do not (the model of the paper).
    pub thermal: Option<Drift>,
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
            thermal: None,
        }
    }

    /// The specific force for reading `e`: `T·e + S·(e∘e) + b`, at `T_ref` for a thermal
    /// model.
    #[inline]
    pub fn apply(&self, e: &Vector3<f64>) -> Vector3<f64> {
        self.t * e + self.s * e.component_mul(e) + self.b
    }

    /// The model at temperature `temp`, °C, without drift: itself when it has none.
    /// A thermal model at an unknown temperature (NaN) gives NaN everywhere.
    #[inline]
    pub fn at(&self, temp: f64) -> Model {
        let Some(drift) = self.thermal else {
            return *self;
        };
        let dt = temp - drift.t_ref;
        let mut t = self.t;
        for i in 0..3 {
            t[(i, i)] += drift.scale[i] * dt;
        }
        Model {
            t,
            s: self.s,
            b: self.b + drift.bias * dt + drift.bias2 * (dt * dt),
            thermal: None,
        }
    }

    /// The specific force for reading `e` taken at `temp`, °C.
    pub fn apply_at(&self, e: &Vector3<f64>, temp: f64) -> Vector3<f64> {
        match self.thermal {
            None => self.apply(e),
            Some(_) => self.at(temp).apply(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drift_moves_the_scale_diagonal_and_the_bias() {
        let mut model = Model::identity();
        model.b = Vector3::new(0.1, 0.0, -0.1);
        let e = Vector3::new(1.0, 2.0, 9.0);
        assert_eq!(model.apply_at(&e, f64::NAN), model.apply(&e));
        model.thermal = Some(Drift {
            t_ref: 25.0,
            scale: Vector3::new(1e-4, 0.0, -2e-4),
            bias: Vector3::new(0.005, -0.002, 0.0),
            bias2: Vector3::new(0.0, 0.0, 1e-4),
        });
        assert_eq!(model.apply_at(&e, 25.0), model.apply(&e));
        let a = model.apply_at(&e, 35.0);
        let expected = Vector3::new(
            (1.0 + 1e-3) * 1.0 + 0.1 + 0.05,
            2.0 - 0.02,
            (1.0 - 2e-3) * 9.0 - 0.1 + 1e-2,
        );
        assert!((a - expected).norm() < 1e-12, "{a} vs {expected}");
        assert!(model.apply_at(&e, f64::NAN).iter().all(|v| v.is_nan()));
    }
}
