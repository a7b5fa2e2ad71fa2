//! Noise figures from the Allan deviation (docs/noise.md): on simulated static recordings of
//! known white-noise density N and bias random walk K, the estimates lie near the truth and
//! within their stated uncertainties; `calflow allan` writes ALLAN.json and the Kalibr yaml,
//! and refuses, writing nothing, what would give figures the data does not.

mod common;

use calflow::io::allan_file::AllanFile;
use calflow::noise::Recording;
use calflow::sim::{rest, RestConfig, SensorConfig};

const N: f64 = 1e-3;
const K: f64 = 1e-4;

/// The figures of a one-hour static recording at 100 Hz of the sensor of `seed`.
fn one_hour(seed: u64) -> AllanFile {
    let scenario = rest(&RestConfig {
        seed,
        rate: 100.0,
        duration: 3600.0,
        sensor: SensorConfig {
            noise_std: 0.0,
            noise_density: N,
            bias_walk: K,
            ..SensorConfig::default()
        },
        ..RestConfig::default()
    })
    .unwrap();
    let mut recording = Recording::new(1000.0);
    for r in &scenario.readings {
        recording.push(r.t, [r.a.x, r.a.y, r.a.z]).unwrap();
    }
    AllanFile::of(&recording)
}

#[test]
fn one_hour_gives_n_and_k_within_their_bounds_and_intervals() {
    let seeds = [31, 32, 33, 34, 35];
    let (mut n_inside, mut k_inside, mut checks) = (0, 0, 0);
    for seed in seeds {
        let allan = one_hour(seed);
        for (axis, figures) in allan.axes.iter() {
            let n = figures.noise_density.expect("white noise seen");
            let k = figures.random_walk.expect("random walk seen");
            eprintln!(
                "seed {seed} {axis}: N {:.4e} ± {:.1e} ({:+.2} %), K {:.4e} ± {:.1e} ({:+.1} %)",
                n.value,
                n.std,
                100.0 * (n.value / N - 1.0),
                k.value,
                k.std,
                100.0 * (k.value / K - 1.0)
            );
            assert!(
                (n.value / N - 1.0).abs() < 0.10,
                "seed {seed} {axis}: N {n:?}"
            );
            assert!(
                (k.value / K - 1.0).abs() < 0.25,
                "seed {seed} {axis}: K {k:?}"
            );
            // about 95 % intervals: twice the standard deviation
            n_inside += ((n.value - N).abs() <= 2.0 * n.std) as usize;
            k_inside += ((k.value - K).abs() <= 2.0 * k.std) as usize;
            checks += 1;
            // the minimum of N²/τ + K²τ/3 lies at √3·N/K ≈ 17 s
            let b = figures
                .bias_instability
                .expect("a minimum inside the curve");
            assert!((5.0..60.0).contains(&b.tau), "seed {seed} {axis}: {b:?}");
        }
    }
    eprintln!("inside 2σ: N in {n_inside} of {checks}, K in {k_inside} of {checks}");
    assert!(
        n_inside * 5 >= checks * 4,
        "N inside 2σ in {n_inside} of {checks}"
    );
    assert!(
        k_inside * 5 >= checks * 4,
        "K inside 2σ in {k_inside} of {checks}"
    );
}

fn text(output: &std::process::Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// `calflow sim static` of the sensor of `seed` into `DIR/rest.csv`, with `more` arguments.
fn static_recording(dir: &std::path::Path, seed: &str, more: &[&str]) {
    let mut args = vec!["sim", "static", "--seed", seed, "--out", "rest.csv"];
    args.extend(more);
    let out = common::calflow(dir, &args);
    assert!(out.status.success(), "{}", text(&out));
}

/// `DIR/rest.toml`: `rest.csv` replayed (with `source` keys) into an allan stage writing
/// `allan.json` every `every` seconds of recording.
fn live_pipeline(dir: &std::path::Path, source: &str, every: f64) -> std::path::PathBuf {
    let pipeline = dir.join("rest.toml");
    std::fs::write(
        &pipeline,
        format!(
            "name = \"rest\"\n\n[stages.source]\nkind = \"replay\"\npath = \"rest.csv\"\n{source}\n\
             [stages.allan]\nkind = \"allan\"\ninput = \"source\"\noutput = \"allan.json\"\n\
             every = {every:?}\n"
        ),
    )
    .unwrap();
    pipeline
}

#[test]
fn the_command_writes_allan_json_and_the_kalibr_yaml() {
    let dir = tempfile::tempdir().unwrap();
    static_recording(
        dir.path(),
        "3",
        &[
            "--duration",
            "600",
            "--rate",
            "100",
            "--noise",
            "0",
            "--noise-density",
            "0.002",
            "--bias-walk",
            "0.002",
        ],
    );
    let out = common::calflow(
        dir.path(),
        &[
            "allan",
            "--input",
            "rest.csv",
            "--output",
            "allan.json",
            "--kalibr",
            "imu.yaml",
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    let stderr = text(&out);
    assert!(stderr.contains("x: N "), "{stderr}");
    let allan = AllanFile::load(&dir.path().join("allan.json")).unwrap();
    assert_eq!(allan.curve.samples, 60_000);
    let yaml = std::fs::read_to_string(dir.path().join("imu.yaml")).unwrap();
    let value = |key: &str| -> f64 {
        let line = yaml
            .lines()
            .find(|l| l.starts_with(&format!("{key}:")))
            .unwrap_or_else(|| panic!("no {key} in {yaml}"));
        line.split(':')
            .nth(1)
            .unwrap()
            .split('#')
            .next()
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    // the larger axis figure, so at least every axis's
    let largest = |f: &dyn Fn(&calflow::noise::AxisFigures) -> f64| {
        allan.axes.iter().map(|(_, a)| f(a)).fold(0.0, f64::max)
    };
    let density = value("accelerometer_noise_density");
    let walk = value("accelerometer_random_walk");
    assert!((density / largest(&|a| a.noise_density.unwrap().value) - 1.0).abs() < 1e-5);
    assert!((walk / largest(&|a| a.random_walk.unwrap().value) - 1.0).abs() < 1e-5);
    assert!((density / 0.002 - 1.0).abs() < 0.1, "{yaml}");
    assert!((walk / 0.002 - 1.0).abs() < 0.35, "{yaml}");
    assert_eq!(value("update_rate"), 100.0);
}

#[test]
fn what_would_give_figures_the_data_does_not_is_refused_and_nothing_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("allan.json"), "previous").unwrap();
    std::fs::write(d.join("imu.yaml"), "previous").unwrap();
    let unchanged = || {
        assert_eq!(
            std::fs::read_to_string(d.join("allan.json")).unwrap(),
            "previous"
        );
        assert_eq!(
            std::fs::read_to_string(d.join("imu.yaml")).unwrap(),
            "previous"
        );
    };
    let refused = |args: &[&str]| {
        let out = common::calflow(d, args);
        let stderr = text(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
        stderr
    };
    let allan = [
        "allan",
        "--input",
        "rest.csv",
        "--output",
        "allan.json",
        "--kalibr",
        "imu.yaml",
    ];

    // white noise alone: no random walk to give Kalibr
    static_recording(d, "1", &["--duration", "60", "--noise", "0.01"]);
    let err = refused(&allan);
    assert!(err.contains("random walk"), "{err}");
    assert!(err.contains("imu.yaml not written"), "{err}");
    unchanged();

    // a sample missing: the deviation of a broken recording is no deviation
    let csv = std::fs::read_to_string(d.join("rest.csv")).unwrap();
    let mut lines: Vec<&str> = csv.lines().collect();
    lines.remove(1000);
    std::fs::write(d.join("rest.csv"), lines.join("\n")).unwrap();
    let err = refused(&allan);
    assert!(
        err.starts_with("error: rest.csv:1001: gap of 0.020000 s"),
        "{err}"
    );
    unchanged();

    let err = refused(&[
        "allan",
        "--input",
        "rest.csv",
        "--output",
        "allan.json",
        "--max-tau",
        "0",
    ]);
    assert!(
        err.starts_with("error: calflow allan: --max-tau must be above 0"),
        "{err}"
    );
    let err = refused(&["allan", "--input", "rest.csv", "--output", "rest.csv"]);
    assert!(err.starts_with("error: calflow allan:"), "{err}");
    unchanged();
    let leftovers: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 3, "no temporary left: {leftovers:?}");
}

/// Ctrl-C is how a live static recording ends: the allan stage then writes the deviation of
/// everything it received, though no periodic rewrite was due (`every` is an hour).
#[test]
fn a_live_recording_stopped_by_ctrl_c_writes_its_deviation() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    static_recording(d, "4", &["--duration", "600", "--rate", "100"]);
    let pipeline = live_pipeline(d, "", 3600.0);
    let name = common::unique_name("allan_live");
    let mut run = common::Running::start(d, &pipeline, &name, &[]);
    common::wait_listing(d, &name, "the source and allan running", |l| {
        common::is_running(l, "source") && common::is_running(l, "allan")
    });
    // let some samples through (the replay is in real time), then stop the run
    std::thread::sleep(std::time::Duration::from_secs(2));
    assert!(!d.join("allan.json").exists(), "no rewrite was due");
    run.signal(libc::SIGINT);
    let status = run
        .wait_timeout(std::time::Duration::from_secs(20))
        .expect("the run ends");
    assert!(status.success(), "{}", run.stderr());
    let allan = AllanFile::load(&d.join("allan.json")).expect("written at the stop");
    assert!(
        allan.curve.samples > 0 && allan.curve.samples < 60_000,
        "stopped mid-stream: {} samples",
        allan.curve.samples
    );
    assert!((allan.rate - 100.0).abs() < 1e-6, "{}", allan.rate);
    common::assert_clean(&name);
}

/// The allan stage publishes the figures on its `noise` stream each time it rewrites its
/// file: a tap reads them as they grow, the last one the final file's.
#[test]
fn the_stage_publishes_the_figures_as_they_grow() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    static_recording(d, "5", &["--duration", "300", "--rate", "100"]);
    let pipeline = live_pipeline(d, "speed = 30", 60.0);
    let name = common::unique_name("allan_noise");
    let mut run = common::Running::start(d, &pipeline, &name, &[]);
    common::wait_listing(d, &name, "allan running", |l| {
        common::is_running(l, "allan")
    });
    // The stream keeps its history: a tap that joins after the first figures still gets them.
    let out = common::calflow(
        d,
        &[
            "tap",
            "allan/noise",
            "--pipeline",
            &name,
            "--format",
            "json",
            "--count",
            "5",
            "--timeout",
            "30",
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    let status = run
        .wait_timeout(std::time::Duration::from_secs(30))
        .expect("the replay ends");
    assert!(status.success(), "{}", run.stderr());
    let figures: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let times: Vec<f64> = figures.iter().map(|f| f["t"].as_f64().unwrap()).collect();
    assert_eq!(figures.len(), 5, "{times:?}");
    for (k, t) in times[..4].iter().enumerate() {
        let due = 60.0 * (k + 1) as f64;
        assert!(
            (due..due + 1.0).contains(t),
            "figures {k} at {t} s: {times:?}"
        );
    }
    let file = AllanFile::load(&d.join("allan.json")).unwrap();
    let last = &figures[4];
    assert_eq!(last["samples"].as_u64(), Some(file.curve.samples));
    for (name, axis) in file.axes.iter() {
        let n = axis
            .noise_density
            .expect("white noise shows in 5 minutes")
            .value;
        let tapped = last[format!("n_{name}")].as_f64().unwrap();
        assert!((tapped - n).abs() <= 1e-4 * n, "n_{name}: {tapped} vs {n}");
    }
    // And the deviation itself, point by point (printed with five significant digits).
    let taus = last["tau"].as_array().unwrap();
    assert_eq!(taus.len(), file.curve.points.len());
    for (k, point) in file.curve.points.iter().enumerate() {
        let tau = taus[k].as_f64().unwrap();
        let adev = last["adev_z"][k].as_f64().unwrap();
        assert!(
            (tau - point.tau).abs() <= 1e-4 * point.tau,
            "tau {k}: {tau}"
        );
        assert!(
            (adev - point.adev[2]).abs() <= 1e-4 * point.adev[2],
            "adev_z at {tau} s: {adev} vs {}",
            point.adev[2]
        );
    }
    common::assert_clean(&name);
}
