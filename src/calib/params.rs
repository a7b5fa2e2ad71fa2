//! The parameter vector θ = [T (row-major), S (as the model kind allows), b, then the thermal
//! terms the layout fits: the scale slopes, the bias slopes, the bias curvatures] and its
//! prior.

use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::calib::model::{Drift, Model};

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
            thermal: None,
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

/// Which temperature terms the estimator fits (docs/thermal.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Thermal {
    /// None: the calibration holds at one temperature.
    #[default]
    None,
    /// Scale factors (the diagonal of `T`) and bias linear in `ΔT`: 6 more parameters.
    Linear,
    /// Scale factors linear, bias quadratic in `ΔT`: 9 more parameters.
    Quadratic,
}

impl Thermal {
    /// The terms `drift` has: quadratic when it has a curvature, else linear.
    pub fn of(drift: &Drift) -> Self {
        match drift.bias2 == Vector3::zeros() {
            true => Thermal::Linear,
            false => Thermal::Quadratic,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Thermal::None => "none",
            Thermal::Linear => "linear",
            Thermal::Quadratic => "quadratic",
        }
    }

    /// The number of thermal parameters.
    #[allow(clippy::len_without_is_empty)] // `None` is the empty one, and says so
    pub fn len(self) -> usize {
        match self {
            Thermal::None => 0,
            Thermal::Linear => 6,
            Thermal::Quadratic => 9,
        }
    }

    pub fn is_none(self) -> bool {
        self == Thermal::None
    }
}

impl fmt::Display for Thermal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Thermal {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Thermal::None),
            "linear" => Ok(Thermal::Linear),
            "quadratic" => Ok(Thermal::Quadratic),
            other => Err(format!(
                "`{other}` is not a thermal model: expected none, linear or quadratic"
            )),
        }
    }
}

/// The whole parameter vector: a model kind's θ, then the thermal terms. With
/// `Thermal::None` it is the kind's θ exactly, index for index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Layout {
    pub kind: ModelKind,
    #[serde(default)]
    pub thermal: Thermal,
}

impl From<ModelKind> for Layout {
    fn from(kind: ModelKind) -> Self {
        Self {
            kind,
            thermal: Thermal::None,
        }
    }
}

impl fmt::Display for Layout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.thermal {
            Thermal::None => write!(f, "{}", self.kind),
            thermal => write!(f, "{} (thermal {thermal})", self.kind),
        }
    }
}

impl Layout {
    pub fn new(kind: ModelKind, thermal: Thermal) -> Self {
        Self { kind, thermal }
    }

    #[allow(clippy::len_without_is_empty)] // never empty: T and b are always fitted
    pub fn len(self) -> usize {
        self.kind.len() + self.thermal.len()
    }

    /// Where the slope of `T[axis][axis]` with temperature lives in θ, if fitted.
    pub fn scale_slope_index(self, axis: usize) -> Option<usize> {
        (!self.thermal.is_none()).then(|| self.kind.len() + axis)
    }

    /// Where the slope of `b[axis]` with temperature lives in θ, if fitted.
    pub fn bias_slope_index(self, axis: usize) -> Option<usize> {
        (!self.thermal.is_none()).then(|| self.kind.len() + 3 + axis)
    }

    /// Where the curvature of `b[axis]` in temperature lives in θ, if fitted.
    pub fn bias_curvature_index(self, axis: usize) -> Option<usize> {
        (self.thermal == Thermal::Quadratic).then(|| self.kind.len() + 6 + axis)
    }

    /// Where thermal term `k` lives in θ, if fitted, the terms numbered as the calibration
    /// record's `thermal_unobservable` bits: 0..2 the scale slopes, 3..5 the bias slopes,
    /// 6..8 the bias curvatures, x, y, z in each.
    pub fn thermal_term_index(self, k: usize) -> Option<usize> {
        let axis = k % 3;
        match k / 3 {
            0 => self.scale_slope_index(axis),
            1 => self.bias_slope_index(axis),
            2 => self.bias_curvature_index(axis),
            _ => None,
        }
    }

    /// Whether θ index `i` is a thermal term.
    pub fn is_thermal(self, i: usize) -> bool {
        i >= self.kind.len() && i < self.len()
    }

    /// θ of a model (terms this layout does not fit are left out).
    pub fn theta(self, model: &Model) -> Vec<f64> {
        let mut theta = self.kind.theta(model);
        theta.resize(self.len(), 0.0);
        let drift = model.thermal.unwrap_or_default();
        for axis in 0..3 {
            let slots = [
                (self.scale_slope_index(axis), drift.scale[axis]),
                (self.bias_slope_index(axis), drift.bias[axis]),
                (self.bias_curvature_index(axis), drift.bias2[axis]),
            ];
            for (index, value) in slots {
                if let Some(i) = index {
                    theta[i] = value;
                }
            }
        }
        theta
    }

    /// The model of θ, its thermal terms about `t_ref` (°C) when the layout fits them.
    pub fn model(self, theta: &[f64], t_ref: f64) -> Model {
        let mut model = self.kind.model(theta);
        if !self.thermal.is_none() {
            let value = |index: Option<usize>| index.map_or(0.0, |i| theta[i]);
            model.thermal = Some(Drift {
                t_ref,
                scale: Vector3::from_fn(|r, _| value(self.scale_slope_index(r))),
                bias: Vector3::from_fn(|r, _| value(self.bias_slope_index(r))),
                bias2: Vector3::from_fn(|r, _| value(self.bias_curvature_index(r))),
            });
        }
        model
    }

    /// Parameter names in θ order: the kind's, then `dT_xx` (scale slope), `db_x` (bias
    /// slope), `d2b_x` (bias curvature).
    pub fn names(self) -> Vec<String> {
        let mut names = self.kind.names();
        names.resize(self.len(), String::new());
        for (r, axis) in AXES.iter().enumerate() {
            if let Some(i) = self.scale_slope_index(r) {
                names[i] = format!("dT_{axis}{axis}");
            }
            if let Some(i) = self.bias_slope_index(r) {
                names[i] = format!("db_{axis}");
            }
            if let Some(i) = self.bias_curvature_index(r) {
                names[i] = format!("d2b_{axis}");
            }
        }
        names
    }

    /// The coefficients of component `row` of `T(ΔT)·e + S·q (+ b(ΔT) if with_bias)` in θ,
    /// at `dt = temp − T_ref` (ignored without thermal terms).
    pub fn coefficients(
        self,
        row: usize,
        e: &Vector3<f64>,
        q: &Vector3<f64>,
        with_bias: bool,
        dt: f64,
    ) -> Vec<f64> {
        let mut h = self.kind.coefficients(row, e, q, with_bias);
        if self.thermal.is_none() {
            return h;
        }
        h.resize(self.len(), 0.0);
        if let Some(i) = self.scale_slope_index(row) {
            h[i] = e[row] * dt;
        }
        if with_bias {
            if let Some(i) = self.bias_slope_index(row) {
                h[i] = dt;
            }
            if let Some(i) = self.bias_curvature_index(row) {
                h[i] = dt * dt;
            }
        }
        h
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
    /// 1/°C: a scale drift of 0.1 %/°C, several times what MEMS datasheets give (0.01–0.03).
    #[serde(default = "default_scale_slope_std")]
    pub scale_slope_std: f64,
    /// m/s^2/°C: 2 mg/°C, several times a MEMS datasheet's bias drift (0.1–0.6 mg/°C).
    #[serde(default = "default_bias_slope_std")]
    pub bias_slope_std: f64,
    /// m/s^2/°C²: 0.1 mg/°C², a curvature of 0.04 m/s^2 over ±20 °C.
    #[serde(default = "default_bias_curvature_std")]
    pub bias_curvature_std: f64,
}

fn default_scale_slope_std() -> f64 {
    1e-3
}

fn default_bias_slope_std() -> f64 {
    0.02
}

fn default_bias_curvature_std() -> f64 {
    1e-3
}

impl Default for Prior {
    fn default() -> Self {
        Self {
            t_std: 0.1,
            s_std: 3e-4,
            b_std: 1.0,
            scale_slope_std: default_scale_slope_std(),
            bias_slope_std: default_bias_slope_std(),
            bias_curvature_std: default_bias_curvature_std(),
        }
    }
}

impl Prior {
    /// The prior mean: the identity calibration, without drift.
    pub fn mean(&self, layout: impl Into<Layout>) -> Vec<f64> {
        layout.into().theta(&Model::identity())
    }

    /// The prior standard deviation of every parameter, in θ order.
    pub fn std(&self, layout: impl Into<Layout>) -> Vec<f64> {
        let layout = layout.into();
        let kind = layout.kind;
        let mut std = vec![self.t_std; layout.len()];
        for r in 0..3 {
            for c in 0..3 {
                if let Some(i) = kind.s_index(r, c) {
                    std[i] = self.s_std;
                }
            }
            std[kind.b_index(r)] = self.b_std;
            let thermal = [
                (layout.scale_slope_index(r), self.scale_slope_std),
                (layout.bias_slope_index(r), self.bias_slope_std),
                (layout.bias_curvature_index(r), self.bias_curvature_std),
            ];
            for (index, value) in thermal {
                if let Some(i) = index {
                    std[i] = value;
                }
            }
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

    /// The record's thermal bits, its column names and θ agree on the order of the terms.
    #[test]
    fn thermal_terms_are_numbered_as_the_record_names_them() {
        let names = crate::runtime::records::THERMAL_NAMES;
        let layout = Layout::new(ModelKind::Full, Thermal::Quadratic);
        for (k, name) in names.iter().enumerate() {
            let i = layout.thermal_term_index(k).unwrap();
            assert_eq!(layout.names()[i], *name);
        }
        let linear = Layout::new(ModelKind::Quadratic, Thermal::Linear);
        assert!((0..6).all(|k| linear.thermal_term_index(k).is_some()));
        assert!((6..9).all(|k| linear.thermal_term_index(k).is_none()));
    }

    #[test]
    fn thermal_coefficients_reproduce_the_model_at_its_temperature() {
        let mut model = Model::identity();
        model.t[(1, 0)] = 0.03;
        model.b = Vector3::new(0.5, 0.0, -0.1);
        model.thermal = Some(Drift {
            t_ref: 20.0,
            scale: Vector3::new(1e-4, -2e-4, 3e-4),
            bias: Vector3::new(4e-3, -5e-3, 6e-3),
            bias2: Vector3::new(1e-5, 0.0, -2e-5),
        });
        let e = Vector3::new(1.0, -2.0, 9.0);
        for thermal in [Thermal::Linear, Thermal::Quadratic] {
            let layout = Layout::new(ModelKind::Quadratic, thermal);
            let theta = layout.theta(&model);
            assert_eq!(theta.len(), 15 + thermal.len());
            let back = layout.model(&theta, 20.0);
            let mut expected = model;
            if thermal == Thermal::Linear {
                expected.thermal.as_mut().unwrap().bias2 = Vector3::zeros();
            }
            assert_eq!(back, expected);
            let a = back.apply_at(&e, 33.0);
            for row in 0..3 {
                let h = layout.coefficients(row, &e, &e.component_mul(&e), true, 13.0);
                let value: f64 = h.iter().zip(&theta).map(|(h, t)| h * t).sum();
                assert!(
                    (value - a[row]).abs() < 1e-12,
                    "{thermal}: {value} vs {}",
                    a[row]
                );
            }
            let mut names = layout.names();
            names.sort();
            names.dedup();
            assert_eq!(names.len(), layout.len());
        }
        // Without thermal terms the layout is the kind's, index for index.
        let plain = Layout::from(ModelKind::Full);
        assert_eq!(plain.names(), ModelKind::Full.names());
        assert_eq!(
            Prior::default().std(plain),
            Prior::default().std(ModelKind::Full)
        );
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
