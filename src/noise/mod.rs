//! Noise figures of a static recording: the overlapping Allan deviation, computed as the
//! samples stream by in memory bounded by the longest averaging time, and the white-noise
//! density, bias instability and random walk read from it (docs/noise.md). Plain
//! mathematics, no I/O.

pub mod deviation;
pub mod figures;

pub use deviation::{AllanAccumulator, Curve, Point, Recording, TimingError, AXES};
pub use figures::{AxisFigures, Figure, Instability, NoiseFit};
