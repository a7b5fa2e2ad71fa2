//! The calibration report: what a calibration rests on and how good it is, as one
//! self-contained HTML file with figures.
//!
//! - [`data`] gathers the numbers: the estimate after every equation (by replaying the session
//!   through the library's own calibrator and estimator, so the JSON need not keep history),
//!   the residuals of every slide and rest, the motion segments, and the raw and corrected
//!   error on verify data.
//! - [`figures`] draws them with plotters, as SVG (inlined in the HTML) or PNG.
//! - [`html`] writes the page.
//! - [`noise`] adds the Allan deviation of a static recording (`--allan`), on its own.

pub mod data;
pub mod figures;
pub mod html;
pub mod noise;

pub use data::{gather, Inputs, Report, VerifyData};
pub use figures::{Figure, Format};
