//! Accuracy figures in the layout of the paper's Table 1: per-axis MSE and the correlation
//! coefficient between corrected readings and the reference.
//!
//! The paper's R is the correlation coefficient of the network's output with its target,
//! Pearson's r; it is given here per axis (n pairs each) and over the three axes pooled (3·n
//! pairs), the paper's single figure. Pooled over axes it is dominated by how the reference
//! varies between axes; the per-axis figures, and the MSE, are the sharper ones.

use std::fmt::Write as _;

use nalgebra::Vector3;

use super::network::Network;
use crate::calib::model::Model;
use crate::runtime::records::Sample;

/// The paper's Table 1: MSE of X, Y, Z and the correlation coefficient.
pub const PAPER_TABLE1: Metrics = Metrics {
    mse: [0.00145, 0.00576, 0.0315],
    correlation: 0.979,
    axis_correlation: [f64::NAN; 3],
    samples: 0,
};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metrics {
    /// Mean squared error per axis, (m/s^2)^2.
    pub mse: [f64; 3],
    /// Pearson's r over all axes pooled; NaN when either side is constant.
    pub correlation: f64,
    /// Pearson's r of each axis; NaN when either side is constant (or not known).
    pub axis_correlation: [f64; 3],
    pub samples: usize,
}

impl Metrics {
    /// Compares `predicted` with `reference`, sample by sample (the shorter length counts).
    pub fn of(predicted: &[[f64; 3]], reference: &[[f64; 3]]) -> Self {
        let samples = predicted.len().min(reference.len());
        let n = samples.max(1) as f64;
        let pairs = || {
            predicted
                .iter()
                .zip(reference)
                .flat_map(|(p, r)| p.iter().zip(r))
        };
        let mut mse = [0.0; 3];
        for (p, r) in predicted.iter().zip(reference) {
            for c in 0..3 {
                mse[c] += (p[c] - r[c]).powi(2) / n;
            }
        }
        Self {
            mse,
            correlation: pearson(pairs()),
            axis_correlation: [0, 1, 2]
                .map(|c| pearson(predicted.iter().zip(reference).map(|(p, r)| (&p[c], &r[c])))),
            samples,
        }
    }

    /// The MSE averaged over the three axes.
    pub fn mean_mse(&self) -> f64 {
        self.mse.iter().sum::<f64>() / 3.0
    }
}

/// Pearson's r of the pairs; NaN when either side is constant or there are none.
fn pearson<'a>(pairs: impl Iterator<Item = (&'a f64, &'a f64)> + Clone) -> f64 {
    let count = pairs.clone().count() as f64;
    let (mean_p, mean_r) = pairs
        .clone()
        .fold((0.0, 0.0), |(a, b), (p, r)| (a + p / count, b + r / count));
    let (mut cov, mut var_p, mut var_r) = (0.0, 0.0, 0.0);
    for (p, r) in pairs {
        cov += (p - mean_p) * (r - mean_r);
        var_p += (p - mean_p).powi(2);
        var_r += (r - mean_r).powi(2);
    }
    cov / (var_p * var_r).sqrt()
}

/// One data set judged three ways: the network, the raw readings, and (when known) the
/// linear calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub network: Metrics,
    pub raw: Metrics,
    pub calibration: Option<Metrics>,
}

/// Runs `network` (and `calibration`, if given) over `rows` and compares with the reference.
pub fn evaluate(network: &Network, rows: &[Sample], calibration: Option<&Model>) -> Evaluation {
    let readings: Vec<[f64; 3]> = rows.iter().map(|r| r.a()).collect();
    let reference: Vec<[f64; 3]> = rows.iter().map(|r| r.reference()).collect();
    let mut corrected = vec![[0.0; 3]; rows.len()];
    network.infer_batch(&readings, &mut corrected);
    let calibration = calibration.map(|model| {
        let applied: Vec<[f64; 3]> = readings
            .iter()
            .map(|e| model.apply(&Vector3::from(*e)).into())
            .collect();
        Metrics::of(&applied, &reference)
    });
    Evaluation {
        network: Metrics::of(&corrected, &reference),
        raw: Metrics::of(&readings, &reference),
        calibration,
    }
}

impl Evaluation {
    /// The paper's Table 1 layout, with the raw sensor, the calibration and the paper's own
    /// figures as comparison rows.
    pub fn table1(&self, title: &str) -> String {
        let mut out = format!(
            "Table 1: {title} ({} samples; MSE in (m/s^2)^2)\n",
            self.network.samples
        );
        let _ = writeln!(
            out,
            "{:<20} {:>11} {:>11} {:>11} {:>9} {:>9} {:>9} {:>9}",
            "", "MSE X", "MSE Y", "MSE Z", "R X", "R Y", "R Z", "R"
        );
        let mut row = |name: &str, m: &Metrics| {
            let r = m.axis_correlation.map(|r| match r.is_nan() {
                true => "-".to_string(),
                false => format!("{r:.5}"),
            });
            let _ = writeln!(
                out,
                "{name:<20} {:>11.5} {:>11.5} {:>11.5} {:>9} {:>9} {:>9} {:>9.5}",
                m.mse[0], m.mse[1], m.mse[2], r[0], r[1], r[2], m.correlation
            );
        };
        row("network", &self.network);
        if let Some(calibration) = &self.calibration {
            row("linear calibration", calibration);
        }
        row("raw sensor", &self.raw);
        row("paper (Table 1)", &PAPER_TABLE1);
        out
    }
}
