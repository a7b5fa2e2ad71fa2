//! Network JSON: the layers with their weights, the normalisation, the mode and, for a
//! residual network, the calibration it was trained on. Written atomically.
//!
//! ```json
//! {
//!   "format": "calflow-network", "version": 1, "mode": "residual",
//!   "calibration": {"T": [[..],[..],[..]], "S": [[..],[..],[..]], "b": [..], "g": 9.80665},
//!   "input":  {"mean": [..3], "std": [..3]},
//!   "output": {"mean": [..3], "std": [..3]},
//!   "layers": [{"activation": "tanh", "weights": [[..inputs] × outputs], "bias": [..outputs]}, ..]
//! }
//! ```
//! `normalised = (value − mean) / std`; a layer computes `activation(weights · x + bias)`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::network::{Activation, Layer, Mode, Network, Normalisation};
use crate::calib::model::STANDARD_GRAVITY;
use crate::io::calibration_file::CalibrationFile;

const FORMAT: &str = "calflow-network";
const VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum NetworkFileError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}:{column}: {message}")]
    Parse {
        path: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

#[derive(Serialize, Deserialize)]
struct NetworkJson {
    format: String,
    version: u32,
    mode: ModeJson,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    calibration: Option<CalibrationFile>,
    input: NormalisationJson,
    output: NormalisationJson,
    layers: Vec<LayerJson>,
}

#[derive(Serialize, Deserialize, Clone, Copy)]
#[serde(rename_all = "lowercase")]
enum ModeJson {
    Paper,
    Residual,
}

#[derive(Serialize, Deserialize, Clone, Copy)]
#[serde(rename_all = "lowercase")]
enum ActivationJson {
    Tanh,
    Linear,
}

#[derive(Serialize, Deserialize)]
struct NormalisationJson {
    mean: [f64; 3],
    std: [f64; 3],
}

#[derive(Serialize, Deserialize)]
struct LayerJson {
    activation: ActivationJson,
    /// One row per output, one column per input.
    weights: Vec<Vec<f32>>,
    bias: Vec<f32>,
}

/// The network as pretty JSON text.
pub fn to_json(network: &Network) -> String {
    let norm = |n: &Normalisation| NormalisationJson {
        mean: n.mean,
        std: n.std,
    };
    let (mode, calibration) = match network.mode() {
        Mode::Paper => (ModeJson::Paper, None),
        Mode::Residual { calibration } => (
            ModeJson::Residual,
            Some(CalibrationFile::from_model(calibration, STANDARD_GRAVITY)),
        ),
    };
    let layers = network
        .layers()
        .iter()
        .map(|layer| LayerJson {
            activation: match layer.activation {
                Activation::Tanh => ActivationJson::Tanh,
                Activation::Linear => ActivationJson::Linear,
            },
            weights: layer
                .weights
                .chunks(layer.inputs.max(1))
                .map(<[f32]>::to_vec)
                .collect(),
            bias: layer.bias.clone(),
        })
        .collect();
    let json = NetworkJson {
        format: FORMAT.into(),
        version: VERSION,
        mode,
        calibration,
        input: norm(network.input_normalisation()),
        output: norm(network.output_normalisation()),
        layers,
    };
    let mut text = serde_json::to_string_pretty(&json).expect("a network serialises");
    text.push('\n');
    text
}

/// Parses and validates a network; `origin` names the file in errors.
pub fn parse(origin: &Path, text: &str) -> Result<Network, NetworkFileError> {
    let path = origin.display().to_string();
    let json: NetworkJson = serde_json::from_str(text).map_err(|e| {
        // serde_json appends " at line L column C"; the location leads the message instead.
        let message = e.to_string();
        let message = match message.rfind(" at line ") {
            Some(at) => message[..at].to_string(),
            None => message,
        };
        NetworkFileError::Parse {
            path: path.clone(),
            line: e.line(),
            column: e.column(),
            message,
        }
    })?;
    let invalid = |message: String| NetworkFileError::Invalid {
        path: path.clone(),
        message,
    };
    if json.format != FORMAT {
        return Err(invalid(format!(
            "`format` is \"{}\", expected \"{FORMAT}\"",
            json.format
        )));
    }
    if json.version != VERSION {
        return Err(invalid(format!(
            "`version` {} is not supported (this build reads {VERSION})",
            json.version
        )));
    }
    let mode = match (json.mode, json.calibration) {
        (ModeJson::Paper, None) => Mode::Paper,
        (ModeJson::Residual, Some(calibration)) => Mode::Residual {
            calibration: calibration.model(),
        },
        (ModeJson::Paper, Some(_)) => {
            return Err(invalid(
                "`calibration` is given but `mode` is \"paper\"".into(),
            ))
        }
        (ModeJson::Residual, None) => {
            return Err(invalid("`mode` \"residual\" needs `calibration`".into()))
        }
    };
    let mut layers = Vec::with_capacity(json.layers.len());
    for (index, layer) in json.layers.into_iter().enumerate() {
        let inputs = layer.weights.first().map_or(0, Vec::len);
        if let Some(row) = layer.weights.iter().position(|r| r.len() != inputs) {
            return Err(invalid(format!(
                "`layers[{index}].weights[{row}]` has {} values, row 0 has {inputs}",
                layer.weights[row].len()
            )));
        }
        layers.push(Layer {
            inputs,
            outputs: layer.weights.len(),
            activation: match layer.activation {
                ActivationJson::Tanh => Activation::Tanh,
                ActivationJson::Linear => Activation::Linear,
            },
            weights: layer.weights.concat(),
            bias: layer.bias,
        });
    }
    let normalisation = |n: NormalisationJson| Normalisation {
        mean: n.mean,
        std: n.std,
    };
    Network::new(
        layers,
        normalisation(json.input),
        normalisation(json.output),
        mode,
    )
    .map_err(|e| invalid(e.to_string()))
}

pub fn load(path: &Path) -> Result<Network, NetworkFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| NetworkFileError::Read {
        path: path.display().to_string(),
        source,
    })?;
    parse(path, &text)
}

/// Writes the network atomically (temporary file, fsync, rename).
pub fn save(network: &Network, path: &Path) -> Result<(), NetworkFileError> {
    crate::io::atomic::write(path, to_json(network).as_bytes()).map_err(|source| {
        NetworkFileError::Write {
            path: path.display().to_string(),
            source,
        }
    })
}
