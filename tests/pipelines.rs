//! The shipped pipelines: valid, named as scripts expect, and correct when run on the
//! simulator against its known truth.

mod common;

use std::path::Path;
use std::time::Duration;

use calflow::io::calibration_file::CalibrationFile;
use calflow::pipeline::Pipeline;
use common::*;

const MANIFEST: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn every_shipped_pipeline_is_valid_and_names_its_stages_as_documented() {
    let mut seen = 0;
    for entry in std::fs::read_dir(Path::new(MANIFEST).join("pipelines")).unwrap() {
        let path = entry.unwrap().path();
        let pipeline = Pipeline::load(&path, &[]).unwrap_or_else(|e| panic!("{e}"));
        let names: Vec<&str> = pipeline
            .stages
            .iter()
            .map(|s| s.spec.name.as_str())
            .collect();
        // One sensor's chain is `source` … `correct`; a station's are numbered, `source1` …
        // `correct1`, `source2` …, each named as one sensor's would be.
        let chains: Vec<&str> = names
            .iter()
            .filter_map(|n| n.strip_prefix("source"))
            .filter(|n| n.chars().all(|c| c.is_ascii_digit()))
            .collect();
        assert!(
            !chains.is_empty(),
            "{}: no stage `source` ({names:?})",
            path.display()
        );
        for chain in chains {
            let has = |stage: &str| names.contains(&format!("{stage}{chain}").as_str());
            assert!(
                has("correct"),
                "{}: no stage `correct{chain}`",
                path.display()
            );
            if has("rls") {
                for stage in ["segment", "integrate"] {
                    assert!(has(stage), "{}: no stage `{stage}{chain}`", path.display());
                }
            }
        }
        seen += 1;
    }
    assert!(seen >= 3, "demo, serial-rail and table ship");
}

fn max_abs_diff(a: &CalibrationFile, b: &CalibrationFile) -> (f64, f64, f64) {
    let m = |x: &[[f64; 3]; 3], y: &[[f64; 3]; 3]| {
        (0..9)
            .map(|i| (x[i / 3][i % 3] - y[i / 3][i % 3]).abs())
            .fold(0.0, f64::max)
    };
    let b_diff = (0..3).map(|i| (a.b[i] - b.b[i]).abs()).fold(0.0, f64::max);
    (m(&a.t, &b.t), m(&a.s, &b.s), b_diff)
}

/// The demo as shipped (five stage processes), as fast as possible: the online calibration
/// lands on the simulator's truth, and equals `calflow calibrate` over the same session.
#[test]
fn the_demo_calibrates_online_as_the_offline_command_does() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name("demo");
    let mut run = Running::start(
        dir.path(),
        &Path::new(MANIFEST).join("pipelines/demo.toml"),
        &name,
        &[
            "--set",
            "source.speed=0",
            "--set",
            "source.seed=7",
            "--set",
            "rls.sensor=demo-imu",
        ],
    );
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the demo ends by itself");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    // Run under another name, the demo's files take that name.
    assert!(!dir.path().join("demo-calibration.json").exists());
    let online =
        CalibrationFile::load(&dir.path().join(format!("{name}-calibration.json"))).unwrap();
    // The live file says what it is: sensor, version, time, schema, covariance.
    assert_eq!(online.sensor.as_deref(), Some("demo-imu"));
    assert_eq!(online.schema, calflow::io::calibration_file::SCHEMA);
    assert!(online.created.is_some() && online.calflow_version.is_some());
    assert_eq!(online.covariance.as_ref().unwrap().matrix.len(), 15);
    let truth = CalibrationFile::load(&dir.path().join(format!("{name}-truth.json"))).unwrap();
    let (t, s, b) = max_abs_diff(&online, &truth);
    // Slides and a six-face tumble at 0.02 m/s^2 noise: the posterior std of T is ~6e-5 and of
    // b ~4e-4 (see the estimate's own `std`); 5 sigma.
    assert!(
        t < 3e-4 && s < 5e-5 && b < 2e-3,
        "online vs truth: T {t:e}, S {s:e}, b {b:e}"
    );

    // The same session offline: the simulator is deterministic for a seed.
    let out = calflow(
        dir.path(),
        &[
            "sim",
            "rail",
            "--seed",
            "7",
            "--out",
            "rail.csv",
            "--refs",
            "refs.toml",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let same_refs = std::fs::read_to_string(dir.path().join("refs.toml")).unwrap()
        == std::fs::read_to_string(dir.path().join(format!("{name}-references.toml"))).unwrap();
    assert!(
        same_refs,
        "the sim stage and `calflow sim` simulate the same session"
    );
    let out = calflow(
        dir.path(),
        &[
            "calibrate",
            "--input",
            "rail.csv",
            "--references",
            "refs.toml",
            "--output",
            "offline.json",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let offline = CalibrationFile::load(&dir.path().join("offline.json")).unwrap();
    let (t, s, b) = max_abs_diff(&online, &offline);
    assert!(
        t < 1e-9 && s < 1e-9 && b < 1e-9,
        "online vs offline: T {t:e}, S {s:e}, b {b:e}"
    );
    assert_clean(&name);
}

/// The demo without a single reference, its faces found from the data (`faces = "auto"`):
/// live through the binary as `calflow calibrate --faces auto` does offline, every rest
/// declared, and the status view lists each rest with its face.
#[test]
fn the_demo_finds_its_faces_online_as_the_offline_command_does() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name("faces");
    let pipeline = Path::new(MANIFEST).join("pipelines/demo.toml");
    let mut run = Running::spawn(
        dir.path(),
        &[
            "run",
            &pipeline.display().to_string(),
            "--name",
            &name,
            "--status-every",
            "1",
            "--set",
            "source.speed=0",
            "--set",
            "source.seed=7",
            "--set",
            "rls.references=none",
            "--set",
            "rls.faces=auto",
        ],
        &name,
    );
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the demo ends by itself");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    let online =
        CalibrationFile::load(&dir.path().join(format!("{name}-calibration.json"))).unwrap();
    let rests = online.extra["rests"].as_array().unwrap().clone();
    // 12 slides and 6 turns: 19 rests, on the level rail and the tumble's square faces.
    assert_eq!(rests.len(), 19, "{log}");
    assert!(rests.iter().all(|r| r["by"] == "auto"), "{rests:?}");
    assert_eq!(online.equations["gravity"], 0);
    assert_eq!(online.equations["pose"], 3 * 19);
    // The final view lists them: the first of them and the summary's count.
    assert!(
        log.contains(&format!("[{name}] rests  1 +z auto ")),
        "{log}"
    );
    assert!(
        log.contains("0 marked, 0 rail, 19 auto, 0 undeclared"),
        "{log}"
    );

    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    ok(calflow(
        dir.path(),
        &["sim", "rail", "--seed", "7", "--out", "rail.csv"],
    ));
    ok(calflow(
        dir.path(),
        &[
            "calibrate",
            "--input",
            "rail.csv",
            "--faces",
            "auto",
            "--output",
            "offline.json",
        ],
    ));
    let offline = CalibrationFile::load(&dir.path().join("offline.json")).unwrap();
    let offline_rests = offline.extra["rests"].as_array().unwrap();
    assert_eq!(offline_rests.len(), rests.len());
    for (a, b) in rests.iter().zip(offline_rests) {
        assert_eq!((&a["face"], &a["by"]), (&b["face"], &b["by"]));
        // The CSV keeps 9 decimals: the means, and so the angles, agree to about that.
        let angle = |r: &serde_json::Value| r["angle"].as_f64().unwrap();
        assert!((angle(a) - angle(b)).abs() < 1e-9, "{a} vs {b}");
    }
    let (t, s, b) = max_abs_diff(&online, &offline);
    assert!(
        t < 1e-9 && s < 1e-9 && b < 1e-9,
        "online vs offline: T {t:e}, S {s:e}, b {b:e}"
    );
    // Without `--faces auto` the same file has no face at all: gravity magnitudes only.
    ok(calflow(
        dir.path(),
        &["calibrate", "--input", "rail.csv", "--output", "plain.json"],
    ));
    let plain = CalibrationFile::load(&dir.path().join("plain.json")).unwrap();
    assert_eq!(plain.equations["pose"], 0);
    assert_clean(&name);
}

/// The table workflow: simulate a table-train session, train the paper's network, then run
/// the table pipeline with it: the live inference corrects the verify run far better than
/// the raw sensor.
#[test]
fn the_table_pipeline_runs_a_trained_network_live() {
    let dir = tempfile::tempdir().unwrap();
    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    ok(calflow(
        dir.path(),
        &["sim", "table-train", "--seed", "4", "--out", "train.csv"],
    ));
    ok(calflow(
        dir.path(),
        &["sim", "table-verify", "--seed", "4", "--out", "verify.csv"],
    ));
    ok(calflow(
        dir.path(),
        &[
            "train",
            "--input",
            "train.csv",
            "--output",
            "table-net.json",
            "--epochs",
            "60",
        ],
    ));
    let name = unique_name("table");
    let mut run = Running::start(
        dir.path(),
        &Path::new(MANIFEST).join("pipelines/table.toml"),
        &name,
        &["--set", "source.speed=0", "--set", "session.input=infer"],
    );
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the table run ends by itself");
    assert!(status.success(), "{}", run.stderr());
    let corrected = read_recording(&dir.path().join(format!("{name}-session.csv")));
    let verify = std::fs::read_to_string(dir.path().join("verify.csv")).unwrap();
    let rows: Vec<Vec<f64>> = verify
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(corrected.len(), rows.len(), "every sample inferred");
    let mse = |pick: &dyn Fn(usize) -> [f64; 3]| -> f64 {
        rows.iter()
            .enumerate()
            .map(|(i, r)| {
                let a = pick(i);
                (0..3).map(|k| (a[k] - r[4 + k]).powi(2)).sum::<f64>()
            })
            .sum::<f64>()
            / rows.len() as f64
    };
    let raw = mse(&|i| [rows[i][1], rows[i][2], rows[i][3]]);
    let network = mse(&|i| [corrected[i][1], corrected[i][2], corrected[i][3]]);
    assert!(network < raw / 3.0, "network MSE {network} vs raw {raw}");
    // The table's reference came through the stream, past the network, into the recording
    // (`ref_ax,ref_ay,ref_az` are its last three columns)...
    for (recorded, simulated) in corrected.iter().zip(&rows) {
        let reference = &recorded[recorded.len() - 3..];
        assert!((0..3).all(|k| (reference[k] - simulated[4 + k]).abs() < 1e-8));
    }
    // ...so the live session's recording trains.
    let session = format!("{name}-session.csv");
    let trained = calflow(
        dir.path(),
        &[
            "train",
            "--input",
            &session,
            "--output",
            "session-net.json",
            "--epochs",
            "5",
        ],
    );
    ok(trained);
    assert!(dir.path().join("session-net.json").is_file());
    assert_clean(&name);
}

/// The demo recorded, then replayed from its recording in place of the simulator: the same
/// motions detected, the same calibration.
#[test]
fn a_recorded_session_replays_to_the_same_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let demo = std::fs::read_to_string(Path::new(MANIFEST).join("pipelines/demo.toml")).unwrap();
    let recorded = format!(
        "{demo}\n[stages.session]\nkind = \"record\"\ninput = \"source\"\npath = \"session.csv\"\n"
    );
    let (head, rest) = recorded.split_once("[stages.source]\n").unwrap();
    let (_, tail) = rest.split_once("\n[stages.").unwrap();
    let replayed = format!(
        "{head}[stages.source]\nkind = \"replay\"\npath = \"session.csv\"\nspeed = 0\n\n[stages.{tail}"
    );
    let run = |file: &str, text: &str, sets: &[&str]| {
        let pipeline = dir.path().join(file);
        std::fs::write(&pipeline, text).unwrap();
        let name = unique_name("replay");
        let mut run = Running::start(dir.path(), &pipeline, &name, sets);
        let status = run
            .wait_timeout(Duration::from_secs(60))
            .expect("the run ends by itself");
        assert!(status.success(), "{file}: {}", run.stderr());
        assert_clean(&name);
    };
    let files = [
        "--set",
        "source.references=sim-refs.toml",
        "--set",
        "rls.references=sim-refs.toml",
    ];
    let mut sets = vec!["--set", "source.speed=0", "--set", "rls.output=online.json"];
    sets.extend(files);
    run("recorded.toml", &recorded, &sets);
    // With the references the simulator wrote; recording elsewhere than the file it reads,
    // and keeping the first calibration.
    let sets = [
        "--set",
        "session.path=again.csv",
        "--set",
        "rls.output=replayed.json",
        "--set",
        "rls.references=sim-refs.toml",
    ];
    run("replayed.toml", &replayed, &sets);

    let online = CalibrationFile::load(&dir.path().join("online.json")).unwrap();
    let replayed = CalibrationFile::load(&dir.path().join("replayed.json")).unwrap();
    assert_eq!(
        online.equations, replayed.equations,
        "the same motions and rests"
    );
    // Rows carry 9 decimals, so each axis of a replayed sample is off by at most 5e-10 m/s^2:
    // even were every error the same way, b would move by about that, T and S by that over g
    // and g^2.
    let (t, s, b) = max_abs_diff(&online, &replayed);
    assert!(
        t < 1e-9 && s < 1e-9 && b < 1e-9,
        "recorded vs replayed: T {t:e}, S {s:e}, b {b:e}"
    );
}
