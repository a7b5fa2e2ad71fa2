//! The mathematics of calibration: plain library code with no I/O.

pub mod model;
