//! calflow: online calibration of MEMS accelerometers as a streaming dataflow pipeline.

pub mod calib;
pub mod cli;
pub mod commands;
pub mod io;
pub mod nn;
pub mod noise;
pub mod pipeline;
pub mod report;
pub mod runtime;
pub mod sim;
pub mod stages;
