//! A caliper digit swap (0.1144 m read as 0.1414 m) passes the rejection bound; it must
//! come out as a suspect slide, named by its reference, in the calibration file and the
//! summary, the report and the live status view, and a clean session must have none.
//! Made `ignore`, the session calibrates as the clean one does.

mod common;

use std::path::Path;

use calflow::io::references::{self, Reference};
use common::{assert_clean, calflow, equations, parameters, unique_name};

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = calflow(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "calflow {args:?} failed: {stderr}");
    stderr + &String::from_utf8_lossy(&out.stdout)
}

/// Swaps the second and third decimals of a distance given to four (0.2057 -> 0.2507).
fn digit_swap(distance: f64) -> f64 {
    let text = format!("{distance:.4}");
    let mut chars: Vec<char> = text.chars().collect();
    let point = text.find('.').unwrap();
    chars.swap(point + 2, point + 3);
    chars.into_iter().collect::<String>().parse().unwrap()
}

/// The simulator's references for `seed` with the first slide whose digit swap is off by
/// 2 cm or more swapped: the references and the swapped one's index.
fn swapped_session(dir: &Path, seed: &str) -> (Vec<Reference>, usize) {
    ok(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            seed,
            "--out",
            "r.csv",
            "--refs",
            "clean.toml",
        ],
    );
    let mut refs = references::load(&dir.join("clean.toml")).unwrap();
    let index = refs
        .iter()
        .position(|r| match r {
            Reference::Slide { distance, .. } => (digit_swap(*distance) - distance).abs() >= 0.02,
            _ => false,
        })
        .expect("a slide to misread");
    if let Reference::Slide { distance, .. } = &mut refs[index] {
        *distance = digit_swap(*distance);
    }
    std::fs::write(dir.join("swapped.toml"), references::to_toml(&refs)).unwrap();
    (refs, index)
}

fn calibrate(dir: &Path, refs: &str, output: &str) -> String {
    ok(
        dir,
        &[
            "calibrate",
            "--input",
            "r.csv",
            "--references",
            refs,
            "--output",
            output,
        ],
    )
}

#[test]
fn a_digit_swap_is_a_suspect_slide_until_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (mut refs, index) = swapped_session(d, "3");
    let number = index + 1;
    let Reference::Slide { distance, .. } = refs[index] else {
        unreachable!()
    };

    let clean = calibrate(d, "clean.toml", "clean.json");
    assert!(!clean.contains("suspect"), "{clean}");
    assert_eq!(
        equations(&d.join("clean.json"))["suspect"],
        serde_json::json!([])
    );

    let summary = calibrate(d, "swapped.toml", "swapped.json");
    let swapped = equations(&d.join("swapped.json"));
    assert_eq!(
        swapped["rejected"],
        serde_json::json!([]),
        "the bound lets it pass"
    );
    let suspects = swapped["suspect"].as_array().unwrap();
    assert_eq!(suspects.len(), 1, "{swapped}");
    assert_eq!(suspects[0]["reference"], number);
    assert_eq!(suspects[0]["distance"], distance);
    let misread = suspects[0]["residual"].as_f64().unwrap();
    assert!(misread > 0.01, "{swapped}");
    assert!(
        summary.contains(&format!("suspect reference {number} (slide ")),
        "{summary}"
    );

    ok(
        d,
        &[
            "report",
            "--calibration",
            "swapped.json",
            "--recording",
            "r.csv",
            "--references",
            "swapped.toml",
            "--output",
            "report.html",
        ],
    );
    let html = std::fs::read_to_string(d.join("report.html")).unwrap();
    assert!(html.contains("<section id=\"suspect\">"), "{html}");
    assert!(
        html.contains(&format!("<li>reference {number} (slide ")),
        "{html}"
    );

    refs[index] = Reference::Ignore;
    std::fs::write(d.join("ignored.toml"), references::to_toml(&refs)).unwrap();
    calibrate(d, "ignored.toml", "ignored.json");
    assert_eq!(
        equations(&d.join("ignored.json"))["suspect"],
        serde_json::json!([])
    );
    let largest = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    let clean = parameters(&d.join("clean.json"));
    let ignored = largest(&clean, &parameters(&d.join("ignored.json")));
    let swapped = largest(&clean, &parameters(&d.join("swapped.json")));
    // Without the misread slide the estimate is the clean one's, less one slide's worth
    // (on seed 3: 4e-7 from the clean one, the misread one 2e-6).
    assert!(
        ignored < 1e-6 && ignored < swapped / 2.0,
        "ignored {ignored:e}, swapped {swapped:e}"
    );
}

/// The live status view names the suspect while the pipeline runs: the demo with its
/// references file carrying the swap.
#[test]
fn the_status_view_names_the_suspect_slide() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The demo's simulator is `calflow sim rail --seed 1`.
    let (_, index) = swapped_session(d, "1");
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/demo.toml");
    let view = |refs: &str| {
        let name = unique_name("suspect");
        let set = format!("rls.references={refs}");
        let out = ok(
            d,
            &[
                "run",
                demo.to_str().unwrap(),
                "--name",
                &name,
                "--status-every",
                "0.3",
                "--set",
                &set,
            ],
        );
        assert_clean(&name);
        let prefix = format!("[{name}] suspect: ");
        out.lines()
            .filter_map(|l| l.strip_prefix(&prefix).map(String::from))
            .collect::<Vec<_>>()
    };
    let suspect = view("swapped.toml");
    let named = format!("reference {} (slide ", index + 1);
    assert!(
        suspect.last().is_some_and(|l| l.starts_with(&named)),
        "{suspect:?}"
    );
    assert_eq!(view("clean.toml"), Vec::<String>::new());
}
