//! The report page: one HTML file with its figures inlined as SVG, so it can be mailed or
//! archived alone.

use std::fmt::Write as _;

use serde_json::Value;

use super::data::Report;
use super::figures::{unit_of, Figure};
use crate::nn::metrics::PAPER_TABLE1;

const STYLE: &str = "body{font-family:sans-serif;max-width:1240px;margin:2em auto;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 10px;\
text-align:right}th{background:#eee}td.name,th.name{text-align:left}\
svg{max-width:100%;height:auto}.warning{background:#fff3cd;border:1px solid #e0b000;\
padding:6px 10px}table.header td{border:none;padding:2px 12px 2px 0;text-align:left}\
section.figure{page-break-inside:avoid}";

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The page, with `figures` (name, SVG text) in the order given.
pub fn page(report: &Report, figures: &[(Figure, String)]) -> String {
    let mut out = String::new();
    let file = &report.calibration;
    let sensor = file.sensor.as_deref().unwrap_or("sensor not named");
    let title = format!("Calibration report: {sensor}");
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <title>{}</title><style>{STYLE}</style></head><body>\n<h1>{}</h1>\n",
        escape(&title),
        escape(&title)
    );
    header(report, &mut out);
    summary(report, &mut out);
    suspects(report, &mut out);
    if let Some(verify) = &report.verify {
        let _ = writeln!(
            out,
            "<section id=\"table1\"><h2>Accuracy on {} (the paper's Table 1)</h2>",
            escape(&verify.source.display().to_string())
        );
        table1(verify, &mut out);
        out.push_str("</section>\n");
    }
    for (figure, svg) in figures {
        let _ = write!(
            out,
            "<section id=\"{}\" class=\"figure\">\n<h2>{}</h2>\n{svg}\n<p>{}</p>\n</section>\n",
            figure.name(),
            figure.title(),
            figure.caption(report)
        );
    }
    let _ = writeln!(
        out,
        "<p><small>made by calflow {} on {}</small></p>",
        env!("CARGO_PKG_VERSION"),
        escape(&report.generated)
    );
    out.push_str("</body></html>\n");
    out
}

/// Who and what: sensor, session, when, which calflow.
fn header(report: &Report, out: &mut String) {
    let file = &report.calibration;
    let or_dash = |v: Option<&str>| escape(v.unwrap_or("–"));
    out.push_str("<table class=\"header\" id=\"header\">\n");
    let mut row = |label: &str, value: String| {
        let _ = writeln!(out, "<tr><td><b>{label}</b></td><td>{value}</td></tr>");
    };
    row("sensor", or_dash(file.sensor.as_deref()));
    let session = match &file.session {
        Some(s) => format!(
            "{} (SHA-256 {})",
            escape(&s.file),
            escape(s.sha256.get(..16).unwrap_or(&s.sha256))
        ),
        None => "– (estimated live: the file names no recording)".into(),
    };
    row("session", session);
    row("calibrated", or_dash(file.created.as_deref()));
    row(
        "calibration file",
        format!(
            "{} (schema {}, written by calflow {})",
            escape(&report.calibration_path.display().to_string()),
            file.schema,
            or_dash(file.calflow_version.as_deref())
        ),
    );
    row(
        "report",
        format!(
            "{} by calflow {}",
            escape(&report.generated),
            env!("CARGO_PKG_VERSION")
        ),
    );
    out.push_str("</table>\n");
    if report.session_hash_matches == Some(false) {
        out.push_str(
            "<p class=\"warning\" id=\"hash\">The recording given is not the session this \
             calibration was estimated from: its SHA-256 differs from the one the file names.</p>\n",
        );
    }
}

/// The estimate with its standard deviations, and what it rests on.
fn summary(report: &Report, out: &mut String) {
    let file = &report.calibration;
    let _ = write!(
        out,
        "<section id=\"summary\"><h2>Estimate</h2>\n<p>model {}, g = {} m/s²; \
         a = T·E + S·(E∘E) + b, with E the reading and a the specific force, both in m/s²</p>\n\
         <table id=\"parameters\"><tr><th class=\"name\">parameter</th><th>value</th>\
         <th>σ</th><th class=\"name\">unit</th>{}</tr>\n",
        report.layout,
        file.g,
        if report.truth.is_some() {
            "<th>truth</th><th>error / σ</th>"
        } else {
            ""
        }
    );
    let model = file.model();
    let std = |group: &str, r: usize, c: Option<usize>| {
        let value = &file.std[group][r];
        let value = c.map_or(value, |c| &value[c]);
        value.as_f64()
    };
    let layout = report.layout;
    let kind = layout.kind;
    let truth = report.truth.as_ref();
    // (θ index, value, σ, truth, group)
    let mut rows = Vec::with_capacity(layout.len());
    for r in 0..3 {
        for c in 0..3 {
            rows.push((
                kind.t_index(r, c),
                model.t[(r, c)],
                std("T", r, Some(c)),
                truth.map(|m| m.t[(r, c)]),
                'T',
            ));
            if let Some(i) = kind.s_index(r, c) {
                rows.push((
                    i,
                    model.s[(r, c)],
                    std("S", r, Some(c)),
                    truth.map(|m| m.s[(r, c)]),
                    'S',
                ));
            }
        }
        rows.push((
            kind.b_index(r),
            model.b[r],
            std("b", r, None),
            truth.map(|m| m.b[r]),
            'b',
        ));
    }
    // The thermal terms (docs/thermal.md): `d` scale slope, `c` bias slope, `q` curvature.
    if let Some(drift) = model.thermal {
        let truth_drift = truth.and_then(|m| m.thermal);
        let thermal_std = |key: &str, r: usize| file.std["thermal"][key][r].as_f64();
        for r in 0..3 {
            let terms = [
                (layout.scale_slope_index(r), drift.scale, "scale", 'd'),
                (layout.bias_slope_index(r), drift.bias, "bias", 'c'),
                (layout.bias_curvature_index(r), drift.bias2, "bias2", 'q'),
            ];
            for (index, values, key, group) in terms {
                let Some(i) = index else { continue };
                let true_value = truth_drift.map(|d| match key {
                    "scale" => d.scale[r],
                    "bias" => d.bias[r],
                    _ => d.bias2[r],
                });
                rows.push((i, values[r], thermal_std(key, r), true_value, group));
            }
        }
    }
    // In θ order, as the convergence figure shows them.
    rows.sort_by_key(|(i, ..)| *i);
    let names = layout.names();
    for (i, value, sigma, truth, group) in rows {
        // One format per group, so a column of one kind reads at a glance.
        let fmt = |v: f64| match group {
            'T' => format!("{v:.6}"),
            'b' => format!("{v:.5}"),
            _ => format!("{v:.3e}"),
        };
        let (text, unit) = (fmt(value), unit_of(&names[i]));
        let sigma_text = sigma.map_or("–".into(), |v| format!("{v:.1e}"));
        let truth_cells = match truth {
            Some(t) => format!(
                "<td>{}</td><td>{}</td>",
                fmt(t),
                sigma.map_or("–".into(), |s| format!("{:+.1}", (value - t) / s))
            ),
            None => String::new(),
        };
        let _ = writeln!(
            out,
            "<tr><td class=\"name\">{}</td><td>{text}</td><td>{sigma_text}</td>\
             <td class=\"name\">{unit}</td>{truth_cells}</tr>",
            names[i]
        );
    }
    out.push_str("</table>\n");
    equations(&file.equations, out);
    rest_faces(file, out);
    if let Some(Value::Array(hints)) = file.extra.get("observability") {
        match hints.as_slice() {
            [] => out.push_str("<p id=\"observability\">every parameter is determined</p>\n"),
            hints => {
                out.push_str("<ul id=\"observability\">\n");
                for hint in hints.iter().filter_map(Value::as_str) {
                    let _ = writeln!(out, "<li>poorly determined: {}</li>", escape(hint));
                }
                out.push_str("</ul>\n");
            }
        }
    }
    if let Some(session) = &report.session {
        let recording = escape(&session.recording.display().to_string());
        let equations = session.history.len() - 1;
        // The replay's own σ of the smallest parameter is the scale of a real difference.
        let tolerance = 1e-6;
        if session.disagreement <= tolerance {
            let _ = writeln!(
                out,
                "<p id=\"replay\">The figures replay {recording}: {equations} equations, \
                 giving the file's estimate (largest difference {}).</p>",
                match session.disagreement {
                    0.0 => "0".to_string(),
                    d => format!("{d:.1e}"),
                }
            );
        } else {
            let why = if session.with_references {
                "the file was not estimated from this recording with these references"
            } else {
                "no --references were given, so the replay treats every rest as of unknown \
                 orientation and uses no slide; give the session's references"
            };
            let _ = writeln!(
                out,
                "<p id=\"replay\" class=\"warning\">The figures replay {recording} \
                 ({equations} equations), but the replayed estimate differs from the file's by \
                 up to {:.1e}: {why}. The figures show the replay, not the file.</p>",
                session.disagreement
            );
        }
    }
    out.push_str("</section>\n");
}

/// What the estimate rests on, in words.
fn equations(equations: &Value, out: &mut String) {
    let Value::Object(counts) = equations else {
        return;
    };
    let n = |key: &str| counts.get(key).and_then(Value::as_u64).unwrap_or(0);
    let rejected = counts
        .get("rejected")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    let _ = writeln!(
        out,
        "<p id=\"equations\">The estimate rests on {} slide position rows, {} velocity rows, \
         {} declared-face rows and {} gravity-magnitude rows, from {} rests and {} detected \
         motions with {} references; {} motions had no reference and {} slides were rejected.</p>",
        n("slide"),
        n("velocity"),
        n("pose"),
        n("gravity"),
        n("rests"),
        n("motions"),
        n("references"),
        n("motions_without_reference"),
        rejected.len()
    );
    if !rejected.is_empty() {
        out.push_str("<ul id=\"rejected\">\n");
        for r in &rejected {
            let _ = writeln!(
                out,
                "<li>motion {} ({:.2}–{:.2} s): {}</li>",
                r["motion"].as_u64().unwrap_or(0),
                r["t0"].as_f64().unwrap_or(f64::NAN),
                r["t1"].as_f64().unwrap_or(f64::NAN),
                escape(r["reason"].as_str().unwrap_or(""))
            );
        }
        out.push_str("</ul>\n");
    }
}

/// The slides whose residual is an outlier among the slides' (docs/method.md, suspect
/// slides), each named as the operator gave it, with how to drop it if it was misread.
fn suspects(report: &Report, out: &mut String) {
    let suspects = report.calibration.equations["suspect"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    if suspects.is_empty() {
        return;
    }
    let recording = report
        .session
        .as_ref()
        .map_or("SESSION.csv".into(), |s| s.recording.display().to_string());
    out.push_str(
        "<section id=\"suspect\"><h2>Suspect slides</h2>\n<p>These slides' residuals are \
         outliers among the slides' (modified z-score above 3.5): check their caliper readings. \
         A misread one still weighs on the estimate; to drop it, make its entry in the references \
         file <code>kind = \"ignore\"</code> and calibrate again.</p>\n<ul>\n",
    );
    for s in &suspects {
        let number = s["reference"].as_u64().unwrap_or(0);
        let _ = writeln!(
            out,
            "<li>reference {number} (slide {}, {} m; motion {number}, {:.2}–{:.2} s): residual \
             {:.4} m, modified z {:.1}. Drop it: make <code>[[reference]]</code> number {number} \
             <code>kind = \"ignore\"</code>, then <code>calflow calibrate --input {} \
             --references REFS.toml --output {}</code></li>",
            escape(s["axis"].as_str().unwrap_or("?")),
            s["distance"].as_f64().unwrap_or(f64::NAN),
            s["t0"].as_f64().unwrap_or(f64::NAN),
            s["t1"].as_f64().unwrap_or(f64::NAN),
            s["residual"].as_f64().unwrap_or(f64::NAN),
            s["score"].as_f64().unwrap_or(f64::NAN),
            escape(&recording),
            escape(&report.calibration_path.display().to_string()),
        );
    }
    out.push_str("</ul></section>\n");
}

/// Per-axis MSE and the correlation coefficient: raw, corrected, the network's and the paper's.
fn table1(verify: &super::data::Verify, out: &mut String) {
    out.push_str(
        "<table id=\"metrics\"><tr><th></th><th>MSE X, (m/s²)²</th><th>MSE Y, (m/s²)²</th>\
         <th>MSE Z, (m/s²)²</th><th>r</th><th>samples</th></tr>\n",
    );
    let network = verify
        .network
        .as_ref()
        .map(|(path, mode, m)| (format!("network ({mode}, {})", path.display()), m));
    let mut rows = vec![
        ("raw".to_string(), &verify.raw, true),
        ("calibrated".to_string(), &verify.corrected, true),
    ];
    if let Some((label, m)) = network {
        rows.push((label, m, true));
    }
    rows.push(("paper, Table 1".to_string(), &PAPER_TABLE1, false));
    for (label, m, counted) in rows {
        let samples = if counted {
            m.samples.to_string()
        } else {
            "–".into()
        };
        let _ = writeln!(
            out,
            "<tr><td class=\"name\">{}</td><td>{:.4e}</td><td>{:.4e}</td><td>{:.4e}</td>\
             <td>{:.5}</td><td>{samples}</td></tr>",
            escape(&label),
            m.mse[0],
            m.mse[1],
            m.mse[2],
            m.correlation
        );
    }
    out.push_str("</table>\n");
}

/// Every rest with its face, how it was declared and its angle off that face, from the
/// file's `rests`; the undeclared ones counted by the magnitude of gravity only.
fn rest_faces(file: &crate::io::calibration_file::CalibrationFile, out: &mut String) {
    let Some(rests) = file.extra.get("rests").and_then(Value::as_array) else {
        return;
    };
    let faces = file.extra.get("faces");
    let mode = faces.and_then(|f| f["mode"].as_str()).unwrap_or("marked");
    let _ = writeln!(
        out,
        "<h3>Rests and their faces</h3>\n<p>faces {}{}; an undeclared rest counts by the \
         magnitude of gravity only, its face is the sensor axis nearest its mean</p>\n\
         <table id=\"rests\"><tr><th>rest</th><th>t0 (s)</th><th>t1 (s)</th>\
         <th class=\"name\">face</th><th class=\"name\">declared by</th>\
         <th>angle off the face (°)</th></tr>",
        escape(mode),
        match faces.and_then(|f| f["max_angle"].as_f64()) {
            Some(angle) if mode == "auto" => format!(" (within {angle}° of an axis)"),
            _ => String::new(),
        }
    );
    let number =
        |v: &Value, digits: usize| v.as_f64().map_or("–".into(), |v| format!("{v:.digits$}"));
    for (i, rest) in rests.iter().enumerate() {
        let text = |key: &str| escape(rest[key].as_str().unwrap_or("–"));
        let _ = writeln!(
            out,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td class=\"name\">{}</td>\
             <td class=\"name\">{}</td><td>{}</td></tr>",
            i + 1,
            number(&rest["t0"], 2),
            number(&rest["t1"], 2),
            text("face"),
            text("by"),
            number(&rest["angle"], 2)
        );
    }
    out.push_str("</table>\n");
}
