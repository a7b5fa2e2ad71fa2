//! The parameter vector θ = [T (row-major), S (as the model kind allows), b] and its prior.

use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::calib::model::Model;

const AXES: [&str; 3] = ["x", "y", "z"];

/// Which second-order terms the estimator fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// `T` and `b`: 12 parameters.
    Linear,
    /// `T`, diagonal `S` and `b`: 15 parameters.
    #[default]
    Quadratic,
    /// `T`, full `S` and `b`: 21 parameters.
    Full,
}

impl ModelKind {
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Linear => "linear",
            ModelKind::Quadratic => "quadratic",
            ModelKind::Full => "full",
        }
    }

    /// The number of parameters.
    #[allow(clippy::len_without_is_empty)] // never empty: T and b are always fitted
    pub fn len(self) -> usize {
        9 + self.s_len() + 3
    }

    fn s_len(self) -> usize {
        match self {
            ModelKind::Linear => 0,
            ModelKind::Quadratic => 3,
            ModelKind::Full => 9,
        }
    }

    pub fn t_index(self, row: usize, col: usize) -> usize {
        3 * row + col
    }

    /// Where `S[row][col]` lives in θ, if this kind fits it.
    pub fn s_index(self, row: usize, col: usize) -> Option<usize> {
        match self {
            ModelKind::Linear => None,
            ModelKind::Quadratic => (row == col).then_some(9 + row),
            ModelKind::Full => Some(9 + 3 * row + col),
        }
    }

    pub fn b_index(self, row: usize) -> usize {
        9 + self.s_len() + row
    }

    /// θ of a model (terms this kind does not fit are left out).
    pub fn theta(self, model: &Model) -> Vec<f64> {
        let mut theta = vec![0.0; self.len()];
        for r in 0..3 {
            for c in 0..3 {
                theta[self.t_index(r, c)] = model.t[(r, c)];
                if let Some(i) = self.s_index(r, c) {
                    theta[i] = model.s[(r, c)];
                }
            }
            theta[self.b_index(r)] = model.b[r];
        }
        theta
    }

    /// The model of θ (terms this kind does not fit are zero).
    pub fn model(self, theta: &[f64]) -> Model {
        let s = Matrix3::from_fn(|r, c| self.s_index(r, c).map_or(0.0, |i| theta[i]));
        Model {
            t: Matrix3::from_fn(|r, c| theta[self.t_index(r, c)]),
            s,
            b: Vector3::from_fn(|r, _| theta[self.b_index(r)]),
        }
    }

    /// Parameter names in θ order: `T_xy`, `S_zz`, `b_x`, ...
    pub fn names(self) -> Vec<String> {
        let mut names = vec![String::new(); self.len()];
        for r in 0..3 {
            for c in 0..3 {
                names[self.t_index(r, c)] = format!("T_{}{}", AXES[r], AXES[c]);
                if let Some(i) = self.s_index(r, c) {
                    names[i] = format!("S_{}{}", AXES[r], AXES[c]);
                }
            }
            names[self.b_index(r)] = format!("b_{}", AXES[r]);
        }
        names
    }

    /// The coefficients of component `row` of `T·e + S·q (+ b if with_bias)` in θ: the
    /// building block of every equation.
    pub fn coefficients(
        self,
        row: usize,
        e: &Vector3<f64>,
        q: &Vector3<f64>,
        with_bias: bool,
    ) -> Vec<f64> {
        let mut h = vec![0.0; self.len()];
        for c in 0..3 {
            h[self.t_index(row, c)] = e[c];
            if let Some(i) = self.s_index(row, c) {
                h[i] = q[c];
            }
        }
        if with_bias {
            h[self.b_index(row)] = 1.0;
        }
        h
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ModelKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "linear" => Ok(ModelKind::Linear),
            "quadratic" => Ok(ModelKind::Quadratic),
            "full" => Ok(ModelKind::Full),
            other => Err(format!(
                "`{other}` is not a model: expected linear, quadratic or full"
            )),
        }
    }
}

/// The prior: centred on the identity calibration, with one standard deviation per group.
/// The second-order prior is tight on purpose: where the data cannot separate `S` from `T`
/// and `b` (rail slides alone), `S` stays near zero instead of soaking up noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// Dimensionless: scale errors and misalignments of a few percent are common.
    pub t_std: f64,
    /// 1/(m/s^2). One standard deviation of 3e-4 is a nonlinearity of about 0.5 % of full
    /// scale on a ±2 g part (0.1 m/s² at 19.6 m/s²), the order MEMS datasheets give; wider,
    /// rail slides alone let `S` soak up noise and end a few percent worse than a linear fit.
    pub s_std: f64,
    /// m/s^2.
    pub b_std: f64,
}

impl Default for Prior {
    fn default() -> Self {
        Self {
            t_std: 0.1,
            s_std: 3e-4,
            b_std: 1.0,
        }
    }
}

impl Prior {
    /// The prior mean: the identity calibration.
    pub fn mean(&self, kind: ModelKind) -> Vec<f64> {
        kind.theta(&Model::identity())
    }

    /// The prior standard deviation of every parameter, in θ order.
    pub fn std(&self, kind: ModelKind) -> Vec<f64> {
        let mut std = vec![self.t_std; kind.len()];
        for r in 0..3 {
            for c in 0..3 {
                if let Some(i) = kind.s_index(r, c) {
                    std[i] = self.s_std;
                }
            }
            std[kind.b_index(r)] = self.b_std;
        }
        std
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn theta_round_trips_and_names_are_unique() {
        let mut model = Model::identity();
        model.t[(0, 2)] = 0.02;
        model.s = Matrix3::from_fn(|r, c| (r * 3 + c) as f64 * 1e-4);
        model.b = Vector3::new(0.1, -0.2, 0.3);
        for kind in [ModelKind::Linear, ModelKind::Quadratic, ModelKind::Full] {
            let back = kind.model(&kind.theta(&model));
            assert_eq!(back.t, model.t);
            assert_eq!(back.b, model.b);
            for r in 0..3 {
                for c in 0..3 {
                    let expected = kind.s_index(r, c).map_or(0.0, |_| model.s[(r, c)]);
                    assert_eq!(back.s[(r, c)], expected);
                }
            }
            let mut names = kind.names();
            names.sort();
            names.dedup();
            assert_eq!(names.len(), kind.len());
        }
    }

    #[test]
    fn coefficients_reproduce_the_model() {
        let kind = ModelKind::Full;
        let mut model = Model::identity();
        model.t[(1, 0)] = 0.03;
        model.s[(2, 1)] = 2e-4;
        model.b = Vector3::new(0.5, 0.0, -0.1);
        let theta = kind.theta(&model);
        let e = Vector3::new(1.0, -2.0, 9.0);
        let a = model.apply(&e);
        for row in 0..3 {
            let h = kind.coefficients(row, &e, &e.component_mul(&e), true);
            let value: f64 = h.iter().zip(&theta).map(|(h, t)| h * t).sum();
            assert!((value - a[row]).abs() < 1e-12);
        }
    }
}
