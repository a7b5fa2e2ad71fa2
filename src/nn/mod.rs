//! The paper's multilayer perceptron (docs/method.md §8): 3 → 50 tanh → 50 tanh → 3 linear, with
//! normalised inputs and outputs, trained by back-propagation with momentum on two-axis
//! table recordings, either alone (`paper`) or on top of a linear calibration (`residual`).
//!
//! Weights are f32: the batched kernels then do twice the work per instruction of f64,
//! and f32 rounding (about 1e-6 m/s^2 at the outputs) is far below the sensor's noise.

pub mod file;
mod kernel;
pub mod metrics;
pub mod network;
pub mod train;

pub use metrics::{evaluate, Evaluation, Metrics};
pub use network::{Activation, Layer, Mode, Network, Normalisation};
pub use train::{train, TrainConfig, TrainError, TrainMode, TrainReport};
