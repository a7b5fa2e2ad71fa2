//! The Markdown table a benchmark prints: one row per measure, one column per repeat, the
//! median over the repeats, and a goal with whether the median meets it.

use std::fs;

use super::median;

/// The value of one measure in one repeat.
pub type Getter<R> = Box<dyn Fn(&R) -> f64>;
/// A goal's text and whether a median meets it.
pub type Goal = Option<(String, Box<dyn Fn(f64) -> bool>)>;

pub fn at_least(x: f64) -> Goal {
    Some((format!("≥ {x}"), Box::new(move |m| m >= x)))
}

pub fn at_most(x: f64) -> Goal {
    Some((format!("≤ {x}"), Box::new(move |m| m <= x)))
}

/// Rows over repeats of type `R`.
pub struct Table<R> {
    /// Label, value of one repeat, digits shown, goal.
    rows: Vec<(String, Getter<R>, usize, Goal)>,
}

impl<R> Table<R> {
    pub fn new() -> Self {
        Self { rows: Vec::new() }
    }

    pub fn row(&mut self, label: String, get: Getter<R>, digits: usize, goal: Goal) {
        self.rows.push((label, get, digits, goal));
    }

    pub fn print(&self, runs: &[R]) {
        let fmt = |v: f64, digits: usize| {
            if v.is_finite() {
                format!("{v:.digits$}")
            } else {
                "–".into()
            }
        };
        let header: Vec<String> = (1..=runs.len()).map(|i| format!("run {i}")).collect();
        println!("| measure | {} | median | goal | met |", header.join(" | "));
        println!("|---|{}---|---|---|", "---|".repeat(runs.len()));
        for (label, get, digits, goal) in &self.rows {
            let mut values: Vec<f64> = runs.iter().map(get).collect();
            let cells: Vec<String> = values.iter().map(|v| fmt(*v, *digits)).collect();
            let m = median(&mut values);
            let (goal_text, met) = match goal {
                Some((text, ok)) => (text.as_str(), if ok(m) { "yes" } else { "**no**" }),
                None => ("", ""),
            };
            println!(
                "| {label} | {} | {} | {goal_text} | {met} |",
                cells.join(" | "),
                fmt(m, *digits)
            );
        }
        println!();
    }
}

/// "N cores, load average A B C": the machine the figures were made on.
pub fn machine() -> String {
    // SAFETY: sysconf has no preconditions.
    let cores = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    let load = fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load: Vec<&str> = load.split_whitespace().take(3).collect();
    format!("{cores} cores, load average {}", load.join(" "))
}
