//! The report page: one HTML file with its figures inlined as SVG, so it can be mailed or
//! archived alone.

use std::fmt::Write as _;

use serde_json::Value;

use super::data::Report;
use super::figures::Figure;
use crate::nn::metrics::{Metrics, PAPER_TABLE1};

const STYLE: &str = "body{font-family:sans-serif;max-width:1240px;margin:2em auto;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 10px;\
text-align:right}th{background:#eee}td.name{text-align:left}svg{max-width:100%;height:auto}";

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The page, with `figures` (name, SVG text) in the order given.
pub fn page(report: &Report, figures: &[(Figure, String)]) -> String {
    let mut out = String::new();
    let title = format!("Calibration report: {}", report.calibration_path.display());
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <title>{}</title><style>{STYLE}</style></head><body>\n<h1>{}</h1>\n",
        escape(&title),
        escape(&title)
    );
    summary(report, &mut out);
    if let Some(verify) = &report.verify {
        let _ = writeln!(
            out,
            "<section id=\"table1\"><h2>Accuracy on {} (the paper's Table 1)</h2>",
            escape(&verify.source.display().to_string())
        );
        table1(&verify.raw, &verify.corrected, &mut out);
        out.push_str("</section>\n");
    }
    for (figure, svg) in figures {
        let _ = write!(
            out,
            "<section id=\"{}\" class=\"figure\">\n{svg}\n</section>\n",
            figure.name()
        );
    }
    out.push_str("</body></html>\n");
    out
}

/// The estimate with its standard deviations, and what it rests on.
fn summary(report: &Report, out: &mut String) {
    let file = &report.calibration;
    let _ = write!(
        out,
        "<section id=\"summary\"><h2>Estimate</h2>\n<p>model {}, g = {} m/s²; \
         a = T·E + S·(E∘E) + b</p>\n<table><tr><th>parameter</th><th>value</th><th>σ</th></tr>\n",
        report.kind, file.g
    );
    let model = file.model();
    let std = |group: &str, r: usize, c: Option<usize>| {
        let value = &file.std[group][r];
        let value = c.map_or(value, |c| &value[c]);
        value.as_f64().map_or("–".into(), |v| format!("{v:.2e}"))
    };
    let kind = report.kind;
    let mut rows = Vec::with_capacity(kind.len());
    for r in 0..3 {
        for c in 0..3 {
            rows.push((kind.t_index(r, c), model.t[(r, c)], std("T", r, Some(c))));
            if let Some(i) = kind.s_index(r, c) {
                rows.push((i, model.s[(r, c)], std("S", r, Some(c))));
            }
        }
        rows.push((kind.b_index(r), model.b[r], std("b", r, None)));
    }
    // In θ order, as the convergence figure shows them.
    rows.sort_by_key(|(i, _, _)| *i);
    let names = kind.names();
    for (i, value, sigma) in rows {
        let _ = writeln!(
            out,
            "<tr><td class=\"name\">{}</td><td>{value:+.6e}</td><td>{sigma}</td></tr>",
            names[i]
        );
    }
    out.push_str("</table>\n");
    if let Value::Object(counts) = &file.equations {
        let counts: Vec<String> = counts
            .iter()
            .filter_map(|(k, v)| v.as_u64().map(|v| format!("{k} {v}")))
            .collect();
        let _ = writeln!(
            out,
            "<p id=\"equations\">equations: {}</p>",
            counts.join(", ")
        );
    }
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
        let _ = writeln!(
            out,
            "<p id=\"replay\">replayed from {}: {} equations; the replayed estimate differs \
             from the file's by at most {:.2e}</p>",
            escape(&session.recording.display().to_string()),
            session.history.len() - 1,
            session.disagreement
        );
    }
    out.push_str("</section>\n");
}

/// Per-axis MSE and the correlation coefficient: raw, corrected and the paper's.
fn table1(raw: &Metrics, corrected: &Metrics, out: &mut String) {
    out.push_str(
        "<table id=\"metrics\"><tr><th></th><th>MSE X</th><th>MSE Y</th><th>MSE Z</th>\
         <th>r</th><th>samples</th></tr>\n",
    );
    let rows = [
        ("raw", raw, true),
        ("calibrated", corrected, true),
        ("paper, Table 1", &PAPER_TABLE1, false),
    ];
    for (label, m, counted) in rows {
        let samples = if counted {
            m.samples.to_string()
        } else {
            "–".into()
        };
        let _ = writeln!(
            out,
            "<tr><td class=\"name\">{label}</td><td>{:.4e}</td><td>{:.4e}</td><td>{:.4e}</td>\
             <td>{:.5}</td><td>{samples}</td></tr>",
            m.mse[0], m.mse[1], m.mse[2], m.correlation
        );
    }
    out.push_str("</table>\n");
}
