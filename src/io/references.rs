//! References TOML (docs/formats.md): one `[[reference]]` per detected motion, in order.
//!
//! ```toml
//! [[reference]]
//! kind = "slide"     # slide | pose | ignore
//! axis = "x"         # x y z -x -y -z, or [ux, uy, uz]
//! distance = 0.2503  # metres, signed, along axis
//!
//! [[reference]]
//! kind = "pose"
//! up = "+y"          # the rest after this motion has this face up
//! ```

use std::path::Path;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use toml::Spanned;

/// What the operator says of one motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference {
    /// A slide along the unit `direction` (fixture frame) by `distance` metres.
    Slide {
        direction: Vector3<f64>,
        distance: f64,
    },
    /// A turn; the rest after it has the face `up` (unit vector) pointing up.
    Pose { up: Vector3<f64> },
    /// Neither: the motion gives no equation.
    Ignore,
}

#[derive(Debug, thiserror::Error)]
pub enum ReferencesError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Parse(String),
}

/// The longest slide, m: far beyond any fixture, so a distance beyond it is a typo (or a
/// value in the wrong unit) and is refused at its line rather than rejected as a motion.
pub const MAX_DISTANCE: f64 = 1000.0;

/// A direction as written in a file: a named axis or a 3-vector.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
enum DirectionText {
    Named(String),
    Vector([f64; 3]),
}

/// Parses `x`, `+x`, `-y`, `z`, ... into a unit vector.
pub fn parse_axis(name: &str) -> Result<Vector3<f64>, String> {
    let name = name.trim();
    let (sign, axis) = match name.strip_prefix('-') {
        Some(rest) => (-1.0, rest),
        None => (1.0, name.strip_prefix('+').unwrap_or(name)),
    };
    let index = match axis {
        "x" | "X" => 0,
        "y" | "Y" => 1,
        "z" | "Z" => 2,
        _ => {
            // Escaped: the name may hold a newline, and an error is one line.
            return Err(format!(
                "`{}` is not an axis (x, y, z, -x, -y, -z, or [ux, uy, uz])",
                crate::io::text::quoted(name)
            ));
        }
    };
    let mut v = Vector3::zeros();
    v[index] = sign;
    Ok(v)
}

impl DirectionText {
    fn unit(&self) -> Result<Vector3<f64>, String> {
        match self {
            DirectionText::Named(name) => parse_axis(name),
            DirectionText::Vector(v) => {
                let v = Vector3::from(*v);
                let norm = v.norm();
                if !norm.is_finite() {
                    return Err(format!("direction {:?} is not finite", v.as_slice()));
                }
                if norm < 1e-9 {
                    return Err(format!("direction {:?} has no length", v.as_slice()));
                }
                Ok(v / norm)
            }
        }
    }
}

/// A reference as written.
#[derive(Debug, Serialize)]
struct RawReference {
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    axis: Option<DirectionText>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    distance: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    up: Option<DirectionText>,
}

/// A reference as read, each key with where it stands, so an error points at the key.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReadReference {
    kind: Spanned<String>,
    #[serde(default)]
    axis: Option<Spanned<DirectionText>>,
    #[serde(default)]
    distance: Option<Spanned<f64>>,
    #[serde(default)]
    up: Option<Spanned<DirectionText>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReadFile {
    #[serde(default)]
    reference: Vec<Spanned<ReadReference>>,
}

/// A message and the byte offset it is about.
type Located = (usize, String);

impl ReadReference {
    /// `table` is the offset of the `[[reference]]` line, for a key that is missing.
    fn resolve(&self, table: usize) -> Result<Reference, Located> {
        let at = |s: &Spanned<DirectionText>| s.get_ref().unit().map_err(|m| (s.span().start, m));
        match self.kind.get_ref().as_str() {
            "slide" => {
                let axis = self
                    .axis
                    .as_ref()
                    .ok_or((table, "a slide needs `axis`".into()))?;
                let distance = self
                    .distance
                    .as_ref()
                    .ok_or((table, "a slide needs `distance`".into()))?;
                let d = *distance.get_ref();
                if !(d.is_finite() && d.abs() <= MAX_DISTANCE) {
                    return Err((
                        distance.span().start,
                        format!(
                            "`distance` must be a finite number of metres within ±{MAX_DISTANCE}, not {d:e}"
                        ),
                    ));
                }
                Ok(Reference::Slide {
                    direction: at(axis)?,
                    distance: *distance.get_ref(),
                })
            }
            "pose" => {
                let up = self
                    .up
                    .as_ref()
                    .ok_or((table, "a pose needs `up`".into()))?;
                Ok(Reference::Pose { up: at(up)? })
            }
            "ignore" => Ok(Reference::Ignore),
            other => Err((
                self.kind.span().start,
                format!(
                    "`kind = \"{}\"`: expected slide, pose or ignore",
                    crate::io::text::quoted(other)
                ),
            )),
        }
    }
}

/// Parses references from `text`; `origin` names the file in error messages.
pub fn parse(origin: &Path, text: &str) -> Result<Vec<Reference>, ReferencesError> {
    let raw: ReadFile = toml::from_str(text)
        .map_err(|e| ReferencesError::Parse(crate::io::toml_error::one_line(origin, text, &e)))?;
    raw.reference
        .iter()
        .map(|r| {
            r.get_ref().resolve(r.span().start).map_err(|(offset, m)| {
                let line = crate::io::toml_error::line_of(text, offset);
                ReferencesError::Parse(format!("{}:{line}: {m}", origin.display()))
            })
        })
        .collect()
}

/// Reads a references file.
pub fn load(path: &Path) -> Result<Vec<Reference>, ReferencesError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReferencesError::Read {
        path: path.display().to_string(),
        source,
    })?;
    parse(path, &text)
}

fn direction_text(v: &Vector3<f64>) -> DirectionText {
    for (i, name) in ["x", "y", "z"].iter().enumerate() {
        let mut unit = Vector3::zeros();
        unit[i] = 1.0;
        if (v - unit).norm() < 1e-12 {
            return DirectionText::Named(format!("+{name}"));
        }
        if (v + unit).norm() < 1e-12 {
            return DirectionText::Named(format!("-{name}"));
        }
    }
    DirectionText::Vector([v.x, v.y, v.z])
}

/// Formats references as a references TOML file.
pub fn to_toml(references: &[Reference]) -> String {
    let raw: Vec<RawReference> = references
        .iter()
        .map(|r| match r {
            Reference::Slide {
                direction,
                distance,
            } => RawReference {
                kind: "slide".into(),
                axis: Some(direction_text(direction)),
                distance: Some(*distance),
                up: None,
            },
            Reference::Pose { up } => RawReference {
                kind: "pose".into(),
                axis: None,
                distance: None,
                up: Some(direction_text(up)),
            },
            Reference::Ignore => RawReference {
                kind: "ignore".into(),
                axis: None,
                distance: None,
                up: None,
            },
        })
        .collect();
    #[derive(Serialize)]
    struct Out<'a> {
        reference: &'a [RawReference],
    }
    toml::to_string(&Out { reference: &raw }).expect("references always serialise")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let refs = vec![
            Reference::Slide {
                direction: Vector3::new(0.0, -1.0, 0.0),
                distance: 0.25,
            },
            Reference::Pose {
                up: Vector3::new(0.0, 0.0, 1.0),
            },
            Reference::Ignore,
            Reference::Slide {
                direction: Vector3::new(0.6, 0.8, 0.0),
                distance: -0.1,
            },
        ];
        let text = to_toml(&refs);
        assert_eq!(parse(Path::new("r.toml"), &text).unwrap(), refs);
    }

    #[test]
    fn errors_name_file_and_line() {
        let text = "[[reference]]\nkind = \"slide\"\naxis = \"x\"\ndistance = 0.2\n\n[[reference]]\nkind = \"slide\"\naxis = \"w\"\ndistance = 0.1\n";
        let err = parse(Path::new("r.toml"), text).unwrap_err().to_string();
        assert!(err.starts_with("r.toml:8:"), "the line of `axis`: {err}");
        assert!(err.contains("`w` is not an axis"), "{err}");
        let err = parse(
            Path::new("r.toml"),
            "[[reference]]\nkind = \"slide\"\nspeed = 3\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.starts_with("r.toml:3:") && err.contains("speed"),
            "{err}"
        );
        let err = parse(
            Path::new("r.toml"),
            "[[reference]]\nkind = \"slide\"\naxis = \"x\"\n\ndistance = 1e300\n",
        )
        .unwrap_err()
        .to_string();
        assert_eq!(
            err,
            "r.toml:5: `distance` must be a finite number of metres within ±1000, not 1e300"
        );
    }
}

/// A direction in words: `+x` … `-z` for an axis, else its components.
pub fn axis_name(v: &Vector3<f64>) -> String {
    for (i, axis) in ["x", "y", "z"].iter().enumerate() {
        for sign in [1.0, -1.0] {
            let mut unit = Vector3::zeros();
            unit[i] = sign;
            if (v - unit).norm() < 1e-9 {
                return format!("{}{axis}", if sign > 0.0 { '+' } else { '-' });
            }
        }
    }
    format!("[{}, {}, {}]", v.x, v.y, v.z)
}

/// A reference in words, as an operator gives it: `slide +x, 0.2503 m`, `pose +y up`,
/// `ignore`.
pub fn describe(reference: &Reference) -> String {
    match reference {
        Reference::Slide {
            direction,
            distance,
        } => format!("slide {}, {distance} m", axis_name(direction)),
        Reference::Pose { up } => format!("pose {} up", axis_name(up)),
        Reference::Ignore => "ignore".into(),
    }
}

/// The `calflow mark` command that gives `reference`.
pub fn mark_command(reference: &Reference) -> String {
    match reference {
        Reference::Slide {
            direction,
            distance,
        } => {
            let axis = axis_name(direction);
            let axis = axis.strip_prefix('+').unwrap_or(&axis).to_string();
            format!("calflow mark slide --axis {axis} --distance {distance}")
        }
        Reference::Pose { up } => format!("calflow mark pose --up {}", axis_name(up)),
        Reference::Ignore => "calflow mark ignore".into(),
    }
}
