//! Weighted scalar equations `h·θ = y ± sigma` over the parameter vector of a model kind
//! (docs/method.md §2, §3): slide position and velocity rows, declared-pose rows and linearised
//! gravity-magnitude rows.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::calib::detector::RestSummary;
use crate::calib::integrate::MotionRegressors;
use crate::calib::model::Model;
use crate::calib::params::Layout;

/// What an equation says, for the counts a calibration reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RowKind {
    Slide,
    Velocity,
    Pose,
    Gravity,
}

/// One scalar equation `h·θ = y` with noise standard deviation `sigma`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub kind: RowKind,
    pub h: Vec<f64>,
    pub y: f64,
    pub sigma: f64,
}

/// Noise that the sensor statistics do not show.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtraNoise {
    /// The caliper's standard deviation, m.
    pub caliper: f64,
    /// Lower bound of a rest mean's standard deviation, m/s^2 (slow drift, tilt).
    pub rest: f64,
}

impl Default for ExtraNoise {
    fn default() -> Self {
        Self {
            caliper: 1e-4,
            rest: 1e-4,
        }
    }
}

/// The temperature of a slide, °C: the mean of its two rests' (weighted by their samples),
/// NaN when either has none. A slide lasts a second or two, so its temperature is taken as
/// constant: the bias, whatever its drift, then cancels between the rest reading `E_r` and
/// the motion, and only the scale's drift is left, `ΔT·P` (docs/thermal.md).
pub fn slide_temperature(motion: &MotionRegressors) -> f64 {
    let (before, after) = (&motion.rest_before, &motion.rest_after);
    let n = (before.n + after.n).max(1) as f64;
    (before.temp * before.n as f64 + after.temp * after.n as f64) / n
}

/// Position rows `T(ΔT)·P + S·P2 = d·u` and velocity rows `T(ΔT)·V + S·V2 = 0` of a slide,
/// `dt` its temperature less `T_ref` (ignored without thermal terms).
pub fn slide_rows(
    kind: Layout,
    motion: &MotionRegressors,
    direction: &Vector3<f64>,
    distance: f64,
    extra: &ExtraNoise,
    dt: f64,
) -> Vec<Row> {
    let position = (0..3).map(|i| Row {
        kind: RowKind::Slide,
        h: kind.coefficients(i, &motion.p, &motion.p2, false, dt),
        y: distance * direction[i],
        sigma: motion.sigma_p[i].hypot(extra.caliper * direction[i]),
    });
    let velocity = (0..3).map(|i| Row {
        kind: RowKind::Velocity,
        h: kind.coefficients(i, &motion.v, &motion.v2, false, dt),
        y: 0.0,
        sigma: motion.sigma_v[i],
    });
    position.chain(velocity).collect()
}

/// The standard deviation of a rest's mean per axis.
fn mean_sigma(rest: &RestSummary, extra: &ExtraNoise) -> Vector3<f64> {
    let n = rest.n.max(1) as f64;
    rest.std.map(|s| (s / n.sqrt()).max(extra.rest))
}

/// Rows `T(ΔT)·Ē + S·(Ē∘Ē) + b(ΔT) = g·up` of a rest whose face `up` is declared, `dt` its
/// mean temperature less `T_ref`.
pub fn pose_rows(
    kind: Layout,
    rest: &RestSummary,
    up: &Vector3<f64>,
    gravity: f64,
    extra: &ExtraNoise,
    dt: f64,
) -> Vec<Row> {
    let q = rest.mean.component_mul(&rest.mean);
    let sigma = mean_sigma(rest, extra);
    (0..3)
        .map(|i| Row {
            kind: RowKind::Pose,
            h: kind.coefficients(i, &rest.mean, &q, true, dt),
            y: gravity * up[i],
            sigma: sigma[i],
        })
        .collect()
}

/// `|T·Ē + S·(Ē∘Ē) + b| = g` linearised at `at`. The model is linear in θ, so with
/// `u = a(θ₀)/|a(θ₀)|` the first-order expansion is exactly `u·a(θ) = g`. `None` when the
/// current estimate predicts no acceleration at all (no direction to linearise along).
/// A thermal model is taken at the rest's temperature, `dt` that less `T_ref`.
pub fn gravity_row(
    kind: Layout,
    rest: &RestSummary,
    gravity: f64,
    at: &Model,
    extra: &ExtraNoise,
    dt: f64,
) -> Option<Row> {
    let q = rest.mean.component_mul(&rest.mean);
    let predicted = at.apply_at(&rest.mean, rest.temp);
    let norm = predicted.norm();
    if norm.is_nan() || norm <= 1e-9 * gravity.max(1.0) {
        return None;
    }
    let u = predicted / norm;
    let mut h = vec![0.0; kind.len()];
    for i in 0..3 {
        for (acc, c) in h
            .iter_mut()
            .zip(kind.coefficients(i, &rest.mean, &q, true, dt))
        {
            *acc += u[i] * c;
        }
    }
    let sigma = mean_sigma(rest, extra);
    Some(Row {
        kind: RowKind::Gravity,
        h,
        y: gravity,
        sigma: u.component_mul(&sigma).norm(),
    })
}

/// The displacement a motion's integrals give under `model`: `T·P + S·P2`, with `T` at the
/// slide's temperature for a thermal model.
pub fn displacement(model: &Model, motion: &MotionRegressors) -> Vector3<f64> {
    let model = model.at(slide_temperature(motion));
    model.t * motion.p + model.s * motion.p2
}
