//! The mathematics of calibration: plain library code with no I/O.

pub mod batch;
pub mod calibrator;
pub mod detector;
pub mod equations;
pub mod integrate;
pub mod model;
pub mod observability;
pub mod outliers;
pub mod params;
pub mod references;
pub mod rls;
#[cfg(test)]
pub(crate) mod testkit;
