//! `calflow report` from a simulator session, through the real binary: the page has every
//! section and figure, the figures are written as files, and its numbers are the library's.

mod common;

use std::path::Path;

use calflow::io::calibration_file::CalibrationFile;
use calflow::io::csv::{read_readings, Units};
use calflow::nn::metrics::Metrics;
use calflow::sim::Truth;
use common::calflow;

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = calflow(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "calflow {args:?} failed: {stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A rail session with the sensor's truth, and its offline calibration.
fn session(dir: &Path) {
    ok(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            "3",
            "--out",
            "r.csv",
            "--truth",
            "t.json",
            "--refs",
            "refs.toml",
        ],
    );
    ok(
        dir,
        &[
            "calibrate",
            "--input",
            "r.csv",
            "--references",
            "refs.toml",
            "--output",
            "c.json",
            "--sensor",
            "imu-0042",
        ],
    );
}

#[test]
fn report_has_every_figure_and_the_library_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    let stdout = ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--recording",
            "r.csv",
            "--references",
            "refs.toml",
            "--verify",
            "r.csv",
            "--truth",
            "t.json",
            "--output",
            "report.html",
            "--figures",
            "figs",
            "--format",
            "png",
        ],
    );
    assert!(stdout.contains("wrote report.html (5 figures)"), "{stdout}");
    let html = std::fs::read_to_string(d.join("report.html")).unwrap();
    for id in [
        "summary",
        "table1",
        "uncertainty",
        "convergence",
        "residuals",
        "segments",
        "verify",
    ] {
        assert!(
            html.contains(&format!("<section id=\"{id}\"")),
            "no section {id}"
        );
    }
    assert_eq!(html.matches("<svg").count(), 5, "five inline figures");
    assert!(
        !html.contains("<section id=\"thermal\""),
        "a temperature figure without thermal terms"
    );
    assert!(!html.contains("src=\"http"), "self-contained");
    // One convergence panel per parameter of the quadratic model, against the truth.
    for name in ["T_xx", "T_zy", "S_yy", "b_z"] {
        assert!(
            html.contains(&format!("{name} − truth;")),
            "no panel {name}"
        );
    }
    // The header says whose calibration this is, from what and when.
    assert!(html.contains("<h1>Calibration report: imu-0042</h1>"));
    for field in [
        "sensor",
        "session",
        "calibrated",
        "calibration file",
        "report",
    ] {
        assert!(
            html.contains(&format!("<td><b>{field}</b></td>")),
            "header {field}"
        );
    }
    assert!(html.contains("r.csv (SHA-256 "), "session hash");
    assert!(
        !html.contains("id=\"hash\""),
        "the recording is the session"
    );
    // Units and one format per parameter group; counts in words.
    assert!(html.contains("<td class=\"name\">1/(m/s²)</td>"));
    assert!(
        !html.contains("e0<") && !html.contains("e-1<"),
        "no mixed formats"
    );
    assert!(html.contains("slide position rows"), "equations in words");
    assert!(!html.contains("motions_without_reference"), "no raw keys");
    // Every figure's axes are described, with units.
    for desc in [
        "residual, mm",
        "residual, mm/s²",
        "reading, m/s²",
        "error, m/s²",
        "time, s",
    ] {
        assert!(html.contains(desc), "axis {desc}");
    }
    assert!(html.contains("RMS "), "verify legend has the RMS");
    for figure in [
        "uncertainty",
        "convergence",
        "residuals",
        "segments",
        "verify",
    ] {
        let png = std::fs::read(d.join("figs").join(format!("{figure}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{figure}.png is a PNG");
        assert!(png.len() > 10_000, "{figure}.png has content");
    }

    // The replay reproduces the file's estimate: both come from the same equations.
    let replay = html.split("largest difference ").nth(1).unwrap();
    let disagreement: f64 = replay.split(')').next().unwrap().parse().unwrap();
    assert!(disagreement < 1e-9, "{disagreement}");
    // 19 rests and 12 slides: 36 slide, 36 velocity and 57 pose rows.
    assert!(
        html.contains("The figures replay r.csv: 129 equations"),
        "{replay}"
    );

    // Table 1: the MSE the library computes, and the calibration beats the raw readings.
    let readings = read_readings(&d.join("r.csv"), Units::default()).unwrap();
    let truth = Truth::load(&d.join("t.json")).unwrap();
    let model = CalibrationFile::load(&d.join("c.json")).unwrap().model();
    let reference: Vec<[f64; 3]> = readings
        .iter()
        .map(|r| truth.model.apply(&r.a).into())
        .collect();
    let raw: Vec<[f64; 3]> = readings.iter().map(|r| r.a.into()).collect();
    let corrected: Vec<[f64; 3]> = readings.iter().map(|r| model.apply(&r.a).into()).collect();
    let (raw, corrected) = (
        Metrics::of(&raw, &reference),
        Metrics::of(&corrected, &reference),
    );
    let row = |label: &str, m: &Metrics| {
        format!(
            "<td class=\"name\">{label}</td><td>{:.4e}</td><td>{:.4e}</td><td>{:.4e}</td>",
            m.mse[0], m.mse[1], m.mse[2]
        )
    };
    assert!(html.contains(&row("raw", &raw)), "raw row");
    assert!(
        html.contains(&row("calibrated", &corrected)),
        "calibrated row"
    );
    for axis in 0..3 {
        assert!(corrected.mse[axis] < 1e-3 * raw.mse[axis], "axis {axis}");
    }
}

#[test]
fn report_of_a_calibration_alone_and_its_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--output",
            "alone.html",
        ],
    );
    let html = std::fs::read_to_string(d.join("alone.html")).unwrap();
    assert!(html.contains("<section id=\"summary\""));
    assert_eq!(html.matches("<svg").count(), 0);

    // The recording without its references: the replay is not the file's estimate, and the
    // page says so rather than show it silently.
    ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--recording",
            "r.csv",
            "--output",
            "noref.html",
        ],
    );
    let html = std::fs::read_to_string(d.join("noref.html")).unwrap();
    assert!(
        html.contains("id=\"replay\" class=\"warning\"") && html.contains("no --references"),
        "no warning"
    );
    // Another recording than the session: its hash differs from the file's.
    ok(d, &["sim", "rail", "--seed", "4", "--out", "other.csv"]);
    ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--recording",
            "other.csv",
            "--output",
            "o.html",
        ],
    );
    let html = std::fs::read_to_string(d.join("o.html")).unwrap();
    assert!(
        html.contains("id=\"hash\""),
        "a foreign recording passes unnoticed"
    );

    // A verify file without reference columns and no truth: one line naming the file.
    let out = calflow(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--verify",
            "r.csv",
            "--output",
            "x.html",
        ],
    );
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let error: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(error.len(), 1, "{stderr}");
    assert!(error[0].contains("r.csv"), "{stderr}");
    assert!(!d.join("x.html").exists());

    let out = calflow(
        d,
        &[
            "report",
            "--calibration",
            "missing.json",
            "--output",
            "x.html",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.starts_with("error: missing.json: cannot read"),
        "{stderr}"
    );
}

/// A thermal calibration: the replay fits its thermal terms too (and gives the file's
/// estimate), the table and the convergence figure have them, and the page has the figure
/// of bias and scale against temperature, one panel per axis; a recording without
/// temperatures is refused in one line.
#[test]
fn report_of_a_thermal_calibration_has_the_temperature_figure() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        d,
        &[
            "sim",
            "thermal",
            "--seed",
            "1",
            "--out",
            "s.csv",
            "--refs",
            "refs.toml",
            "--truth",
            "t.json",
        ],
    );
    ok(
        d,
        &[
            "calibrate",
            "--input",
            "s.csv",
            "--references",
            "refs.toml",
            "--thermal",
            "linear",
            "--output",
            "c.json",
        ],
    );
    let report = |recording: &str, output: &str| {
        calflow(
            d,
            &[
                "report",
                "--calibration",
                "c.json",
                "--recording",
                recording,
                "--references",
                "refs.toml",
                "--output",
                output,
                "--figures",
                "figs",
            ],
        )
    };
    let out = report("s.csv", "t.html");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("wrote t.html (5 figures)"), "{stdout}");
    let html = std::fs::read_to_string(d.join("t.html")).unwrap();
    // The replay fits the thermal terms as `calibrate --thermal` did: the file's estimate.
    assert!(
        html.contains("The figures replay s.csv: 543 equations, giving the file's estimate"),
        "the replay is not the file's estimate"
    );
    assert!(!html.contains("id=\"replay\" class=\"warning\""));
    assert!(html.contains("model quadratic (thermal linear)"));
    for (name, unit) in [("dT_yy", "1/°C"), ("db_z", "m/s²/°C")] {
        assert!(
            html.contains(&format!("<td class=\"name\">{name}</td>")),
            "no row {name}"
        );
        assert!(
            html.contains(&format!("{name} − final;  σ = ")),
            "no panel {name}"
        );
        assert!(html.contains(unit), "no unit {unit}");
    }
    let section = html
        .split("<section id=\"thermal\" class=\"figure\">")
        .nth(1)
        .expect("a thermal section")
        .split("</section>")
        .next()
        .unwrap();
    assert!(section.contains("<h2>Bias and scale against temperature: data and fit</h2>"));
    assert_eq!(section.matches("<svg").count(), 1);
    for text in [
        "axis x",
        "axis y",
        "axis z",
        "rest temperature, °C",
        "g up − M_ref(Ē), mg",
        "T_ref = 25.00 °C",
        "rest temperatures 10.0–50.0 °C",
        "z level: bias drift",
        "z up: bias + g·scale drift",
        "z down: bias − g·scale drift",
    ] {
        assert!(section.contains(text), "the figure has no {text:?}");
    }
    assert!(
        section.contains("10.0 to 50.0 °C"),
        "the caption names the range"
    );
    assert!(d.join("figs/thermal.svg").is_file());

    // Verify data are corrected, and their truth taken, at each sample's temperature.
    ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--verify",
            "s.csv",
            "--truth",
            "t.json",
            "--output",
            "v.html",
        ],
    );
    let html = std::fs::read_to_string(d.join("v.html")).unwrap();
    let readings = read_readings(&d.join("s.csv"), Units::default()).unwrap();
    let truth = Truth::load(&d.join("t.json")).unwrap().model;
    let model = CalibrationFile::load(&d.join("c.json")).unwrap().model();
    let at_temp = |m: &calflow::calib::model::Model| -> Vec<[f64; 3]> {
        readings
            .iter()
            .map(|r| m.apply_at(&r.a, r.temp).into())
            .collect()
    };
    let m = Metrics::of(&at_temp(&model), &at_temp(&truth));
    let row = format!(
        "<td class=\"name\">calibrated</td><td>{:.4e}</td><td>{:.4e}</td><td>{:.4e}</td>",
        m.mse[0], m.mse[1], m.mse[2]
    );
    assert!(html.contains(&row), "calibrated row {row}");

    // The same session without its `temp` column cannot be the thermal file's session.
    let text = std::fs::read_to_string(d.join("s.csv")).unwrap();
    let without: String = text
        .lines()
        .map(|line| format!("{}\n", &line[..line.rfind(',').unwrap()]))
        .collect();
    assert!(without.starts_with("t,ax,ay,az\n"), "{}", &without[..40]);
    std::fs::write(d.join("notemp.csv"), without).unwrap();
    let out = report("notemp.csv", "n.html");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let error: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(error.len(), 1, "{stderr}");
    assert!(
        error[0].contains("notemp.csv") && error[0].contains("no temperature"),
        "{stderr}"
    );
    assert!(!d.join("n.html").exists());
}

/// The network's Table 1 on the verify data, beside the calibration's and the paper's.
#[test]
fn report_puts_a_network_beside_the_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    ok(
        d,
        &["sim", "table-train", "--seed", "3", "--out", "train.csv"],
    );
    ok(
        d,
        &["sim", "table-verify", "--seed", "3", "--out", "verify.csv"],
    );
    ok(
        d,
        &[
            "train",
            "--input",
            "train.csv",
            "--output",
            "net.json",
            "--epochs",
            "30",
        ],
    );
    let stdout = ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--verify",
            "verify.csv",
            "--network",
            "net.json",
            "--output",
            "net.html",
        ],
    );
    assert!(stdout.contains("(1 figure)"), "{stdout}");
    let html = std::fs::read_to_string(d.join("net.html")).unwrap();
    let row = html
        .split("<td class=\"name\">network (paper, net.json)</td>")
        .nth(1)
        .expect("a network row");
    // Its MSE is the library's evaluation of the same network on the same data.
    let network = calflow::nn::file::load(&d.join("net.json")).unwrap();
    let rows = calflow::io::csv::read_table(&d.join("verify.csv")).unwrap();
    let predicted: Vec<[f64; 3]> = rows.iter().map(|r| network.correct(r.a())).collect();
    let reference: Vec<[f64; 3]> = rows.iter().map(|r| r.reference()).collect();
    let m = Metrics::of(&predicted, &reference);
    assert!(
        row.starts_with(&format!(
            "<td>{:.4e}</td><td>{:.4e}</td>",
            m.mse[0], m.mse[1]
        )),
        "{row}"
    );
    // --network needs data to evaluate it on.
    let out = calflow(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--network",
            "net.json",
            "--output",
            "x.html",
        ],
    );
    assert!(!out.status.success());
}

/// The page as a browser draws it: headless Chromium's screenshot is not blank. Skips, loudly,
/// only when no Chromium is installed (`scripts/test.sh` installs it).
#[test]
fn report_renders_in_a_browser() {
    let browser = std::env::var_os("CALFLOW_CHROMIUM")
        .map(std::path::PathBuf::from)
        .or_else(|| {
            ["chromium", "chromium-browser", "google-chrome"]
                .iter()
                .find_map(|name| {
                    std::env::var_os("PATH").and_then(|paths| {
                        std::env::split_paths(&paths)
                            .map(|p| p.join(name))
                            .find(|p| p.is_file())
                    })
                })
        });
    let Some(browser) = browser else {
        eprintln!(
            "\n\n*** SKIPPED report_renders_in_a_browser: no chromium found \
             (scripts/test.sh installs it; or set CALFLOW_CHROMIUM) ***\n\n"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--recording",
            "r.csv",
            "--references",
            "refs.toml",
            "--verify",
            "r.csv",
            "--truth",
            "t.json",
            "--output",
            "report.html",
        ],
    );
    let shot = d.join("shot.png");
    let profile = d.join("profile");
    let status = std::process::Command::new(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg("--window-size=1200,6000")
        .arg(format!("file://{}", d.join("report.html").display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "{browser:?} failed");
    let decoder = png::Decoder::new(std::fs::File::open(&shot).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut pixels).unwrap();
    let channels = info.color_type.samples();
    let pixels = &pixels[..info.buffer_size()];
    let mut colours = std::collections::HashSet::new();
    let mut inked = 0usize;
    let mut inked_rows = std::collections::HashSet::new();
    for (i, p) in pixels.chunks_exact(channels).enumerate() {
        let rgb = (p[0], p[1], p[2]);
        colours.insert(rgb);
        if rgb != (255, 255, 255) {
            inked += 1;
            inked_rows.insert(i / info.width as usize);
        }
    }
    let total = (info.width * info.height) as usize;
    // Text, tables and five figures in colour, down the whole page.
    assert!(
        colours.len() > 200,
        "{} colours: a blank page?",
        colours.len()
    );
    assert!(inked > total / 50, "{inked} of {total} pixels drawn");
    assert!(
        inked_rows.len() > info.height as usize / 2,
        "only {} of {} rows drawn",
        inked_rows.len(),
        info.height
    );
}
