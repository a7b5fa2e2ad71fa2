//! Training: mini-batch back-propagation with momentum on a table recording, the learning
//! rate falling along a half cosine, a held-back split that chooses the number of epochs,
//! then (paper mode) the same training again on every row; deterministic for a seed.
//!
//! The table gives few poses (24 in the paper), so the network interpolates between them:
//! leaving a tenth of them out of the final network costs more on unseen motion than the
//! held-back split's choice of epochs gains, hence the second pass on every row.
//!
//! The held-back split is made of contiguous blocks of rows, not random samples: a table
//! file runs experiment by experiment, so neighbouring rows share one acceleration and one
//! pose. A random split would leave neighbours of every held-back sample in training and
//! early stopping could not see overfitting between poses; blocks of rows hold back most
//! of an experiment each.

use super::kernel::{self, Kernel, Lanes, Simd, BLOCK};
use super::metrics::{evaluate, Evaluation};
use super::network::{Activation, Layer, Mode, Network, NetworkError, Normalisation};
use crate::calib::model::Model;
use crate::runtime::records::Sample;
use nalgebra::Vector3;

/// The paper's hidden layers: two of 50 tanh units.
pub const HIDDEN_LAYERS: [usize; 2] = [50, 50];

/// The rows are cut into this many contiguous blocks for the held-back split.
const SPLIT_BLOCKS: usize = 20;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainMode {
    /// Learn the specific force from the reading.
    Paper,
    /// Learn what the linear calibration leaves over.
    Residual,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    pub mode: TrainMode,
    pub learning_rate: f64,
    pub momentum: f64,
    /// The most passes over the training rows.
    pub epochs: usize,
    pub batch_size: usize,
    /// Seeds the initial weights, the held-back split and the shuffling.
    pub seed: u64,
    /// Fraction of the rows held back, in (0, 0.5].
    pub holdout_fraction: f64,
    /// Epochs without a better held-back MSE before training stops.
    pub patience: usize,
    /// The learning rate falls from `learning_rate` to this fraction of it along a half
    /// cosine over `epochs`: large steps to get near, small ones to settle, in (0, 1].
    pub final_rate_fraction: f64,
    /// Paper mode: once the held-back rows have chosen the number of epochs, train again
    /// from the same start on every row for that many, so that no pose is left out of the
    /// network. Residual mode keeps the network its held-back rows judged against the
    /// calibration, so that it is never worse.
    pub refit: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            mode: TrainMode::Paper,
            learning_rate: 0.2,
            momentum: 0.65,
            // Batches of 16 give twice the steps of 32 for the same arithmetic; with them
            // 12 epochs beat scikit-learn's same network on unseen motion in less of its
            // time (docs/table.md, benches/nn.rs).
            epochs: 12,
            batch_size: 16,
            seed: 0,
            holdout_fraction: 0.1,
            patience: 30,
            final_rate_fraction: 0.01,
            refit: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{key} = {value}: {rule}")]
    Config {
        key: &'static str,
        value: String,
        rule: &'static str,
    },
    #[error("residual mode needs the linear calibration it corrects")]
    MissingCalibration,
    #[error("{rows} rows are too few to train on: at least {needed} are needed")]
    TooFewRows { rows: usize, needed: usize },
    #[error("row {row}: {what} is not finite")]
    NotFinite { row: usize, what: &'static str },
    #[error("training diverged at epoch {epoch} (loss not finite): lower the learning rate")]
    Diverged { epoch: usize },
    #[error("the trained network is invalid: {0}")]
    Network(#[from] NetworkError),
}

/// What training produced and how well it does on the held-back rows.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// The weights of the epoch with the best held-back MSE (refitted on every row when
    /// `refit`).
    pub network: Network,
    pub epochs_run: usize,
    pub best_epoch: usize,
    /// Rows trained on beside the held-back ones.
    pub train_samples: usize,
    /// The network was trained again on every row for `best_epoch` epochs.
    pub refit: bool,
    pub holdout: Evaluation,
    /// Residual mode only: the network was worse than the calibration on the held-back
    /// rows, so its output was set to zero.
    pub fell_back: bool,
}

impl TrainConfig {
    fn validate(&self) -> Result<(), TrainError> {
        let fail = |key, value: String, rule| Err(TrainError::Config { key, value, rule });
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return fail(
                "learning rate",
                self.learning_rate.to_string(),
                "must be > 0",
            );
        }
        if !(self.final_rate_fraction > 0.0 && self.final_rate_fraction <= 1.0) {
            let value = self.final_rate_fraction.to_string();
            return fail("final rate fraction", value, "must be in (0, 1]");
        }
        if !(0.0..1.0).contains(&self.momentum) {
            return fail("momentum", self.momentum.to_string(), "must be in [0, 1)");
        }
        if self.epochs == 0 {
            return fail("epochs", "0".into(), "must be at least 1");
        }
        if self.batch_size == 0 {
            return fail("batch size", "0".into(), "must be at least 1");
        }
        if !(self.holdout_fraction > 0.0 && self.holdout_fraction <= 0.5) {
            let value = self.holdout_fraction.to_string();
            return fail("holdout fraction", value, "must be in (0, 0.5]");
        }
        Ok(())
    }
}

/// Trains the paper's network (3 → 50 tanh → 50 tanh → 3 linear) on `rows`. Residual
/// mode needs `calibration`; paper mode uses it, when given, only as a comparison row.
pub fn train(
    rows: &[Sample],
    config: &TrainConfig,
    calibration: Option<&Model>,
) -> Result<TrainReport, TrainError> {
    config.validate()?;
    let mode = match config.mode {
        TrainMode::Paper => Mode::Paper,
        TrainMode::Residual => Mode::Residual {
            calibration: *calibration.ok_or(TrainError::MissingCalibration)?,
        },
    };
    let needed = 2 * SPLIT_BLOCKS;
    if rows.len() < needed {
        return Err(TrainError::TooFewRows {
            rows: rows.len(),
            needed,
        });
    }
    for (index, row) in rows.iter().enumerate() {
        let finite = |v: &[f64; 3]| v.iter().all(|x| x.is_finite());
        let what = match (finite(&row.a()), finite(&row.reference())) {
            (true, true) => continue,
            (false, _) => "the reading",
            (true, false) => "the reference",
        };
        return Err(TrainError::NotFinite {
            row: index + 1,
            what,
        });
    }

    let mut rng = SplitMix64(config.seed);
    let (training, holdout) = split(rows, config.holdout_fraction, &mut rng);
    let target = |row: &Sample| match &mode {
        Mode::Paper => row.reference(),
        Mode::Residual { calibration } => {
            (Vector3::from(row.reference()) - calibration.apply(&Vector3::from(row.a()))).into()
        }
    };
    let input_norm = Normalisation::fit(training.iter().map(|r| r.a()));
    let output_norm = Normalisation::fit(training.iter().map(target));
    let samples_of = |rows: &[Sample]| Samples {
        inputs: rows.iter().map(|r| normalise(&input_norm, r.a())).collect(),
        targets: rows
            .iter()
            .map(|r| normalise(&output_norm, target(r)))
            .collect(),
    };

    let widths = [3, HIDDEN_LAYERS[0], HIDDEN_LAYERS[1], 3];
    let start: Vec<TrainedLayer> = widths
        .windows(2)
        .enumerate()
        .map(|(i, w)| TrainedLayer::new(w[0], w[1], i + 2 < widths.len(), &mut rng))
        .collect();
    let snapshot = |layers: &[TrainedLayer]| {
        Network::new(
            layers.iter().map(TrainedLayer::to_layer).collect(),
            input_norm,
            output_norm,
            mode,
        )
    };
    let holdout_mse = |network: &Network| evaluate(network, &holdout, None).network.mean_mse();

    let mut descent = Descent::new(&widths, config, start.clone(), rng.clone());
    let mut best = snapshot(&descent.layers)?;
    let mut best_mse = holdout_mse(&best);
    let (mut best_epoch, mut epochs_run) = (0, 0);
    let samples = samples_of(&training);
    for epoch in 1..=config.epochs {
        descent.epoch(&samples, epoch)?;
        epochs_run = epoch;
        let network = snapshot(&descent.layers)?;
        let mse = holdout_mse(&network);
        if mse < best_mse {
            (best, best_mse, best_epoch) = (network, mse, epoch);
        } else if epoch - best_epoch >= config.patience {
            break;
        }
    }
    let chosen_holdout = evaluate(&best, &holdout, None).network;
    let refit = config.refit && matches!(mode, Mode::Paper);
    if refit {
        let mut descent = Descent::new(&widths, config, start, rng);
        let everything = samples_of(rows);
        for epoch in 1..=best_epoch {
            descent.epoch(&everything, epoch)?;
        }
        best = snapshot(&descent.layers)?;
    }

    let reference_calibration = match &mode {
        Mode::Residual { calibration } => Some(calibration),
        Mode::Paper => calibration,
    };
    // The held-back figures are those of the network trained without the held-back rows:
    // a refitted network has seen them.
    let mut holdout_eval = evaluate(&best, &holdout, reference_calibration);
    holdout_eval.network = chosen_holdout;
    let calibration_mse = holdout_eval.calibration.as_ref().map(|m| m.mean_mse());
    let fell_back = matches!(mode, Mode::Residual { .. })
        && calibration_mse.is_some_and(|c| holdout_eval.network.mean_mse() > c);
    if fell_back {
        best = zero_output(&best)?;
        holdout_eval = evaluate(&best, &holdout, reference_calibration);
    }
    Ok(TrainReport {
        network: best,
        epochs_run,
        best_epoch,
        train_samples: training.len(),
        refit,
        holdout: holdout_eval,
        fell_back,
    })
}

/// Mini-batch descent from given weights: the layers, their scratch and the shuffling.
struct Descent<'a> {
    config: &'a TrainConfig,
    layers: Vec<TrainedLayer>,
    buffers: Buffers,
    rng: SplitMix64,
}

impl<'a> Descent<'a> {
    fn new(
        widths: &[usize],
        config: &'a TrainConfig,
        layers: Vec<TrainedLayer>,
        rng: SplitMix64,
    ) -> Self {
        let buffers = Buffers::new(widths, config.batch_size);
        Self {
            config,
            layers,
            buffers,
            rng,
        }
    }

    /// One pass over `samples` in a fresh order, at the learning rate of `epoch` (from 1).
    fn epoch(&mut self, samples: &Samples, epoch: usize) -> Result<(), TrainError> {
        let mut order: Vec<usize> = (0..samples.inputs.len()).collect();
        shuffle(&mut order, &mut self.rng);
        let learning_rate = self.learning_rate(epoch) as f32;
        let loss = kernel::dispatch(Epoch {
            layers: &mut self.layers,
            buffers: &mut self.buffers,
            samples,
            order: &order,
            batch_size: self.config.batch_size,
            learning_rate,
            momentum: self.config.momentum as f32,
        });
        if loss.is_finite() {
            Ok(())
        } else {
            Err(TrainError::Diverged { epoch })
        }
    }

    /// A half cosine from the initial to the final rate over the most epochs.
    fn learning_rate(&self, epoch: usize) -> f64 {
        let first = self.config.learning_rate;
        let last = first * self.config.final_rate_fraction;
        let progress = (epoch - 1) as f64 / self.config.epochs.max(2).saturating_sub(1) as f64;
        last + (first - last) * (1.0 + (std::f64::consts::PI * progress).cos()) / 2.0
    }
}

/// The rows for training and the held-back rows: `fraction` of [`SPLIT_BLOCKS`]
/// contiguous blocks (at least one), chosen by the seed.
fn split(rows: &[Sample], fraction: f64, rng: &mut SplitMix64) -> (Vec<Sample>, Vec<Sample>) {
    let mut blocks: Vec<usize> = (0..SPLIT_BLOCKS).collect();
    shuffle(&mut blocks, rng);
    let held = ((fraction * SPLIT_BLOCKS as f64).round() as usize).max(1);
    let mut is_held = [false; SPLIT_BLOCKS];
    for &b in &blocks[..held] {
        is_held[b] = true;
    }
    let (holdout, training): (Vec<_>, Vec<_>) = rows
        .iter()
        .enumerate()
        .partition(|(i, _)| is_held[i * SPLIT_BLOCKS / rows.len()]);
    let strip = |v: Vec<(usize, &Sample)>| v.into_iter().map(|(_, r)| *r).collect();
    (strip(training), strip(holdout))
}

/// The same network with its output pinned to zero (weights, biases and output mean).
fn zero_output(network: &Network) -> Result<Network, NetworkError> {
    let mut layers = network.layers().to_vec();
    if let Some(last) = layers.last_mut() {
        last.weights.fill(0.0);
        last.bias.fill(0.0);
    }
    let output = Normalisation {
        mean: [0.0; 3],
        ..*network.output_normalisation()
    };
    Network::new(
        layers,
        *network.input_normalisation(),
        output,
        *network.mode(),
    )
}

fn normalise(n: &Normalisation, v: [f64; 3]) -> [f32; 3] {
    [0, 1, 2].map(|c| ((v[c] - n.mean[c]) / n.std[c]) as f32)
}

/// The training rows in the network's units.
struct Samples {
    inputs: Vec<[f32; 3]>,
    targets: Vec<[f32; 3]>,
}

/// A layer's parameters with what back-propagation keeps beside them.
#[derive(Clone)]
struct TrainedLayer {
    inputs: usize,
    outputs: usize,
    tanh: bool,
    weights: Vec<f32>,
    bias: Vec<f32>,
    weight_velocity: Vec<f32>,
    bias_velocity: Vec<f32>,
    weight_grad: Vec<f32>,
    bias_grad: Vec<f32>,
}

impl TrainedLayer {
    /// Glorot-uniform weights and biases, as scikit-learn initialises a tanh network.
    fn new(inputs: usize, outputs: usize, tanh: bool, rng: &mut SplitMix64) -> Self {
        let bound = (6.0 / (inputs + outputs) as f64).sqrt();
        let mut uniform = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| (bound * (2.0 * rng.unit() - 1.0)) as f32)
                .collect()
        };
        let weights = uniform(inputs * outputs);
        let bias = uniform(outputs);
        Self {
            inputs,
            outputs,
            tanh,
            weights,
            bias,
            weight_velocity: vec![0.0; inputs * outputs],
            bias_velocity: vec![0.0; outputs],
            weight_grad: vec![0.0; inputs * outputs],
            bias_grad: vec![0.0; outputs],
        }
    }

    /// Classical momentum: `v ← μ·v − η·g`, `w ← w + v`.
    fn step(&mut self, learning_rate: f32, momentum: f32) {
        let update = |params: &mut [f32], velocity: &mut [f32], grad: &[f32]| {
            for ((p, v), g) in params.iter_mut().zip(velocity).zip(grad) {
                *v = momentum * *v - learning_rate * g;
                *p += *v;
            }
        };
        update(
            &mut self.weights,
            &mut self.weight_velocity,
            &self.weight_grad,
        );
        update(&mut self.bias, &mut self.bias_velocity, &self.bias_grad);
    }

    fn to_layer(&self) -> Layer {
        Layer {
            inputs: self.inputs,
            outputs: self.outputs,
            activation: if self.tanh {
                Activation::Tanh
            } else {
                Activation::Linear
            },
            weights: self.weights.clone(),
            bias: self.bias.clone(),
        }
    }
}

/// Per-batch scratch: `activations[l]` are the inputs of layer `l` (the last entry the
/// network's output) and `deltas[l]` the loss gradient at layer `l`'s outputs, each
/// `width` lanes per block, block after block; `sample_major[l]` holds `activations[l]`
/// sample by sample for the weight gradient.
struct Buffers {
    activations: Vec<Vec<Lanes>>,
    deltas: Vec<Vec<Lanes>>,
    sample_major: Vec<Vec<[f32; 8]>>,
    targets: Vec<Lanes>,
}

impl Buffers {
    fn new(widths: &[usize], batch_size: usize) -> Self {
        let blocks = batch_size.div_ceil(BLOCK);
        let lanes = |width: usize| vec![[0.0; BLOCK]; width * blocks];
        Self {
            activations: widths.iter().map(|&w| lanes(w)).collect(),
            deltas: widths[1..].iter().map(|&w| lanes(w)).collect(),
            sample_major: widths[..widths.len() - 1]
                .iter()
                .map(|&w| vec![[0.0; 8]; blocks * BLOCK * w.div_ceil(8)])
                .collect(),
            targets: lanes(3),
        }
    }
}

/// One pass over the shuffled training rows; returns the mean squared error (network
/// units) seen during the pass.
struct Epoch<'a> {
    layers: &'a mut [TrainedLayer],
    buffers: &'a mut Buffers,
    samples: &'a Samples,
    order: &'a [usize],
    batch_size: usize,
    learning_rate: f32,
    momentum: f32,
}

impl Kernel for Epoch<'_> {
    type Output = f64;

    #[inline(always)]
    fn run<S: Simd>(self, s: S) -> f64 {
        let mut loss = 0.0;
        for batch in self.order.chunks(self.batch_size) {
            self.buffers.load(self.samples, batch);
            let blocks = batch.len().div_ceil(BLOCK);
            loss += forward(s, self.layers, self.buffers, blocks, batch.len());
            backward(s, self.layers, self.buffers, blocks);
            for layer in self.layers.iter_mut() {
                layer.step(self.learning_rate, self.momentum);
            }
        }
        loss / self.order.len() as f64
    }
}

impl Buffers {
    /// Gathers the batch's inputs and targets into blocks; lanes past the batch are zero.
    fn load(&mut self, samples: &Samples, batch: &[usize]) {
        let blocks = batch.len().div_ceil(BLOCK);
        for lanes in [&mut self.activations[0], &mut self.targets] {
            for lane in &mut lanes[..3 * blocks] {
                *lane = [0.0; BLOCK];
            }
        }
        for (slot, &index) in batch.iter().enumerate() {
            let (block, lane) = (slot / BLOCK, slot % BLOCK);
            for c in 0..3 {
                self.activations[0][3 * block + c][lane] = samples.inputs[index][c];
                self.targets[3 * block + c][lane] = samples.targets[index][c];
            }
        }
    }
}

/// Forward pass storing every layer's activations, then the output deltas of the loss
/// `Σ|y − t|² / (2n)`; returns `Σ|y − t|²`.
#[inline(always)]
fn forward<S: Simd>(
    s: S,
    layers: &[TrainedLayer],
    buffers: &mut Buffers,
    blocks: usize,
    samples: usize,
) -> f64 {
    for (l, layer) in layers.iter().enumerate() {
        let (inputs, outputs) = buffers.activations.split_at_mut(l + 1);
        let (inputs, outputs) = (&inputs[l], &mut outputs[0]);
        for block in 0..blocks {
            kernel::dense(
                s,
                &layer.weights,
                &layer.bias,
                layer.tanh,
                &inputs[block * layer.inputs..(block + 1) * layer.inputs],
                &mut outputs[block * layer.outputs..(block + 1) * layer.outputs],
            );
        }
    }
    let scale = 1.0 / samples as f32;
    let (outputs, deltas) = (
        &buffers.activations[layers.len()],
        &mut buffers.deltas[layers.len() - 1],
    );
    let mut loss = 0.0;
    for (i, ((y, t), d)) in outputs
        .iter()
        .zip(&buffers.targets)
        .zip(deltas.iter_mut())
        .take(3 * blocks)
        .enumerate()
    {
        let valid = (samples - (i / 3) * BLOCK).min(BLOCK);
        for lane in 0..BLOCK {
            let error = if lane < valid { y[lane] - t[lane] } else { 0.0 };
            d[lane] = error * scale;
            loss += f64::from(error * error);
        }
    }
    loss
}

/// Propagates the output deltas back through the layers and fills every gradient.
#[inline(always)]
fn backward<S: Simd>(s: S, layers: &mut [TrainedLayer], buffers: &mut Buffers, blocks: usize) {
    for l in (0..layers.len()).rev() {
        let layer = &mut layers[l];
        let (n_in, n_out) = (layer.inputs, layer.outputs);
        let (below, this) = buffers.deltas.split_at_mut(l);
        let deltas = &this[0][..blocks * n_out];
        let inputs = &buffers.activations[l][..blocks * n_in];
        let vectors = BLOCK * n_in.div_ceil(8);
        let by_sample = &mut buffers.sample_major[l][..blocks * vectors];
        for (block, out) in inputs
            .chunks_exact(n_in)
            .zip(by_sample.chunks_exact_mut(vectors))
        {
            kernel::sample_major(block, out);
        }
        kernel::weight_gradient(s, deltas, by_sample, &mut layer.weight_grad, n_out);
        kernel::bias_gradient(deltas, &mut layer.bias_grad);
        let Some(previous) = below.last_mut() else {
            continue; // the first layer's inputs are data: no delta needed
        };
        let blocks_in = inputs.chunks_exact(n_in);
        let blocks_delta = deltas
            .chunks_exact(n_out)
            .zip(previous.chunks_exact_mut(n_in));
        for ((delta, delta_in), activation) in blocks_delta.zip(blocks_in) {
            kernel::dense_back(s, &layer.weights, delta, delta_in);
            // The previous layer is tanh.
            kernel::tanh_backward(s, delta_in, activation);
        }
    }
}

/// SplitMix64: a small, fast generator whose stream is fixed by this code, so a seed
/// gives the same network on every build.
#[derive(Clone)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `0..n` (multiply-shift; the bias is below 2^-32 for any slice length).
    fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next()) * n as u128) >> 64) as usize
    }
}

/// Fisher–Yates.
fn shuffle<T>(items: &mut [T], rng: &mut SplitMix64) {
    for i in (1..items.len()).rev() {
        items.swap(i, rng.below(i + 1));
    }
}
