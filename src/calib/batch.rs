//! Batch least squares over the same equations and prior as the recursive estimator: the
//! reference the recursion is tested against. Solved by QR of the whitened stack, never by
//! normal equations, so the comparison is not limited by their squared condition number.

use nalgebra::{DMatrix, DVector};

use crate::calib::equations::Row;
use crate::calib::params::{Layout, Prior};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    #[error("equation {index} has {found} coefficients, the {kind} model has {expected}")]
    Length {
        index: usize,
        kind: Layout,
        expected: usize,
        found: usize,
    },
    #[error("the least-squares system is singular")]
    Singular,
}

/// θ minimising `Σ ((h·θ − y)/σ)²` plus the prior's `Σ ((θ_k − θ0_k)/σ0_k)²`.
pub fn solve(
    layout: impl Into<Layout>,
    prior: &Prior,
    rows: &[Row],
) -> Result<Vec<f64>, BatchError> {
    let kind = layout.into();
    let n = kind.len();
    let mean = prior.mean(kind);
    let std = prior.std(kind);
    let mut a = DMatrix::zeros(n + rows.len(), n);
    let mut b = DVector::zeros(n + rows.len());
    for k in 0..n {
        a[(k, k)] = 1.0 / std[k];
        b[k] = mean[k] / std[k];
    }
    for (index, row) in rows.iter().enumerate() {
        if row.h.len() != n {
            return Err(BatchError::Length {
                index,
                kind,
                expected: n,
                found: row.h.len(),
            });
        }
        for (j, h) in row.h.iter().enumerate() {
            a[(n + index, j)] = h / row.sigma;
        }
        b[n + index] = row.y / row.sigma;
    }
    let qr = a.qr();
    let qtb = qr.q().transpose() * b;
    qr.r()
        .solve_upper_triangular(&qtb)
        .map(|theta| theta.iter().copied().collect())
        .ok_or(BatchError::Singular)
}
