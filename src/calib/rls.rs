//! Recursive least squares in square-root information form.
//!
//! The state is an upper-triangular `R` and a vector `z` with `RᵀR` the information matrix
//! and `R·θ = z`. Each equation is whitened and rotated into `R` by Givens rotations: O(n²)
//! per update, no matrix inverse, and the information stays positive definite by
//! construction (the square-root form is what a Joseph update approximates). The prior at
//! the identity calibration is the initial `R`, so parameters the data cannot determine stay
//! at their prior. With a forgetting factor λ < 1, old information decays by λ per update and
//! the prior is restored by (1 − λ) of itself, so the information never falls below a
//! fraction of the prior and an unexcited parameter drifts back to it instead of diverging.

use serde::{Deserialize, Serialize};

use crate::calib::equations::Row;
use crate::calib::model::Model;
use crate::calib::observability;
use crate::calib::params::{Layout, ModelKind, Prior, Thermal};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UpdateError {
    #[error("equation has {found} coefficients, the {kind} model has {expected}")]
    Length {
        kind: Layout,
        expected: usize,
        found: usize,
    },
    #[error("equation is not finite or its standard deviation is not positive")]
    NotFinite,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rls {
    kind: ModelKind,
    // absent from states saved before the thermal terms: none
    #[serde(default)]
    thermal: Thermal,
    prior_mean: Vec<f64>,
    prior_std: Vec<f64>,
    forgetting: f64,
    /// Upper-triangular, row-major n×n.
    r: Vec<f64>,
    z: Vec<f64>,
    updates: u64,
    /// Sum of squared whitened residuals of the equations at the time they arrived.
    cost: f64,
}

impl Rls {
    /// An estimator at the prior. `forgetting` in (0, 1]; 1 keeps all history.
    pub fn new(layout: impl Into<Layout>, prior: &Prior, forgetting: f64) -> Self {
        let layout = layout.into();
        let n = layout.len();
        let prior_mean = prior.mean(layout);
        let prior_std = prior.std(layout);
        let mut r = vec![0.0; n * n];
        let mut z = vec![0.0; n];
        for i in 0..n {
            r[i * n + i] = 1.0 / prior_std[i];
            z[i] = prior_mean[i] / prior_std[i];
        }
        Self {
            kind: layout.kind,
            thermal: layout.thermal,
            prior_mean,
            prior_std,
            forgetting: forgetting.clamp(f64::MIN_POSITIVE, 1.0),
            r,
            z,
            updates: 0,
            cost: 0.0,
        }
    }

    pub fn kind(&self) -> ModelKind {
        self.kind
    }

    pub fn layout(&self) -> Layout {
        Layout::new(self.kind, self.thermal)
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub fn cost(&self) -> f64 {
        self.cost
    }

    pub fn prior_std(&self) -> &[f64] {
        &self.prior_std
    }

    /// Absorbs one equation.
    pub fn update(&mut self, row: &Row) -> Result<(), UpdateError> {
        let n = self.layout().len();
        if row.h.len() != n {
            return Err(UpdateError::Length {
                kind: self.layout(),
                expected: n,
                found: row.h.len(),
            });
        }
        let finite = row.h.iter().all(|v| v.is_finite()) && row.y.is_finite();
        if !(finite && row.sigma > 0.0 && row.sigma.is_finite()) {
            return Err(UpdateError::NotFinite);
        }
        if self.forgetting < 1.0 {
            self.forget();
        }
        let mut h: Vec<f64> = row.h.iter().map(|v| v / row.sigma).collect();
        let residual = self.rotate_in(&mut h, row.y / row.sigma);
        self.cost += residual * residual;
        self.updates += 1;
        Ok(())
    }

    /// Decays the information by λ and restores (1 − λ) of the prior.
    fn forget(&mut self) {
        let n = self.layout().len();
        let keep = self.forgetting.sqrt();
        self.r.iter_mut().for_each(|v| *v *= keep);
        self.z.iter_mut().for_each(|v| *v *= keep);
        let restore = (1.0 - self.forgetting).sqrt();
        for k in 0..n {
            let mut h = vec![0.0; n];
            h[k] = restore / self.prior_std[k];
            self.rotate_in(&mut h, restore * self.prior_mean[k] / self.prior_std[k]);
        }
    }

    /// Givens-rotates the whitened row `[h | y]` into `[R | z]`; returns what is left of `y`,
    /// the whitened residual of the row against the estimate before it.
    fn rotate_in(&mut self, h: &mut [f64], mut y: f64) -> f64 {
        let n = self.layout().len();
        for i in 0..n {
            if h[i] == 0.0 {
                continue;
            }
            let diagonal = self.r[i * n + i];
            let radius = diagonal.hypot(h[i]);
            let (c, s) = (diagonal / radius, h[i] / radius);
            let r_row = &mut self.r[i * n + i..(i + 1) * n];
            for (rij, hj) in r_row.iter_mut().zip(&mut h[i..]) {
                (*rij, *hj) = (c * *rij + s * *hj, c * *hj - s * *rij);
            }
            let zi = self.z[i];
            self.z[i] = c * zi + s * y;
            y = c * y - s * zi;
        }
        y
    }

    /// The estimate θ (back substitution of `R·θ = z`).
    pub fn theta(&self) -> Vec<f64> {
        let n = self.layout().len();
        let mut theta = vec![0.0; n];
        for i in (0..n).rev() {
            let tail: f64 = (i + 1..n).map(|j| self.r[i * n + j] * theta[j]).sum();
            theta[i] = (self.z[i] - tail) / self.r[i * n + i];
        }
        theta
    }

    /// The model of the estimate, its thermal terms (if any) about `t_ref`, °C.
    pub fn model(&self, t_ref: f64) -> Model {
        self.layout().model(&self.theta(), t_ref)
    }

    /// `R⁻¹`, row-major n×n (upper triangular).
    fn r_inverse(&self) -> Vec<f64> {
        let n = self.layout().len();
        // Column by column, R·x = e_k by back substitution; x is the k-th column of R⁻¹.
        let mut inverse = vec![0.0; n * n];
        for k in 0..n {
            for i in (0..=k).rev() {
                let unit = if i == k { 1.0 } else { 0.0 };
                let tail: f64 = (i + 1..=k)
                    .map(|j| self.r[i * n + j] * inverse[j * n + k])
                    .sum();
                inverse[i * n + k] = (unit - tail) / self.r[i * n + i];
            }
        }
        inverse
    }

    /// Per-parameter standard deviations: the row norms of `R⁻¹`.
    pub fn std(&self) -> Vec<f64> {
        let n = self.layout().len();
        let inverse = self.r_inverse();
        (0..n)
            .map(|i| {
                inverse[i * n..(i + 1) * n]
                    .iter()
                    .map(|v| v * v)
                    .sum::<f64>()
                    .sqrt()
            })
            .collect()
    }

    /// The covariance of θ, `R⁻¹·R⁻ᵀ`, as n rows of n.
    pub fn covariance(&self) -> Vec<Vec<f64>> {
        let n = self.layout().len();
        let inverse = self.r_inverse();
        let row = |i: usize| &inverse[i * n..(i + 1) * n];
        (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| row(i).iter().zip(row(j)).map(|(a, b)| a * b).sum())
                    .collect()
            })
            .collect()
    }

    /// Indices of the parameters the data have not yet determined.
    pub fn unobservable(&self) -> Vec<usize> {
        observability::poorly_determined(&self.std(), &self.prior_std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::batch;
    use crate::calib::equations::RowKind;
    use crate::calib::testkit::Rng;

    fn random_rows(kind: impl Into<Layout>, count: usize, seed: u64) -> Vec<Row> {
        let kind = kind.into();
        let mut rng = Rng::new(seed);
        let truth: Vec<f64> = (0..kind.len()).map(|_| rng.normal()).collect();
        (0..count)
            .map(|_| {
                // Sparse rows with widely different scales, as the real ones are.
                let h: Vec<f64> = (0..kind.len())
                    .map(|_| {
                        if rng.uniform() < 0.5 {
                            0.0
                        } else {
                            rng.normal() * 10f64.powf(3.0 * rng.uniform())
                        }
                    })
                    .collect();
                let sigma = 10f64.powf(-4.0 + 3.0 * rng.uniform());
                let y =
                    h.iter().zip(&truth).map(|(h, t)| h * t).sum::<f64>() + sigma * rng.normal();
                Row {
                    kind: RowKind::Slide,
                    h,
                    y,
                    sigma,
                }
            })
            .collect()
    }

    #[test]
    fn covariance_is_the_inverse_of_the_information() {
        let prior = Prior::default();
        let kind = ModelKind::Linear;
        let rows = random_rows(kind, 60, 5);
        let mut rls = Rls::new(kind, &prior, 1.0);
        for row in &rows {
            rls.update(row).unwrap();
        }
        let n = kind.len();
        // Information: the prior's plus Σ h·hᵀ/σ².
        let mut info = nalgebra::DMatrix::<f64>::zeros(n, n);
        for (i, s) in prior.std(kind).iter().enumerate() {
            info[(i, i)] = 1.0 / (s * s);
        }
        for row in &rows {
            let h = nalgebra::DVector::from_column_slice(&row.h);
            info += &h * h.transpose() / (row.sigma * row.sigma);
        }
        let expected = info.try_inverse().unwrap();
        let covariance = rls.covariance();
        let std = rls.std();
        for i in 0..n {
            assert!((covariance[i][i].sqrt() - std[i]).abs() <= 1e-12 * std[i]);
            for j in 0..n {
                let e = expected[(i, j)];
                let scale = (expected[(i, i)] * expected[(j, j)]).sqrt();
                assert!(
                    (covariance[i][j] - e).abs() <= 1e-6 * scale,
                    "({i},{j}): {} vs {e}",
                    covariance[i][j]
                );
                assert_eq!(covariance[i][j], covariance[j][i]);
            }
        }
    }

    #[test]
    fn matches_batch_least_squares() {
        let prior = Prior::default();
        for kind in [ModelKind::Linear, ModelKind::Quadratic, ModelKind::Full] {
            let rows = random_rows(kind, 500, 3);
            let mut rls = Rls::new(kind, &prior, 1.0);
            for row in &rows {
                rls.update(row).unwrap();
            }
            let batch = batch::solve(kind, &prior, &rows).unwrap();
            for (r, b) in rls.theta().iter().zip(&batch) {
                assert!(
                    (r - b).abs() <= 1e-9 * b.abs().max(1e-3),
                    "{kind}: {r} vs {b}"
                );
            }
        }
    }

    #[test]
    fn unexcited_parameters_keep_their_prior() {
        let prior = Prior::default();
        let kind = ModelKind::Quadratic;
        let mut rls = Rls::new(kind, &prior, 0.99);
        // Only T_xx is ever measured: T_xx = 1.05.
        let mut h = vec![0.0; kind.len()];
        h[kind.t_index(0, 0)] = 1.0;
        let row = Row {
            kind: RowKind::Pose,
            h,
            y: 1.05,
            sigma: 1e-3,
        };
        for _ in 0..5000 {
            rls.update(&row).unwrap();
        }
        let (theta, std) = (rls.theta(), rls.std());
        assert!((theta[0] - 1.05).abs() < 1e-6);
        assert!(std[0] < 1e-3);
        let unobservable = rls.unobservable();
        assert_eq!(unobservable, (1..kind.len()).collect::<Vec<_>>());
        for i in 1..kind.len() {
            assert!((theta[i] - prior.mean(kind)[i]).abs() < 1e-12);
            // Forgetting never takes the information below the prior's.
            assert!(std[i] <= rls.prior_std()[i] * (1.0 + 1e-9));
        }
    }

    /// A sensor in service whose bias steps (ageing): with a forgetting factor the estimate
    /// follows it to the new value; without, it settles on the mean of old and new.
    #[test]
    fn forgetting_follows_a_drifting_bias() {
        let prior = Prior::default();
        let layout = Layout::new(ModelKind::Linear, Thermal::Linear);
        let bias = layout.kind.b_index(0);
        let row = |y: f64| {
            let mut h = vec![0.0; layout.len()];
            h[bias] = 1.0;
            Row {
                kind: RowKind::Pose,
                h,
                y,
                sigma: 1e-3,
            }
        };
        let follow = |forgetting: f64| {
            let mut rls = Rls::new(layout, &prior, forgetting);
            for y in [0.10, 0.15] {
                for _ in 0..2000 {
                    rls.update(&row(y)).unwrap();
                }
            }
            rls.theta()[bias]
        };
        assert!((follow(0.99) - 0.15).abs() < 1e-6, "{}", follow(0.99));
        assert!((follow(1.0) - 0.125).abs() < 1e-6, "{}", follow(1.0));
    }

    #[test]
    fn refuses_malformed_rows() {
        let mut rls = Rls::new(ModelKind::Linear, &Prior::default(), 1.0);
        let bad = Row {
            kind: RowKind::Slide,
            h: vec![1.0; 3],
            y: 0.0,
            sigma: 1.0,
        };
        assert!(matches!(rls.update(&bad), Err(UpdateError::Length { .. })));
        let bad = Row {
            kind: RowKind::Slide,
            h: vec![f64::NAN; 12],
            y: 0.0,
            sigma: 1.0,
        };
        assert_eq!(rls.update(&bad), Err(UpdateError::NotFinite));
        let bad = Row {
            kind: RowKind::Slide,
            h: vec![1.0; 12],
            y: 0.0,
            sigma: 0.0,
        };
        assert_eq!(rls.update(&bad), Err(UpdateError::NotFinite));
        assert_eq!(rls.updates(), 0);
    }

    /// Run with `cargo test --release -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing; run in release"]
    fn update_rate() {
        let layouts = [
            Layout::from(ModelKind::Linear),
            Layout::from(ModelKind::Quadratic),
            Layout::from(ModelKind::Full),
            Layout::new(ModelKind::Quadratic, Thermal::Linear),
            Layout::new(ModelKind::Quadratic, Thermal::Quadratic),
        ];
        for kind in layouts {
            let rows = random_rows(kind, 200_000, 4);
            let mut rls = Rls::new(kind, &Prior::default(), 1.0);
            let start = std::time::Instant::now();
            for row in &rows {
                rls.update(row).unwrap();
            }
            let rate = rows.len() as f64 / start.elapsed().as_secs_f64();
            println!("{kind}: {rate:.0} updates/s");
            assert!(rate > 100_000.0, "{kind}: {rate:.0} updates/s");
        }
    }
}
