//! calflow: online calibration of MEMS accelerometers as a streaming dataflow pipeline.

// TEMPORARY while calib/mod.rs is being written: only the shared model.
pub mod calib {
    pub mod model;
}
pub mod commands;
pub mod io;
pub mod pipeline;
pub mod runtime;
pub mod sim;
pub mod stages;
