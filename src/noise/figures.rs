//! The noise figures of one axis, read from its Allan deviation.
//!
//! The variance is fitted as the sum of the three terms a MEMS accelerometer shows in a
//! static recording, `σ²(τ) = N²/τ + (0.664·B)² + K²·τ/3`: white noise of density `N`
//! (slope −1/2 in log-log), a flat bias-instability floor, and a bias random walk of density
//! `K` (slope +1/2). It is linear in `N²`, the floor and `K²`, so the fit is a weighted least
//! squares with each term kept non-negative; `N` is the white line's value at τ = 1 s and
//! `K` the random-walk line's at τ = 3 s, as the classic reading takes them. `B` is read from
//! the measured curve: its minimum over 0.664, at the minimum's τ.
//!
//! Uncertainties are one standard deviation, from the fit's covariance. Neighbouring τ share
//! most of their data, so the points are not independent: the fit is a generalised least
//! squares in which the deviations at `τ_i` and `τ_j` are correlated by `√(τ_short/τ_long)`
//! (an exponential kernel in log τ, so the covariance is always positive definite). Treating
//! them as independent would let the many overlapping long-τ points claim a precision of `K`
//! they do not have.

use serde::{Deserialize, Serialize};

use super::deviation::{relative_error, Curve, AXES};

/// `√(2·ln 2/π)`: the flat floor of the Allan deviation over the bias instability.
pub const INSTABILITY_FLOOR: f64 = 0.664;

/// Clusters (`n/m`) a τ needs to enter the fit: fewer, and its deviation is too uncertain
/// (over 25 %) and too skewed to weigh by a standard deviation.
pub const MIN_CLUSTERS: f64 = 9.0;

/// Fits again with the weights of the fit before: a few suffice for the weights to settle.
const REWEIGHTS: usize = 4;

/// A figure and its standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Figure {
    pub value: f64,
    pub std: f64,
}

/// The bias instability, m/s², and the τ of the minimum it is read at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Instability {
    pub value: f64,
    pub std: f64,
    pub tau: f64,
}

/// The fitted variance terms: `σ²(τ) = white/τ + floor + walk·τ`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseFit {
    pub white: f64,
    pub floor: f64,
    pub walk: f64,
}

impl NoiseFit {
    pub fn variance(&self, tau: f64) -> f64 {
        self.white / tau + self.floor + self.walk * tau
    }

    fn coefficients(&self) -> [f64; 3] {
        [self.white, self.floor, self.walk]
    }

    /// The relative standard deviations of `N` and `K` the fit would have from `samples`
    /// samples of a curve that follows it, over the usable `factors` (infinite for a term
    /// the fit lacks): what a longer recording would give, and at the recording's own length
    /// what it gives now.
    fn errors(&self, samples: u64, sample_period: f64, factors: &[usize]) -> (f64, f64) {
        let points: Vec<(f64, f64, f64)> = factors
            .iter()
            .filter(|&&m| samples as f64 / m as f64 >= MIN_CLUSTERS)
            .map(|&m| {
                let tau = m as f64 * sample_period;
                (tau, self.variance(tau), relative_error(samples, m))
            })
            .collect();
        let terms: Vec<usize> = (0..3).filter(|&t| self.coefficients()[t] > 0.0).collect();
        let weights: Vec<f64> = points.iter().map(|p| p.1).collect();
        let Some((_, covariance)) = solve(&points, &weights, &terms) else {
            return (f64::INFINITY, f64::INFINITY);
        };
        // N = √white and K = √(3·walk): relative errors half those of their terms
        let relative = |t: usize| match terms.iter().position(|&u| u == t) {
            Some(j) => covariance[(j, j)].sqrt() / self.coefficients()[t] / 2.0,
            None => f64::INFINITY,
        };
        (relative(0), relative(2))
    }
}

/// The noise figures of one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisFigures {
    /// White-noise density `N`, m/s²/√Hz; none if no white noise shows.
    pub noise_density: Option<Figure>,
    /// Bias instability `B`, m/s²; none while the deviation still falls at the longest τ.
    pub bias_instability: Option<Instability>,
    /// Bias random walk `K`, m/s³/√Hz; none while no rise shows.
    pub random_walk: Option<Figure>,
    pub fit: NoiseFit,
}

impl AxisFigures {
    /// Fits the figures of `axis` of `curve`, whose factors were `factors`.
    pub fn fit(curve: &Curve, axis: usize, factors: &[usize]) -> Self {
        let usable: Vec<(f64, f64, f64)> = curve
            .points
            .iter()
            .filter(|p| curve.samples as f64 / p.factor as f64 >= MIN_CLUSTERS)
            .filter(|p| p.adev[axis] > 0.0 && p.adev[axis].is_finite())
            .map(|p| (p.tau, p.adev[axis].powi(2), p.error))
            .collect();
        let fit = fit_terms(&usable);
        let (white_error, walk_error) = fit.errors(curve.samples, curve.sample_period, factors);
        let noise_density = (fit.white > 0.0).then(|| {
            let value = fit.white.sqrt();
            Figure {
                value,
                std: value * white_error,
            }
        });
        let random_walk = (fit.walk > 0.0).then(|| {
            let value = (3.0 * fit.walk).sqrt();
            Figure {
                value,
                std: value * walk_error,
            }
        });
        let minimum = usable
            .iter()
            .enumerate()
            .min_by(|(_, a), (_, b)| a.1.total_cmp(&b.1));
        let bias_instability = match minimum {
            Some((i, &(tau, variance, error))) if i + 1 < usable.len() => {
                let value = variance.sqrt() / INSTABILITY_FLOOR;
                Some(Instability {
                    value,
                    std: value * error,
                    tau,
                })
            }
            _ => None,
        };
        Self {
            noise_density,
            bias_instability,
            random_walk,
            fit,
        }
    }

    /// How long the whole recording must be, s, for `K` to have a relative standard
    /// deviation of `target`, if the random walk fitted so far holds; none without a random
    /// walk, or beyond a thousand times the recording so far.
    pub fn duration_for_walk(&self, curve: &Curve, factors: &[usize], target: f64) -> Option<f64> {
        if self.fit.walk <= 0.0 {
            return None;
        }
        let mut samples = curve.samples.max(2);
        let limit = samples.saturating_mul(1000);
        while samples <= limit {
            if self.fit.errors(samples, curve.sample_period, factors).1 <= target {
                return Some(samples as f64 * curve.sample_period);
            }
            samples += samples / 20 + 1;
        }
        None
    }
}

/// The figures of every axis.
pub fn fit_axes(curve: &Curve, factors: &[usize]) -> [AxisFigures; AXES] {
    [0, 1, 2].map(|axis| AxisFigures::fit(curve, axis, factors))
}

/// Generalised least squares of `σ² = white/τ + floor + walk·τ` over `(τ, σ², relative error
/// of σ)`, every term non-negative: the best, by Akaike's criterion, of the fits on each
/// subset of the terms whose coefficients all come out positive. Weighed first by the measured variances, then again
/// by the previous fit's until the weights settle (weights from the measured points alone
/// would favour the points that are low by chance, and pull `K` down).
fn fit_terms(points: &[(f64, f64, f64)]) -> NoiseFit {
    let measured: Vec<f64> = points.iter().map(|p| p.1).collect();
    let mut fit = best_subset_fit(points, &measured);
    for _ in 0..REWEIGHTS {
        let modelled: Vec<f64> = points.iter().map(|p| fit.variance(p.0)).collect();
        if !modelled.iter().all(|v| *v > 0.0 && v.is_finite()) {
            break;
        }
        fit = best_subset_fit(points, &modelled);
    }
    fit
}

fn best_subset_fit(points: &[(f64, f64, f64)], weight_variance: &[f64]) -> NoiseFit {
    let mut best: Option<(f64, NoiseFit)> = None;
    for subset in 1..8usize {
        let terms: Vec<usize> = (0..3).filter(|t| subset & (1 << t) != 0).collect();
        let Some((coefficients, _)) = solve(points, weight_variance, &terms) else {
            continue;
        };
        if terms.iter().any(|&t| !(coefficients[t] > 0.0)) {
            continue;
        }
        let fit = NoiseFit {
            white: coefficients[0],
            floor: coefficients[1],
            walk: coefficients[2],
        };
        // Akaike's criterion: a term must earn its place. A floor fitted to noise alone would
        // take some of the walk's rise whenever it came out positive (and be dropped when
        // negative), pulling K down on average.
        let criterion = misfit(points, weight_variance, &fit) + 2.0 * terms.len() as f64;
        if best.as_ref().is_none_or(|(c, _)| criterion < *c) {
            best = Some((criterion, fit));
        }
    }
    best.map(|(_, fit)| fit).unwrap_or_default()
}

/// The variance terms' basis at `tau`.
fn basis(tau: f64) -> [f64; 3] {
    [1.0 / tau, 1.0, tau]
}

/// The points' covariance of σ² (a point's standard deviation of σ² is twice that of σ),
/// with the correlation `√(τ_short/τ_long)` between two τ, as its Cholesky factor.
fn cholesky(points: &[(f64, f64, f64)], weight_variance: &[f64]) -> Option<nalgebra::DMatrix<f64>> {
    let sigma = |i: usize| 2.0 * points[i].2 * weight_variance[i];
    let covariance = nalgebra::DMatrix::from_fn(points.len(), points.len(), |i, j| {
        let (short, long) = (points[i].0.min(points[j].0), points[i].0.max(points[j].0));
        sigma(i) * sigma(j) * (short / long).sqrt()
    });
    Some(covariance.cholesky()?.unpack())
}

/// The fit on `terms` (indices into [`basis`]) and the covariance of their coefficients, in
/// the order of `terms`; none when the points cannot determine them.
fn solve(
    points: &[(f64, f64, f64)],
    weight_variance: &[f64],
    terms: &[usize],
) -> Option<([f64; 3], nalgebra::DMatrix<f64>)> {
    if points.len() < terms.len() || terms.is_empty() {
        return None;
    }
    let lower = cholesky(points, weight_variance)?;
    let design = nalgebra::DMatrix::from_fn(points.len(), terms.len(), |i, j| {
        basis(points[i].0)[terms[j]]
    });
    let target = nalgebra::DVector::from_fn(points.len(), |i, _| points[i].1);
    // whitened: ordinary least squares on L⁻¹·A, L⁻¹·b
    let a = lower.solve_lower_triangular(&design)?;
    let b = lower.solve_lower_triangular(&target)?;
    // columns to unit length: 1/τ and τ span many decades
    let norms: Vec<f64> = (0..terms.len()).map(|j| a.column(j).norm()).collect();
    if norms.iter().any(|n| !(*n > 0.0 && n.is_finite())) {
        return None;
    }
    let scaled = nalgebra::DMatrix::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] / norms[j]);
    let solution = scaled.clone().svd(true, true).solve(&b, 1e-12).ok()?;
    let inverse = (scaled.transpose() * &scaled).try_inverse()?;
    let mut coefficients = [0.0; 3];
    for (j, &t) in terms.iter().enumerate() {
        coefficients[t] = solution[j] / norms[j];
    }
    let covariance = nalgebra::DMatrix::from_fn(terms.len(), terms.len(), |i, j| {
        inverse[(i, j)] / (norms[i] * norms[j])
    });
    Some((coefficients, covariance))
}

/// The generalised sum of squares of the points' misfit to `fit`.
fn misfit(points: &[(f64, f64, f64)], weight_variance: &[f64], fit: &NoiseFit) -> f64 {
    let Some(lower) = cholesky(points, weight_variance) else {
        return f64::INFINITY;
    };
    let residual =
        nalgebra::DVector::from_fn(points.len(), |i, _| points[i].1 - fit.variance(points[i].0));
    lower
        .solve_lower_triangular(&residual)
        .map_or(f64::INFINITY, |r| r.norm_squared())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::deviation::{log_spaced_factors, Point};

    /// A curve that follows `fit` exactly, as if from `samples` samples at 100 Hz, with
    /// factors up to 10^5 (τ = 1000 s) as far as the samples reach.
    fn exact_curve(fit: &NoiseFit, samples: u64) -> (Curve, Vec<usize>) {
        let factors = log_spaced_factors(100_000);
        let points = factors
            .iter()
            .filter(|&&m| samples >= 2 * m as u64)
            .map(|&m| {
                let tau = m as f64 * 0.01;
                Point {
                    tau,
                    factor: m,
                    adev: [fit.variance(tau).sqrt(); AXES],
                    error: relative_error(samples, m),
                }
            })
            .collect();
        let curve = Curve {
            sample_period: 0.01,
            samples,
            points,
        };
        (curve, factors)
    }

    #[test]
    fn an_exact_curve_gives_back_its_terms() {
        let truth = NoiseFit {
            white: 1e-6,
            // a floor that earns its place: a third of the variance at the minimum
            floor: 2e-8,
            walk: 1e-9 / 3.0,
        };
        let (curve, factors) = exact_curve(&truth, 360_000);
        let figures = AxisFigures::fit(&curve, 1, &factors);
        assert!(
            (figures.fit.floor / truth.floor - 1.0).abs() < 1e-6,
            "{:?}",
            figures.fit
        );
        let n = figures.noise_density.unwrap();
        let k = figures.random_walk.unwrap();
        assert!((n.value - 1e-3).abs() < 1e-9, "{n:?}");
        assert!((k.value - (1e-9f64).sqrt()).abs() < 1e-9, "{k:?}");
        assert!(n.std > 0.0 && n.std < 0.01 * n.value, "{n:?}");
        assert!(
            k.std > n.std / n.value * k.value,
            "K is the less certain: {k:?}"
        );
        let b = figures.bias_instability.unwrap();
        // the minimum of N²/τ + K²τ/3 (plus a constant) lies at τ = √3·N/K
        let tau_min = (3.0f64).sqrt() * 1e-3 / (1e-9f64).sqrt();
        assert!((b.tau / tau_min).ln().abs() < 0.2, "{b:?} vs {tau_min}");
    }

    #[test]
    fn white_noise_alone_has_no_walk_and_no_minimum() {
        let truth = NoiseFit {
            white: 4e-6,
            ..NoiseFit::default()
        };
        let (curve, factors) = exact_curve(&truth, 100_000);
        let figures = AxisFigures::fit(&curve, 0, &factors);
        assert!((figures.noise_density.unwrap().value - 2e-3).abs() < 1e-9);
        assert_eq!(figures.random_walk, None);
        assert_eq!(
            figures.bias_instability, None,
            "still falling at the longest τ"
        );
        assert_eq!(figures.duration_for_walk(&curve, &factors, 0.1), None);
    }

    #[test]
    fn a_longer_recording_is_asked_for_when_k_is_loose() {
        let truth = NoiseFit {
            white: 1e-6,
            floor: 0.0,
            walk: 1e-8 / 3.0,
        };
        let (curve, factors) = exact_curve(&truth, 60_000);
        let figures = AxisFigures::fit(&curve, 2, &factors);
        let k = figures.random_walk.unwrap();
        let now = 600.0;
        assert!(k.std / k.value > 0.1, "{k:?}");
        let needed = figures.duration_for_walk(&curve, &factors, 0.1).unwrap();
        assert!(needed > now, "{needed}");
        // what it asks for delivers: at that length, K's error is at most 10 %
        let (longer, longer_factors) = exact_curve(&truth, (needed * 100.0) as u64);
        let k_then = AxisFigures::fit(&longer, 2, &longer_factors)
            .random_walk
            .unwrap();
        assert!(k_then.std / k_then.value <= 0.1 + 1e-6, "{k_then:?}");
        // and no less would: 10 % shorter is not enough
        let (shorter, shorter_factors) = exact_curve(&truth, (needed * 90.0) as u64);
        let k_short = AxisFigures::fit(&shorter, 2, &shorter_factors)
            .random_walk
            .unwrap();
        assert!(k_short.std / k_short.value > 0.1, "{k_short:?}");
    }

    #[test]
    fn empty_and_degenerate_curves_give_no_figures() {
        let curve = Curve {
            sample_period: 0.01,
            samples: 3,
            points: vec![],
        };
        let figures = AxisFigures::fit(&curve, 0, &[1]);
        assert_eq!(figures.noise_density, None);
        assert_eq!(figures.random_walk, None);
        assert_eq!(figures.bias_instability, None);
        let (mut flat, factors) = exact_curve(&NoiseFit::default(), 1000);
        flat.points.iter_mut().for_each(|p| p.adev = [0.0; AXES]);
        assert_eq!(AxisFigures::fit(&flat, 0, &factors).noise_density, None);
    }
}
