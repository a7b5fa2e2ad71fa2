//! Table-like data from a known nonlinear sensor, shared by the network's tests and
//! benchmark: true specific forces in constant-acceleration experiments up to 1.5 g, read
//! through scale, cross-axis, quadratic and bias errors with seeded white noise.

use std::path::Path;
use std::process::Command;

use calflow::calib::model::Model;
use calflow::io::csv::write_table;
use calflow::runtime::records::Sample;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

pub const G: f64 = 9.80665;
pub const NOISE_STD: f64 = 0.02;

/// A small deterministic generator for the test data (SplitMix64 + Box–Muller).
struct Rng(u64);

impl Rng {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u, v) = (1.0 - self.unit(), self.unit());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// The sensor: `E = K·a + Q·(a∘a) + offset + noise`.
fn read(a: Vector3<f64>, rng: &mut Rng) -> [f64; 3] {
    let k = Matrix3::new(1.02, 0.015, -0.01, 0.008, 0.97, 0.02, -0.012, 0.01, 1.01);
    let q = Vector3::new(0.002, -0.003, 0.0015);
    let offset = Vector3::new(0.15, -0.1, 0.2);
    let noise = Vector3::from_fn(|_, _| NOISE_STD * rng.normal());
    (k * a + q.component_mul(&a.component_mul(&a)) + offset + noise).into()
}

/// `experiments` constant specific forces (random directions, 1 to 1.5 g), `per` samples each.
pub fn table_train(experiments: usize, per: usize, seed: u64) -> Vec<Sample> {
    let mut rng = Rng(seed);
    let mut rows = Vec::new();
    for _ in 0..experiments {
        let direction = Vector3::from_fn(|_, _| rng.normal())
            .try_normalize(1e-9)
            .unwrap_or(Vector3::z());
        let a = direction * G * (1.0 + 0.5 * rng.unit());
        for _ in 0..per {
            let t = rows.len() as f64 * 0.01;
            rows.push(Sample::with_reference(t, read(a, &mut rng), a.into()));
        }
    }
    rows
}

/// A periodically varying specific force sweeping the sphere, magnitude 1 to 1.5 g.
pub fn table_verify(samples: usize, seed: u64) -> Vec<Sample> {
    let mut rng = Rng(seed);
    (0..samples)
        .map(|i| {
            let t = i as f64 * 0.01;
            let (theta, phi) = (0.3 * t, 0.71 * t);
            let magnitude = G * (1.25 + 0.25 * (0.13 * t).sin());
            let a = magnitude
                * Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
            Sample::with_reference(t, read(a, &mut rng), a.into())
        })
        .collect()
}

/// The least-squares linear calibration `a = T·E + diag(S)·(E∘E) + b` of `rows`.
pub fn fit_calibration(rows: &[Sample]) -> Model {
    let design = DMatrix::from_fn(rows.len(), 7, |r, c| {
        let e = rows[r].a();
        match c {
            0..=2 => e[c],
            3..=5 => e[c - 3] * e[c - 3],
            _ => 1.0,
        }
    });
    let mut model = Model::identity();
    for axis in 0..3 {
        let target = DVector::from_fn(rows.len(), |r, _| rows[r].reference()[axis]);
        let theta = design
            .clone()
            .svd(true, true)
            .solve(&target, 1e-12)
            .unwrap();
        for c in 0..3 {
            model.t[(axis, c)] = theta[c];
        }
        model.s[(axis, axis)] = theta[3 + axis];
        model.b[axis] = theta[6];
    }
    model
}

/// What one trainer did on one session: training CPU seconds, and per axis the MSE and the
/// correlation of output and reference on the verify rows.
pub struct Trained {
    /// The trainer's version: calflow's, or scikit-learn's for a reference run.
    pub version: String,
    pub seconds: f64,
    pub mse: [f64; 3],
    pub r: [f64; 3],
}

/// scikit-learn's MLPRegressor with the paper's network (`benches/nn_reference.py`) run by
/// `python` on the session's rows, the CSVs written into `dir`.
pub fn scikit_learn(
    python: &Path,
    dir: &Path,
    train: &[Sample],
    verify: &[Sample],
) -> Result<Trained, String> {
    let (train_csv, verify_csv) = (dir.join("train.csv"), dir.join("verify.csv"));
    write_table(&train_csv, train).map_err(|e| e.to_string())?;
    write_table(&verify_csv, verify).map_err(|e| e.to_string())?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/nn_reference.py");
    let output = Command::new(python)
        .arg(script)
        .arg(&train_csv)
        .arg("--verify")
        .arg(&verify_csv)
        // One core, as the Rust side uses.
        .env("OMP_NUM_THREADS", "1")
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !output.status.success() {
        return Err(String::from_utf8_lossy(&output.stderr).trim().to_string());
    }
    let line = String::from_utf8_lossy(&output.stdout);
    let json: serde_json::Value = serde_json::from_str(line.trim()).map_err(|e| e.to_string())?;
    let three = |key: &str| -> Result<[f64; 3], String> {
        let values: Option<Vec<f64>> = json[key]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_f64()).collect());
        values
            .and_then(|v| v.try_into().ok())
            .ok_or(format!("reference printed no `{key}`"))
    };
    Ok(Trained {
        version: json["sklearn_version"].as_str().unwrap_or("?").to_string(),
        seconds: json["train_cpu_seconds"]
            .as_f64()
            .ok_or("reference printed no `train_cpu_seconds`")?,
        mse: three("verify_mse")?,
        r: three("verify_r")?,
    })
}
