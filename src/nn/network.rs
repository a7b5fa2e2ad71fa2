//! The perceptron: dense layers with normalised inputs and de-normalised outputs, in the
//! paper's form or as a residual on top of a linear calibration.

use nalgebra::Vector3;

use super::kernel::{self, Kernel, Lanes, Simd, BLOCK};
use crate::calib::model::Model;
use crate::runtime::records::Sample;

/// The widest layer a network may have: inference keeps two layers of a block on the stack.
pub const MAX_WIDTH: usize = 128;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Tanh,
    Linear,
}

/// One dense layer: `output = activation(weights · input + bias)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    pub inputs: usize,
    pub outputs: usize,
    pub activation: Activation,
    /// Row-major, `outputs × inputs`.
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// Per-channel affine map to the network's units: `normalised = (value − mean) / std`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalisation {
    pub mean: [f64; 3],
    pub std: [f64; 3],
}

impl Normalisation {
    /// Mean and standard deviation of each channel; a constant channel gets `std = 1`,
    /// so it normalises to zero instead of dividing by zero.
    pub fn fit(values: impl ExactSizeIterator<Item = [f64; 3]> + Clone) -> Self {
        let n = values.len().max(1) as f64;
        let mut mean = [0.0; 3];
        for v in values.clone() {
            for (m, x) in mean.iter_mut().zip(v) {
                *m += x / n;
            }
        }
        let mut var = [0.0; 3];
        for v in values {
            for ((s, x), m) in var.iter_mut().zip(v).zip(mean) {
                *s += (x - m) * (x - m) / n;
            }
        }
        let std = [0, 1, 2].map(|i| {
            let s = var[i].sqrt();
            if s > 1e-12 * (1.0 + mean[i].abs()) {
                s
            } else {
                1.0
            }
        });
        Self { mean, std }
    }
}

/// What the network's output means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// The output is the specific force (the paper's network).
    Paper,
    /// The output is added to `calibration`'s `T·E + S·(E∘E) + b`.
    Residual { calibration: Model },
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NetworkError {
    #[error("a network needs at least one layer")]
    NoLayers,
    #[error("layer {layer}: {message}")]
    Layer { layer: usize, message: String },
    #[error("{what} is not finite")]
    NotFinite { what: &'static str },
    #[error("{what} standard deviation must be positive")]
    NonPositiveStd { what: &'static str },
}

/// A trained network. Immutable and `Sync`: inference needs no scratch state.
#[derive(Debug, Clone, PartialEq)]
pub struct Network {
    layers: Vec<Layer>,
    input: Normalisation,
    output: Normalisation,
    mode: Mode,
}

impl Network {
    /// Checks that the layers chain from 3 inputs to 3 linear outputs, no wider than
    /// [`MAX_WIDTH`], and that every number is finite.
    pub fn new(
        layers: Vec<Layer>,
        input: Normalisation,
        output: Normalisation,
        mode: Mode,
    ) -> Result<Self, NetworkError> {
        let last = layers.len().checked_sub(1).ok_or(NetworkError::NoLayers)?;
        let mut width = 3;
        for (index, layer) in layers.iter().enumerate() {
            let fail = |message: String| NetworkError::Layer {
                layer: index,
                message,
            };
            if layer.inputs != width {
                return Err(fail(format!(
                    "has {} inputs, the previous layer gives {width}",
                    layer.inputs
                )));
            }
            if layer.outputs == 0 || layer.outputs > MAX_WIDTH {
                return Err(fail(format!(
                    "has {} outputs, must be 1 to {MAX_WIDTH}",
                    layer.outputs
                )));
            }
            if layer.weights.len() != layer.inputs * layer.outputs {
                return Err(fail(format!(
                    "has {} weights, {} × {} needs {}",
                    layer.weights.len(),
                    layer.outputs,
                    layer.inputs,
                    layer.inputs * layer.outputs
                )));
            }
            if layer.bias.len() != layer.outputs {
                return Err(fail(format!(
                    "has {} biases for {} outputs",
                    layer.bias.len(),
                    layer.outputs
                )));
            }
            if !layer
                .weights
                .iter()
                .chain(&layer.bias)
                .all(|v| v.is_finite())
            {
                return Err(fail("has a weight or bias that is not finite".into()));
            }
            width = layer.outputs;
        }
        if width != 3 {
            return Err(NetworkError::Layer {
                layer: last,
                message: format!("has {width} outputs, the network must end in 3"),
            });
        }
        if layers[last].activation != Activation::Linear {
            return Err(NetworkError::Layer {
                layer: last,
                message: "is the output layer and must be linear".into(),
            });
        }
        for (what, n) in [
            ("input normalisation", &input),
            ("output normalisation", &output),
        ] {
            if !n.mean.iter().chain(&n.std).all(|v| v.is_finite()) {
                return Err(NetworkError::NotFinite { what });
            }
            if n.std.iter().any(|&s| s <= 0.0) {
                return Err(NetworkError::NonPositiveStd { what });
            }
        }
        if let Mode::Residual { calibration: m } = &mode {
            if !m
                .t
                .iter()
                .chain(m.s.iter())
                .chain(m.b.iter())
                .all(|v| v.is_finite())
            {
                return Err(NetworkError::NotFinite {
                    what: "calibration",
                });
            }
        }
        Ok(Self {
            layers,
            input,
            output,
            mode,
        })
    }

    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    pub fn input_normalisation(&self) -> &Normalisation {
        &self.input
    }

    pub fn output_normalisation(&self) -> &Normalisation {
        &self.output
    }

    pub fn mode(&self) -> &Mode {
        &self.mode
    }

    /// Corrects readings `input` into specific forces `output`, block by block, without
    /// allocating.
    ///
    /// # Panics
    /// If the slices differ in length (a programming error, not a data error).
    pub fn infer_batch(&self, input: &[[f64; 3]], output: &mut [[f64; 3]]) {
        assert_eq!(
            input.len(),
            output.len(),
            "infer_batch: slice lengths differ"
        );
        kernel::dispatch(Inference {
            network: self,
            input,
            output,
        });
    }

    /// Corrects one reading. [`Network::infer_batch`] is much faster for many.
    pub fn correct(&self, e: [f64; 3]) -> [f64; 3] {
        let mut out = [[0.0; 3]];
        self.infer_batch(&[e], &mut out);
        out[0]
    }

    /// The corrected readings of every sample of a recording, in order.
    pub fn correct_batch(&self, samples: &[Sample]) -> Vec<[f64; 3]> {
        let input: Vec<[f64; 3]> = samples.iter().map(|s| s.a()).collect();
        let mut output = vec![[0.0; 3]; input.len()];
        self.infer_batch(&input, &mut output);
        output
    }

    /// The network's raw outputs for a block of normalised inputs (`block[..3]`), left in
    /// `block[..3]`; `spare` is scratch of the same size.
    #[inline(always)]
    fn forward_block<S: Simd>(
        &self,
        s: S,
        block: &mut [Lanes; MAX_WIDTH],
        spare: &mut [Lanes; MAX_WIDTH],
    ) {
        let (mut current, mut next) = (block, spare);
        for layer in &self.layers {
            kernel::dense(
                s,
                &layer.weights,
                &layer.bias,
                layer.activation == Activation::Tanh,
                &current[..layer.inputs],
                &mut next[..layer.outputs],
            );
            std::mem::swap(&mut current, &mut next);
        }
        if self.layers.len() % 2 == 1 {
            // The result ended in `spare`.
            next[..3].copy_from_slice(&current[..3]);
        }
    }
}

/// [`Network::infer_batch`] as a kernel, so it runs with the CPU's best instructions.
struct Inference<'a> {
    network: &'a Network,
    input: &'a [[f64; 3]],
    output: &'a mut [[f64; 3]],
}

impl Kernel for Inference<'_> {
    type Output = ();

    #[inline(always)]
    fn run<S: Simd>(self, s: S) {
        let Inference {
            network,
            input,
            output,
        } = self;
        let (norm_in, norm_out) = (&network.input, &network.output);
        let mut block = [[0.0f32; BLOCK]; MAX_WIDTH];
        let mut spare = [[0.0f32; BLOCK]; MAX_WIDTH];
        for (inputs, outputs) in input.chunks(BLOCK).zip(output.chunks_mut(BLOCK)) {
            for (lane, e) in inputs.iter().enumerate() {
                for c in 0..3 {
                    block[c][lane] = ((e[c] - norm_in.mean[c]) / norm_in.std[c]) as f32;
                }
            }
            network.forward_block(s, &mut block, &mut spare);
            for (lane, (e, out)) in inputs.iter().zip(outputs.iter_mut()).enumerate() {
                let y = [0, 1, 2]
                    .map(|c| norm_out.mean[c] + norm_out.std[c] * f64::from(block[c][lane]));
                *out = match &network.mode {
                    Mode::Paper => y,
                    Mode::Residual { calibration } => {
                        (calibration.apply(&Vector3::from(*e)) + Vector3::from(y)).into()
                    }
                };
            }
        }
    }
}
