//! The network against table-like data from a known nonlinear sensor: true specific
//! forces in constant-acceleration experiments up to 1.5 g, read through scale,
//! cross-axis, quadratic and bias errors with seeded white noise of 0.02 m/s^2.

use std::path::Path;

use calflow::calib::model::Model;
use calflow::nn::{self, file, Activation, Mode, Network, TrainConfig, TrainMode};
use calflow::runtime::records::Sample;
use calflow::sim::{self, TableConfig, TableRun};
use nalgebra::Vector3;

mod common;
#[allow(dead_code)] // the benchmark's training time and calibration fit
#[path = "support/nn_table.rs"]
mod nn_table;
use nn_table::{fit_calibration, scikit_learn, table_train, table_verify, NOISE_STD};

fn config(mode: TrainMode, epochs: usize) -> TrainConfig {
    TrainConfig {
        mode,
        epochs,
        ..TrainConfig::default()
    }
}

#[test]
fn paper_mode_lowers_the_error_far_below_the_raw_sensor() {
    let rows = table_train(24, 200, 1);
    let report = nn::train(&rows, &config(TrainMode::Paper, 150), None).unwrap();
    let (network, raw) = (report.holdout.network, report.holdout.raw);
    // The raw sensor is off by 0.2-0.5 m/s^2 (scale, bias, quadratic terms). Held-back
    // blocks are experiments the network never saw, so this is interpolation between poses:
    // it must still remove most of the error there and on a sweep over the sphere.
    assert!(
        network.mean_mse() < raw.mean_mse() / 5.0,
        "{network:?} vs raw {raw:?}"
    );
    let verify = nn::evaluate(&report.network, &table_verify(3000, 2), None);
    assert!(
        verify.network.mean_mse() < verify.raw.mean_mse() / 2.0,
        "{verify:?}"
    );
    assert!(verify.network.correlation > 0.999, "{verify:?}");
}

#[test]
fn paper_mode_generalises_to_unseen_table_motion_at_least_as_well_as_scikit_learn() {
    // scikit-learn's MLPRegressor with the same network (benches/nn_reference.py), on
    // simulated sessions of different sensors and pose sets; the verify run is motion
    // neither network saw.
    let python = common::python_with("sklearn", "scikit-learn==1.9.1");
    let dir = tempfile::tempdir().unwrap();
    for (seed, pose_set) in [(11, 0), (31, 2), (5, 8)] {
        let table = TableConfig {
            seed,
            pose_set,
            ..TableConfig::default()
        };
        let train = sim::table(&table, TableRun::Train).unwrap().rows;
        let verify = sim::table(&table, TableRun::Verify).unwrap().rows;
        let report = nn::train(&train, &TrainConfig::default(), None).unwrap();
        let trained = nn::evaluate(&report.network, &verify, None).network;
        let reference = scikit_learn(&python, dir.path(), &train, &verify).unwrap();
        for axis in 0..3 {
            let (mse, r) = (trained.mse[axis], trained.axis_correlation[axis]);
            assert!(
                mse <= reference.mse[axis] && r >= reference.r[axis],
                "session {seed}:{pose_set} axis {axis}: MSE {mse}, R {r} against scikit-learn \
                 {}'s {}, {}",
                reference.version,
                reference.mse[axis],
                reference.r[axis]
            );
        }
    }
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let rows = table_train(24, 40, 3);
    let train = |seed| {
        let config = TrainConfig {
            seed,
            ..config(TrainMode::Paper, 5)
        };
        nn::train(&rows, &config, None).unwrap().network
    };
    assert_eq!(train(7), train(7));
    assert_ne!(train(7), train(8));
}

#[test]
fn residual_mode_is_never_worse_than_the_calibration() {
    let rows = table_train(24, 200, 4);
    let verify = table_verify(3000, 5);
    let good = fit_calibration(&rows);
    // A calibration that only removes the bias leaves scale and quadratic errors to learn.
    let mut crude = Model::identity();
    crude.b = Vector3::new(-0.15, 0.1, -0.2);
    for calibration in [good, crude] {
        let report =
            nn::train(&rows, &config(TrainMode::Residual, 150), Some(&calibration)).unwrap();
        let held = &report.holdout;
        let linear = held.calibration.unwrap();
        assert!(held.network.mean_mse() <= linear.mean_mse(), "{held:?}");
        assert!(
            matches!(report.network.mode(), Mode::Residual { calibration: c } if *c == calibration)
        );
        let verified = nn::evaluate(&report.network, &verify, Some(&calibration));
        let linear = verified.calibration.unwrap();
        assert!(
            verified.network.mean_mse() <= 1.2 * linear.mean_mse(),
            "{verified:?}"
        );
    }
    // On top of a good calibration the result stays within twice the noise variance (the
    // reference is exact, so the noise alone gives NOISE_STD^2 per axis).
    let report = nn::train(&rows, &config(TrainMode::Residual, 150), Some(&good)).unwrap();
    let verified = nn::evaluate(&report.network, &verify, Some(&good));
    for mse in verified.network.mse {
        assert!(mse < 2.0 * NOISE_STD * NOISE_STD, "{verified:?}");
    }
}

#[test]
fn residual_mode_needs_a_calibration() {
    let rows = table_train(24, 10, 6);
    let err = nn::train(&rows, &config(TrainMode::Residual, 1), None).unwrap_err();
    assert!(matches!(err, nn::TrainError::MissingCalibration), "{err}");
}

/// A per-sample forward pass in f64 with the exact tanh, straight from the definition.
fn naive(network: &Network, e: [f64; 3]) -> [f64; 3] {
    let (input, output) = (
        network.input_normalisation(),
        network.output_normalisation(),
    );
    let mut x: Vec<f64> = (0..3)
        .map(|c| (e[c] - input.mean[c]) / input.std[c])
        .collect();
    for layer in network.layers() {
        x = (0..layer.outputs)
            .map(|o| {
                let row = &layer.weights[o * layer.inputs..(o + 1) * layer.inputs];
                let z: f64 = f64::from(layer.bias[o])
                    + row
                        .iter()
                        .zip(&x)
                        .map(|(w, x)| f64::from(*w) * x)
                        .sum::<f64>();
                match layer.activation {
                    Activation::Tanh => z.tanh(),
                    Activation::Linear => z,
                }
            })
            .collect();
    }
    let y = Vector3::from_fn(|c, _| output.mean[c] + output.std[c] * x[c]);
    match network.mode() {
        Mode::Paper => y.into(),
        Mode::Residual { calibration } => (calibration.apply(&Vector3::from(e)) + y).into(),
    }
}

#[test]
fn batched_inference_equals_a_naive_forward_pass() {
    let rows = table_train(24, 40, 7);
    let calibration = fit_calibration(&rows);
    for (mode, cal) in [
        (TrainMode::Paper, None),
        (TrainMode::Residual, Some(&calibration)),
    ] {
        let network = nn::train(&rows, &config(mode, 3), cal).unwrap().network;
        // 37 samples: two full blocks and a partial one.
        let input: Vec<[f64; 3]> = rows.iter().step_by(25).take(37).map(Sample::a).collect();
        let mut output = vec![[0.0; 3]; input.len()];
        network.infer_batch(&input, &mut output);
        for (e, y) in input.iter().zip(&output) {
            let want = naive(&network, *e);
            // f32 arithmetic and the rational tanh (error ~1e-7 per unit) through two
            // layers of 50, de-normalised by ~10 m/s^2: 1e-4 m/s^2 is far above that and
            // far below the noise.
            for c in 0..3 {
                assert!((y[c] - want[c]).abs() < 1e-4, "{y:?} vs {want:?}");
            }
            assert_eq!(network.correct(*e), *y);
        }
    }
}

#[test]
fn network_json_round_trips_and_bad_files_fail_in_one_line() {
    let rows = table_train(24, 20, 8);
    let calibration = fit_calibration(&rows);
    let dir = tempfile::tempdir().unwrap();
    for (mode, cal) in [
        (TrainMode::Paper, None),
        (TrainMode::Residual, Some(&calibration)),
    ] {
        let network = nn::train(&rows, &config(mode, 2), cal).unwrap().network;
        let path = dir.path().join("net.json");
        file::save(&network, &path).unwrap();
        assert_eq!(file::load(&path).unwrap(), network);
    }

    let syntax = file::parse(
        Path::new("n.json"),
        "{\"format\": \"calflow-network\",\n  \"version\": }",
    )
    .unwrap_err()
    .to_string();
    assert!(syntax.starts_with("n.json:2:14: "), "{syntax}");
    assert!(!syntax.contains('\n'), "{syntax}");

    let network = nn::train(&rows, &config(TrainMode::Paper, 1), None)
        .unwrap()
        .network;
    let text = file::to_json(&network);
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["layers"][1]["weights"][3] = serde_json::json!([1.0, 2.0]);
    let shape = file::parse(Path::new("n.json"), &json.to_string())
        .unwrap_err()
        .to_string();
    assert_eq!(
        shape,
        "n.json: `layers[1].weights[3]` has 2 values, row 0 has 50"
    );
    json["layers"][1]["weights"][3] = json["layers"][1]["weights"][2].clone();
    json["layers"][2]["activation"] = "tanh".into();
    let linear = file::parse(Path::new("n.json"), &json.to_string())
        .unwrap_err()
        .to_string();
    assert_eq!(
        linear,
        "n.json: layer 2: is the output layer and must be linear"
    );
    json["layers"][2]["activation"] = "linear".into();
    json["mode"] = "residual".into();
    let mode = file::parse(Path::new("n.json"), &json.to_string())
        .unwrap_err()
        .to_string();
    assert_eq!(mode, "n.json: `mode` \"residual\" needs `calibration`");
}

#[test]
fn train_command_writes_a_network_and_rejects_residual_without_calibration() {
    use calflow::commands::train::{run, ModeArg, TrainArgs};
    let dir = tempfile::tempdir().unwrap();
    let (table, verify, net) = (
        dir.path().join("train.csv"),
        dir.path().join("verify.csv"),
        dir.path().join("net.json"),
    );
    calflow::io::csv::write_table(&table, &table_train(24, 20, 9)).unwrap();
    calflow::io::csv::write_table(&verify, &table_verify(200, 10)).unwrap();
    let mut args = TrainArgs {
        input: table,
        output: net.clone(),
        mode: ModeArg::Residual,
        calibration: None,
        verify: Some(verify),
        epochs: 2,
        learning_rate: 0.1,
        batch_size: 32,
        seed: 1,
    };
    let err = run(&args).unwrap_err().to_string();
    assert!(err.contains("--calibration"), "{err}");
    assert!(!net.exists());
    args.mode = ModeArg::Paper;
    run(&args).unwrap();
    assert_eq!(file::load(&net).unwrap().mode(), &Mode::Paper);
}
