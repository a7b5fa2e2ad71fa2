//! Files and wire formats: CSV, calibration and network files, serial lines and frames.

pub mod atomic;
pub mod calibration_file;
pub mod csv;
pub mod frame;
pub mod line;
pub mod references;
pub mod serial;
pub mod toml_error;
