//! ALLAN.json (docs/noise.md): the Allan deviation of a static recording per axis, and the
//! noise figures fitted to it. Written atomically, so a reader never sees half a file.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::noise::figures::fit_axes;
use crate::noise::{AxisFigures, Curve, Recording};

/// What the `format` key says, so that another JSON is not taken for this one.
pub const FORMAT: &str = "calflow-allan-1";

/// The relative standard deviation of `K` at which the random walk counts as determined.
pub const WALK_TARGET: f64 = 0.1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AllanFile {
    pub format: String,
    /// Mean sample rate, Hz.
    pub rate: f64,
    /// From the first sample to the last, s.
    pub duration: f64,
    pub curve: Curve,
    pub axes: Axes,
    /// The whole recording's length, s, at which `K` would be known to [`WALK_TARGET`] on
    /// every axis, if the walk seen so far holds; none while some axis shows no walk.
    pub duration_for_walk: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axes {
    pub x: AxisFigures,
    pub y: AxisFigures,
    pub z: AxisFigures,
}

impl Axes {
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, &AxisFigures)> {
        [("x", &self.x), ("y", &self.y), ("z", &self.z)].into_iter()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AllanFileError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not an ALLAN.json of calflow: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

impl AllanFile {
    /// The deviation and figures of `recording` so far.
    pub fn of(recording: &Recording) -> Self {
        let curve = recording.curve();
        let factors = recording.factors();
        let [x, y, z] = fit_axes(&curve, factors);
        let needed: Option<Vec<f64>> = [&x, &y, &z]
            .iter()
            .map(|axis| axis.duration_for_walk(&curve, factors, WALK_TARGET))
            .collect();
        Self {
            format: FORMAT.into(),
            rate: match curve.sample_period {
                p if p > 0.0 => 1.0 / p,
                _ => 0.0,
            },
            duration: recording.duration(),
            duration_for_walk: needed.map(|n| n.into_iter().fold(0.0, f64::max)),
            curve,
            axes: Axes { x, y, z },
        }
    }

    /// One line on how far the random walk is determined, for a log or a terminal.
    pub fn walk_progress(&self) -> String {
        let percent = WALK_TARGET * 100.0;
        match self.duration_for_walk {
            Some(needed) if needed <= self.duration => {
                format!("K within {percent:.0} % on every axis")
            }
            Some(needed) => {
                let minutes = ((needed - self.duration) / 60.0).ceil();
                let unit = if minutes == 1.0 { "minute" } else { "minutes" };
                format!("record {minutes:.0} more {unit} for K within {percent:.0} %")
            }
            None => "no random walk seen yet on every axis: record longer".into(),
        }
    }

    /// One line per axis: the figures with their standard deviations.
    pub fn summary(&self) -> Vec<String> {
        let figure = |f: Option<crate::noise::Figure>| match f {
            Some(f) => format!("{:.3e} ± {:.1e}", f.value, f.std),
            None => "not seen".into(),
        };
        self.axes
            .iter()
            .map(|(name, axis)| {
                let instability = match axis.bias_instability {
                    Some(b) => format!("{:.3e} ± {:.1e} m/s^2 at {:.3} s", b.value, b.std, b.tau),
                    None => "not seen".into(),
                };
                format!(
                    "{name}: N {} m/s^2/√Hz, B {instability}, K {} m/s^3/√Hz",
                    figure(axis.noise_density),
                    figure(axis.random_walk)
                )
            })
            .collect()
    }

    pub fn save(&self, path: &Path) -> Result<(), AllanFileError> {
        let mut text = serde_json::to_string_pretty(self).expect("numbers always serialise");
        text.push('\n');
        crate::io::atomic::write(path, text.as_bytes()).map_err(|source| AllanFileError::Write {
            path: path.display().to_string(),
            source,
        })
    }

    pub fn load(path: &Path) -> Result<Self, AllanFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| AllanFileError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let parse = |message: String| AllanFileError::Parse {
            path: path.display().to_string(),
            message: crate::io::one_line(&message),
        };
        let file: Self = serde_json::from_str(&text).map_err(|e| parse(e.to_string()))?;
        if file.format != FORMAT {
            return Err(parse(format!(
                "`format` is `{}`, not `{FORMAT}`",
                file.format
            )));
        }
        if file
            .curve
            .points
            .iter()
            .any(|p| !(p.tau > 0.0) || p.adev.iter().any(|v| !(*v >= 0.0)))
        {
            return Err(parse(
                "a point of `curve` has τ ≤ 0 or a negative deviation".into(),
            ));
        }
        Ok(file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recording(seconds: usize) -> Recording {
        let mut recording = Recording::new(100.0);
        let mut walk = 0.0;
        for k in 0..seconds * 100 {
            // a deterministic white-ish sequence and a slow ramp
            let white = ((k * 7919) % 1000) as f64 * 1e-5 - 5e-3;
            walk += 1e-7;
            recording
                .push(k as f64 * 0.01, [white, white + walk, 9.8 - white])
                .unwrap();
        }
        recording
    }

    #[test]
    fn round_trip_and_refusals() {
        let file = AllanFile::of(&recording(60));
        assert!((file.rate - 100.0).abs() < 1e-9);
        assert_eq!(file.curve.samples, 6000);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("allan.json");
        file.save(&path).unwrap();
        assert_eq!(AllanFile::load(&path).unwrap(), file);
        assert_eq!(file.summary().len(), 3);

        let other = dir.path().join("other.json");
        std::fs::write(&other, r#"{"T": [[1,0,0],[0,1,0],[0,0,1]]}"#).unwrap();
        let err = AllanFile::load(&other).unwrap_err().to_string();
        assert!(
            err.starts_with(&format!(
                "{}: not an ALLAN.json of calflow:",
                other.display()
            )),
            "{err}"
        );
        assert!(!err.contains('\n'));
    }
}
