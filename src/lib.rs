//! calflow: online calibration of MEMS accelerometers as a streaming dataflow pipeline.

pub mod calib;
pub mod io;
