//! Calibration accuracy on simulator seeds no test is tuned on (docs/method.md §7, issue "Online
//! calibration"): run with `cargo bench --bench accuracy`.
//!
//! - Rail slides plus a six-face tumble (0.02 m/s^2 noise, 200 Hz, quadratic model): the
//!   corrected error RMS per axis over directions and magnitudes up to 1.5 g.
//! - Rail slides only (the paper's own method): the quadratic estimator against a linear
//!   batch least-squares fit of the same equations.
//! - The recursive solution against batch least squares over the same equations.
//! - The table-verify run of the same sensor corrected by each calibration: per-axis MSE
//!   beside the paper's Table 1.

use calflow::calib::batch;
use calflow::calib::calibrator::{calibrate_recording, OfflineConfig};
use calflow::calib::model::{Model, STANDARD_GRAVITY};
use calflow::calib::params::{ModelKind, Prior};
use calflow::sim::{self, RailConfig, Sensor, SensorConfig, TableConfig, TableRun};
use nalgebra::Vector3;

const SEEDS: std::ops::Range<u64> = 100..106;

/// RMS per axis of `model(E) − a` over a sphere of directions at 0.25 g .. 1.5 g.
fn error_rms(model: &Model, truth: &Model) -> [f64; 3] {
    let sensor = Sensor::with_truth(*truth, 0.0, 0.0, 0).expect("a valid truth");
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for i in 0..24 {
        for j in 0..12 {
            let (az, el) = (
                i as f64 * std::f64::consts::TAU / 24.0,
                (j as f64 + 0.5) / 12.0 * std::f64::consts::PI,
            );
            let u = Vector3::new(el.sin() * az.cos(), el.sin() * az.sin(), el.cos());
            for m in [0.25, 0.5, 0.75, 1.0, 1.25, 1.5] {
                let a = u * m * STANDARD_GRAVITY;
                let e = model.apply(&sensor.noiseless(&a)) - a;
                for k in 0..3 {
                    sum[k] += e[k] * e[k];
                }
                n += 1.0;
            }
        }
    }
    sum.map(|s| (s / n).sqrt())
}

fn verify_mse(model: &Model, seed: u64) -> [f64; 3] {
    let run = sim::table(
        &TableConfig {
            seed,
            ..TableConfig::default()
        },
        TableRun::Verify,
    )
    .expect("table run");
    let mut sum = [0.0; 3];
    for row in &run.rows {
        let a = model.apply(&Vector3::from(row.a()));
        for k in 0..3 {
            sum[k] += (a[k] - row.reference()[k]).powi(2);
        }
    }
    sum.map(|s| s / run.rows.len() as f64)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn fmt3(v: [f64; 3]) -> String {
    format!("{:.2e} / {:.2e} / {:.2e}", v[0], v[1], v[2])
}

struct Case {
    rms: [f64; 3],
    mse: [f64; 3],
    rls_vs_batch: f64,
}

fn calibrate(seed: u64, tumble: bool, kind: ModelKind) -> (Case, Model) {
    let scenario = sim::rail(&RailConfig {
        seed,
        tumble,
        sensor: SensorConfig::default(),
        ..RailConfig::default()
    })
    .expect("rail run");
    let mut config = OfflineConfig::default();
    config.calibrator.model = kind;
    let calibrator =
        calibrate_recording(&scenario.readings, &scenario.references, &config).expect("calibrates");
    let model = calibrator.model();
    let rows: Vec<_> = calibrator.rows().cloned().collect();
    let batch = batch::solve(kind, &Prior::default(), &rows).expect("batch solves");
    let theta = kind.theta(&model);
    let scale = batch.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let rel = theta
        .iter()
        .zip(&batch)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
        / scale;
    let truth = scenario.truth.model;
    (
        Case {
            rms: error_rms(&model, &truth),
            mse: verify_mse(&model, seed),
            rls_vs_batch: rel,
        },
        truth,
    )
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return; // `cargo test --benches` asks for a listing; nothing to list.
    }
    println!("Calibration accuracy, simulator seeds {SEEDS:?} (medians; RMS in m/s^2, MSE in (m/s^2)^2)\n");
    println!("| scenario | model | corrected error RMS x / y / z | verify MSE x / y / z | RLS vs batch (rel.) |");
    println!("|---|---|---|---|---|");
    let cases = [
        ("rail + six-face tumble", true, ModelKind::Quadratic),
        ("rail + six-face tumble", true, ModelKind::Linear),
        ("rail slides only", false, ModelKind::Quadratic),
        ("rail slides only", false, ModelKind::Linear),
    ];
    let mut raw_mse = Vec::new();
    for (label, tumble, kind) in cases {
        let runs: Vec<(Case, Model)> = SEEDS.map(|seed| calibrate(seed, tumble, kind)).collect();
        let pick = |f: &dyn Fn(&Case) -> [f64; 3]| -> [f64; 3] {
            [0, 1, 2].map(|k| median(runs.iter().map(|(c, _)| f(c)[k]).collect()))
        };
        let worst_rel = runs.iter().map(|(c, _)| c.rls_vs_batch).fold(0.0, f64::max);
        println!(
            "| {label} | {} | {} | {} | {worst_rel:.1e} (worst) |",
            kind.name(),
            fmt3(pick(&|c| c.rms)),
            fmt3(pick(&|c| c.mse)),
        );
        if raw_mse.is_empty() {
            raw_mse = SEEDS
                .map(|seed| verify_mse(&Model::identity(), seed))
                .collect();
        }
    }
    let raw = [0, 1, 2].map(|k| median(raw_mse.iter().map(|m| m[k]).collect()));
    println!("| uncalibrated sensor | — | — | {} | — |", fmt3(raw));
    println!(
        "| paper, Table 1 (network vs linear method) | — | — | 1.45e-3 / 5.76e-3 / 3.15e-2 | — |"
    );
}
