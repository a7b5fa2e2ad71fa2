//! Issue 14's acceptance, through the real binary: a session of rail slides and the six-face
//! tumble at 25 °C, then six-face rounds while a chamber ramps from 10 to 50 °C (`calflow sim
//! thermal`), calibrated with `--thermal linear`, corrects specific forces in every direction
//! and up to 1.5 g to 0.002 m/s² per axis at 10, 30 and 50 °C (`calflow apply`, each sample at
//! its own temperature), where a calibration made at 25 °C only is off by several times more.
//! A thermal calibration refuses samples without a temperature and flags the ones outside the
//! range it was estimated over.

mod common;

use std::path::Path;

use calflow::io::csv::{self, Layout, Units};
use calflow::runtime::records::{flags, Sample};
use calflow::sim::{Sensor, Truth};
use common::{assert_clean, calflow, unique_name};
use nalgebra::Vector3;

const SEED: &str = "1414";
const G: f64 = 9.80665;

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = calflow(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "calflow {args:?} failed: {stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned() + &stderr
}

/// SplitMix64: directions and magnitudes of the check, seeded.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn direction(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(self.uniform(), self.uniform(), self.uniform()) * 2.0
                - Vector3::repeat(1.0);
            if v.norm() > 0.1 && v.norm() <= 1.0 {
                return v.normalize();
            }
        }
    }
}

/// Specific forces in random directions with magnitudes up to 1.5 g, read by the true sensor
/// at `temp` without noise, written as `name` (every sample column, `temp` and `flags`
/// among them); returns the true forces.
fn check_samples(dir: &Path, truth: &Truth, temp: f64, name: &str) -> Vec<Vector3<f64>> {
    let sensor = Sensor::with_truth(truth.model, 0.0, 0.0, 0).unwrap();
    let mut rng = Rng(7);
    let forces: Vec<Vector3<f64>> = (0..2000)
        .map(|_| rng.direction() * (1.5 * G * rng.uniform()))
        .collect();
    let samples: Vec<Sample> = forces
        .iter()
        .enumerate()
        .map(|(k, a)| {
            let e = sensor.noiseless_at(a, temp);
            let mut sample = Sample::new(k as f64 * 0.01, [e.x, e.y, e.z]);
            sample.temp = temp;
            sample
        })
        .collect();
    csv::write_samples(&dir.join(name), &Layout::stream(), &samples).unwrap();
    forces
}

/// `calflow apply` of `calibration` to `input`: the corrected samples.
fn apply(dir: &Path, calibration: &str, input: &str) -> Vec<Sample> {
    let output = format!("{calibration}-{input}");
    ok(
        dir,
        &[
            "apply",
            "--calibration",
            calibration,
            "--input",
            input,
            "--output",
            &output,
        ],
    );
    csv::read(&dir.join(output), Units::MetresPerSecond2)
        .unwrap()
        .samples
}

/// `calflow calibrate --thermal THERMAL` of `session.csv` with `refs.toml` into `output`: its
/// summary.
fn calibrate_thermal(dir: &Path, thermal: &str, output: &str) -> String {
    ok(
        dir,
        &[
            "calibrate",
            "--input",
            "session.csv",
            "--references",
            "refs.toml",
            "--thermal",
            thermal,
            "--output",
            output,
        ],
    )
}

/// Per-axis RMS of corrected minus true.
fn error_rms(corrected: &[Sample], forces: &[Vector3<f64>]) -> Vector3<f64> {
    assert_eq!(corrected.len(), forces.len());
    let sum: Vector3<f64> = corrected
        .iter()
        .zip(forces)
        .map(|(s, a)| (Vector3::from(s.a()) - a).map(|e| e * e))
        .sum();
    (sum / forces.len() as f64).map(f64::sqrt)
}

#[test]
fn a_thermal_calibration_holds_from_10_to_50_degrees() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    ok(
        dir,
        &[
            "sim",
            "thermal",
            "--seed",
            SEED,
            "--out",
            "session.csv",
            "--truth",
            "truth.json",
            "--refs",
            "refs.toml",
        ],
    );
    let summary = calibrate_thermal(dir, "linear", "thermal.json");
    assert!(
        summary.contains("thermal (linear): about T_ref = 25.00 °C"),
        "{summary}"
    );
    // The same sensor on the rail at 25 °C only (the truth's T_ref): no drift to see.
    ok(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            SEED,
            "--out",
            "rail.csv",
            "--refs",
            "rail.toml",
        ],
    );
    ok(
        dir,
        &[
            "calibrate",
            "--input",
            "rail.csv",
            "--references",
            "rail.toml",
            "--output",
            "at25.json",
        ],
    );
    let truth = Truth::load(&dir.join("truth.json")).unwrap();
    let drift = truth
        .model
        .thermal
        .expect("the truth file carries the drift");
    assert_eq!(drift.t_ref, 25.0);

    let file =
        calflow::io::calibration_file::CalibrationFile::load(&dir.join("thermal.json")).unwrap();
    assert_eq!(file.schema, calflow::io::calibration_file::THERMAL_SCHEMA);
    let range = file.thermal.as_ref().unwrap().range.unwrap();
    assert!(
        range[0] <= 10.0 + 1e-9 && range[1] >= 50.0 - 1e-9,
        "{range:?}"
    );

    for temp in [10.0, 30.0, 50.0] {
        let name = format!("check{temp}.csv");
        let forces = check_samples(dir, &truth, temp, &name);
        let thermal = error_rms(&apply(dir, "thermal.json", &name), &forces);
        let at25 = error_rms(&apply(dir, "at25.json", &name), &forces);
        eprintln!("{temp} °C: thermal {thermal:?}, 25 °C only {at25:?}");
        assert!(thermal.max() <= 0.002, "{temp} °C: {thermal}");
        if temp != 30.0 {
            // At the ends the 25 °C calibration is 15 °C or more from where it was made.
            assert!(at25.max() >= 0.02, "{temp} °C: {at25}");
            assert!(
                at25.max() >= 10.0 * thermal.max(),
                "{temp} °C: {at25} vs {thermal}"
            );
        }
    }
}

#[test]
fn a_thermal_calibration_refuses_samples_without_temperature_and_flags_the_range() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    ok(
        dir,
        &[
            "sim",
            "thermal",
            "--seed",
            "1415",
            "--chamber-rate",
            "8",
            "--out",
            "session.csv",
            "--truth",
            "truth.json",
            "--refs",
            "refs.toml",
        ],
    );
    calibrate_thermal(dir, "quadratic", "cal.json");
    let truth = Truth::load(&dir.join("truth.json")).unwrap();
    check_samples(dir, &truth, 55.0, "hot.csv");
    check_samples(dir, &truth, 30.0, "mild.csv");
    let flagged = |samples: &[Sample]| {
        samples
            .iter()
            .filter(|s| s.flags & flags::OUTSIDE_TEMPERATURE_RANGE != 0)
            .count()
    };
    let hot = apply(dir, "cal.json", "hot.csv");
    assert_eq!(flagged(&hot), hot.len());
    assert!(hot.iter().all(|s| s.flags & flags::CORRECTED != 0));
    assert_eq!(flagged(&apply(dir, "cal.json", "mild.csv")), 0);

    // Live, the status view counts the samples corrected outside the range: every hot one,
    // no mild one.
    let live = |input: &str| {
        std::fs::write(
            dir.join("view.toml"),
            format!(
                "[stages.source]\nkind = \"replay\"\npath = \"{input}\"\nspeed = 0\n\n\
                 [stages.correct]\nkind = \"correct\"\ninput = \"source\"\ncalibration = \"cal.json\"\n"
            ),
        )
        .unwrap();
        let name = unique_name("thermal_view");
        let out = calflow(
            dir,
            &["run", "view.toml", "--name", &name, "--status-every", "0.2"],
        );
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{stderr}");
        assert_clean(&name);
        stderr
    };
    let view = live("hot.csv");
    let counted = format!(
        "temperature: {} samples corrected outside the calibration's range",
        hot.len()
    );
    assert!(view.contains(&counted), "no `{counted}` in:\n{view}");
    let view = live("mild.csv");
    assert!(!view.contains("outside the calibration's range"), "{view}");

    // The same samples without their temperature: one line naming the sample.
    std::fs::write(dir.join("bare.csv"), "t,ax,ay,az\n0.0,0.1,0.2,9.8\n").unwrap();
    let out = calflow(
        dir,
        &[
            "apply",
            "--calibration",
            "cal.json",
            "--input",
            "bare.csv",
            "--output",
            "o.csv",
        ],
    );
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    assert!(
        lines[0].contains("bare.csv: sample 1 (t = 0 s) has no temperature, and the calibration is thermal (cal.json has `thermal`"),
        "{stderr}"
    );
    assert!(!dir.join("o.csv").exists());
    // And calibrating such a file with --thermal is refused the same way.
    let out = calflow(
        dir,
        &[
            "calibrate",
            "--input",
            "bare.csv",
            "--thermal",
            "linear",
            "--output",
            "c.json",
        ],
    );
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--thermal linear needs every sample's temperature"),
        "{stderr}"
    );

    // A live `correct` stage given the file ends the run at once on such a sample, naming
    // it, rather than pass it on uncorrected or restart into it again.
    let rows: String = (0..400)
        .map(|k| format!("{:.3},0.1,0.2,9.8\n", k as f64 * 0.005))
        .collect();
    std::fs::write(dir.join("bare.csv"), format!("t,ax,ay,az\n{rows}")).unwrap();
    std::fs::write(
        dir.join("live.toml"),
        "[stages.source]\nkind = \"replay\"\npath = \"bare.csv\"\n\n\
         [stages.correct]\nkind = \"correct\"\ninput = \"source\"\ncalibration = \"cal.json\"\n",
    )
    .unwrap();
    let name = unique_name("thermal_live");
    let started = std::time::Instant::now();
    let out = calflow(
        dir,
        &["run", "live.toml", "--name", &name, "--status-every", "0"],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        started.elapsed() < std::time::Duration::from_secs(10),
        "{stderr}"
    );
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains("`correct`") && last.contains("sample 1 (t = 0 s) has no temperature"),
        "{stderr}"
    );
    assert!(!stderr.contains("restart"), "{stderr}");
    assert_clean(&name);
}

/// The shipped thermal pipeline, live: its estimate equals `calflow calibrate --thermal linear`
/// over the same session, and `correct` takes the estimator's thermal terms from the live
/// record, each sample at its own temperature: over the last round, at 50 °C, the corrected
/// stream is what `calflow apply` of the final calibration gives, where the same estimate
/// taken at T_ref is off by far more. Samples hotter than the rests seen so far, during the
/// ramp, are flagged.
#[test]
fn the_thermal_pipeline_corrects_live_with_the_thermal_terms() {
    use calflow::io::calibration_file::CalibrationFile;
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let name = unique_name("thermal_pipeline");
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/thermal.toml");
    let text = std::fs::read_to_string(shipped).unwrap()
        + "\n[stages.sink]\nkind = \"record\"\ninput = \"correct\"\npath = \"corrected.csv\"\n";
    std::fs::write(dir.join("thermal.toml"), text).unwrap();
    let pipeline = dir.join("thermal.toml").display().to_string();
    let mut run = common::Running::spawn(
        dir,
        &[
            "run",
            &pipeline,
            "--name",
            &name,
            "--status-every",
            "2",
            "--set",
            "source.speed=80",
        ],
        &name,
    );
    let status = run
        .wait_timeout(std::time::Duration::from_secs(120))
        .expect("the thermal pipeline ends by itself");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    assert_clean(&name);
    // The view's last block: the thermal terms, and the 157 rests counted, not listed.
    for line in [
        "thermal linear, about T_ref 25.00 °C; rests 10.0–50.0 °C",
        "dT/°C  +1.77",
        "rests  157 with a face (+x 24, +y 24, +z 37, -x 24, -y 24, -z 24)",
    ] {
        assert!(log.contains(&format!("[{name}] {line}")), "{line}: {log}");
    }

    ok(
        dir,
        &[
            "sim",
            "thermal",
            "--seed",
            "1",
            "--out",
            "session.csv",
            "--refs",
            "refs.toml",
        ],
    );
    let references = |file: &str| std::fs::read_to_string(dir.join(file)).unwrap();
    assert_eq!(
        references("refs.toml"),
        references(&format!("{name}-references.toml")),
        "the sim stage's thermal scenario is `calflow sim thermal`'s"
    );
    calibrate_thermal(dir, "linear", "offline.json");
    let online = CalibrationFile::load(&dir.join(format!("{name}-calibration.json"))).unwrap();
    let offline = CalibrationFile::load(&dir.join("offline.json")).unwrap();
    let theta = |file: &CalibrationFile| {
        let thermal = file.thermal.clone().expect("thermal terms");
        let mut theta: Vec<f64> = (file.t.iter().flatten())
            .chain(file.s.iter().flatten())
            .chain(&file.b)
            .copied()
            .collect();
        theta.extend(thermal.scale.iter().chain(&thermal.bias));
        theta.push(thermal.t_ref);
        theta
    };
    let largest = theta(&online)
        .iter()
        .zip(theta(&offline))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(largest < 1e-12, "online vs offline: {largest:e}");

    let live = csv::read(&dir.join("corrected.csv"), Units::MetresPerSecond2)
        .unwrap()
        .samples;
    let raw = csv::read(&dir.join("session.csv"), Units::MetresPerSecond2)
        .unwrap()
        .samples;
    let applied = apply(dir, "offline.json", "session.csv");
    assert_eq!(live.len(), raw.len());
    let mut at_t_ref = offline.model();
    at_t_ref.thermal = None;
    let last_round = live.len() - 20 * 200..live.len();
    let (mut thermal, mut untempered) = (0.0f64, 0.0f64);
    for k in last_round {
        assert!(
            raw[k].temp > 49.0,
            "the last round is at 50 °C: {}",
            raw[k].temp
        );
        assert_ne!(live[k].flags & flags::CORRECTED, 0, "sample {k}");
        let a = Vector3::from(live[k].a());
        thermal = thermal.max((a - Vector3::from(applied[k].a())).amax());
        let plain = at_t_ref.apply(&Vector3::from(raw[k].a()));
        untempered = untempered.max((a - plain).amax());
    }
    eprintln!("last round: live vs applied {thermal:e}, vs the estimate at T_ref {untempered:e}");
    assert!(thermal < 2e-3, "{thermal:e}");
    assert!(
        untempered > 0.02 && untempered > 10.0 * thermal,
        "{untempered:e} vs {thermal:e}"
    );
    let flagged = live
        .iter()
        .filter(|s| s.flags & flags::OUTSIDE_TEMPERATURE_RANGE != 0)
        .count();
    assert!(flagged > 0, "no sample outside the live range was flagged");
}

/// A sensor in service: the thermal session looped, without references, faces found from
/// the data. Every pass's rests add their equations at their own temperatures (the estimate
/// keeps refining, pass after pass), and the thermal terms land on the simulator's truth.
#[test]
fn a_looped_thermal_pipeline_keeps_refining_from_its_rests() {
    use calflow::io::calibration_file::CalibrationFile;
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let name = unique_name("thermal_loop");
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/thermal.toml");
    let mut run = common::Running::start(
        dir,
        &shipped,
        &name,
        &[
            "--set",
            "source.speed=160",
            "--set",
            "source.loop=true",
            "--set",
            "rls.references=none",
            "--set",
            "rls.faces=auto",
        ],
    );
    let file = dir.join(format!("{name}-calibration.json"));
    // One pass is 157 rests; wait for the estimate to have rests of a third pass.
    let refined = common::eventually(std::time::Duration::from_secs(90), || {
        CalibrationFile::load(&file)
            .is_ok_and(|f| f.equations["rests"].as_u64().unwrap_or(0) > 2 * 157)
    });
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(std::time::Duration::from_secs(30));
    let log = run.stderr();
    assert!(refined, "{log}");
    assert!(status.is_some_and(|s| s.success()), "{status:?}: {log}");
    assert_clean(&name);
    let online = CalibrationFile::load(&file).unwrap();
    let truth = CalibrationFile::load(&dir.join(format!("{name}-truth.json"))).unwrap();
    let (online_thermal, truth_thermal) = (online.thermal.unwrap(), truth.thermal.unwrap());
    let std = &online.std["thermal"];
    for axis in 0..3 {
        for (key, estimate, true_value) in [
            (
                "scale",
                online_thermal.scale[axis],
                truth_thermal.scale[axis],
            ),
            ("bias", online_thermal.bias[axis], truth_thermal.bias[axis]),
        ] {
            let sigma = std[key][axis].as_f64().unwrap();
            assert!(
                (estimate - true_value).abs() < 6.0 * sigma,
                "{key}[{axis}]: {estimate:e} vs the truth's {true_value:e} (σ {sigma:e})"
            );
        }
    }
    assert_eq!(online_thermal.range, Some([10.0, 50.0]));
}
