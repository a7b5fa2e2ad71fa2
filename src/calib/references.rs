//! Matching the operator's references to the detected motions, in order, rejecting slides
//! whose integrated displacement contradicts their reference, and deciding each rest's face.

use std::collections::VecDeque;
use std::fmt;
use std::str::FromStr;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::calib::equations::displacement;
use crate::calib::integrate::MotionRegressors;
use crate::calib::model::Model;
use crate::io::references::Reference;

/// How far an integrated displacement may be from its reference before the slide is
/// rejected: `absolute + relative·|d| + sigmas·|σ_P|`. Generous on purpose: it is checked
/// under the current estimate, which before the first slides is the identity calibration,
/// and it exists to catch a wrong reference (axis, sign, a skipped motion), not to trim noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RejectionBound {
    /// m.
    pub absolute: f64,
    pub relative: f64,
    pub sigmas: f64,
}

impl Default for RejectionBound {
    fn default() -> Self {
        Self {
            absolute: 0.005,
            relative: 0.2,
            sigmas: 5.0,
        }
    }
}

/// Why a slide was not used.
pub fn check_slide(
    model: &Model,
    motion: &MotionRegressors,
    direction: &Vector3<f64>,
    distance: f64,
    bound: &RejectionBound,
) -> Result<(), String> {
    if !motion.complete {
        return Err("its samples were not all received (a gap in the stream): no equation".into());
    }
    let integrated = displacement(model, motion);
    let expected = direction * distance;
    let error = (integrated - expected).norm();
    let allowed =
        bound.absolute + bound.relative * distance.abs() + bound.sigmas * motion.sigma_p.norm();
    if error <= allowed {
        return Ok(());
    }
    Err(format!(
        "integrated displacement [{:.4}, {:.4}, {:.4}] m is {error:.4} m from the reference \
         {distance} m along [{}, {}, {}] (allowed {allowed:.4} m)",
        integrated.x, integrated.y, integrated.z, direction.x, direction.y, direction.z
    ))
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "Reference")]
enum ReferenceDef {
    Slide {
        direction: Vector3<f64>,
        distance: f64,
    },
    Pose {
        up: Vector3<f64>,
    },
    Ignore,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StoredReference(#[serde(with = "ReferenceDef")] Reference);

/// A motion with its reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Matched {
    /// The motion's position in the stream, from 0.
    pub index: usize,
    pub motion: MotionRegressors,
    pub reference: Reference,
}

/// References and motions in order: reference `i` belongs to motion `i`, whichever arrives
/// first.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReferenceQueue {
    references: Vec<StoredReference>,
    /// Motions without their reference yet, with their index.
    waiting: VecDeque<(usize, MotionRegressors)>,
    motions: usize,
}

impl ReferenceQueue {
    pub fn push_reference(&mut self, reference: Reference) -> Option<Matched> {
        self.references.push(StoredReference(reference));
        self.next_match()
    }

    pub fn push_motion(&mut self, motion: MotionRegressors) -> Option<Matched> {
        self.waiting.push_back((self.motions, motion));
        self.motions += 1;
        self.next_match()
    }

    fn next_match(&mut self) -> Option<Matched> {
        let (index, _) = self.waiting.front()?;
        let reference = self.references.get(*index)?.0;
        let (index, motion) = self.waiting.pop_front()?;
        Some(Matched {
            index,
            motion,
            reference,
        })
    }

    /// The reference of motion `index`, once it has arrived.
    pub fn reference(&self, index: usize) -> Option<Reference> {
        self.references.get(index).map(|r| r.0)
    }

    pub fn motions(&self) -> usize {
        self.motions
    }

    pub fn references(&self) -> usize {
        self.references.len()
    }

    /// Motions still waiting for a reference.
    pub fn unmatched_motions(&self) -> usize {
        self.waiting.len()
    }
}

/// Default of the largest angle, degrees, between a rest's mean and a sensor axis at which
/// [`Faces::Auto`] declares that axis's face up.
pub const DEFAULT_FACE_ANGLE: f64 = 10.0;

/// Beyond 45° one mean could be within the angle of two axes.
pub const MAX_FACE_ANGLE: f64 = 45.0;

/// Which rests have a face declared up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Faces {
    /// Only the references declare faces: a pose after its turn, `rail_up` beside a slide.
    #[default]
    Marked,
    /// A rest no reference declares is also declared the face its mean points to, when that
    /// is within the face angle of a sensor axis.
    Auto,
}

impl Faces {
    pub const NAMES: [&'static str; 2] = ["marked", "auto"];

    pub fn name(self) -> &'static str {
        match self {
            Faces::Marked => "marked",
            Faces::Auto => "auto",
        }
    }
}

impl fmt::Display for Faces {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Faces {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "marked" => Ok(Faces::Marked),
            "auto" => Ok(Faces::Auto),
            other => Err(format!(
                "`{}` is not a way to find faces: expected marked or auto",
                crate::io::text::quoted(other)
            )),
        }
    }
}

/// Refuses a face angle (degrees) that is not in (0, [`MAX_FACE_ANGLE`]].
pub fn check_face_angle(degrees: f64) -> Result<(), String> {
    if degrees > 0.0 && degrees <= MAX_FACE_ANGLE {
        Ok(())
    } else {
        Err(format!(
            "must be above 0 and at most {MAX_FACE_ANGLE} degrees, not {degrees}"
        ))
    }
}

/// How a rest came by its face.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaceSource {
    /// A pose reference on the turn before it.
    Marked,
    /// A slide beside it: the rail's face (`rail_up`).
    Rail,
    /// Its own mean ([`Faces::Auto`]).
    Auto,
    /// None: it counts by the magnitude of gravity only.
    Undeclared,
}

impl FaceSource {
    pub fn name(self) -> &'static str {
        match self {
            FaceSource::Marked => "marked",
            FaceSource::Rail => "rail",
            FaceSource::Auto => "auto",
            FaceSource::Undeclared => "undeclared",
        }
    }
}

/// A rest's face and how far its mean points from it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RestFace {
    /// The face declared up; for an undeclared rest the sensor axis nearest its mean (zero
    /// when the mean has no direction).
    pub up: Vector3<f64>,
    pub source: FaceSource,
    /// The angle between the rest's mean and `up`, degrees; `None` when the mean has no
    /// direction.
    pub angle: Option<f64>,
}

impl RestFace {
    /// The face up, if one is declared.
    pub fn declared(&self) -> Option<Vector3<f64>> {
        (self.source != FaceSource::Undeclared).then_some(self.up)
    }
}

/// The angle between `a` and `b`, degrees; `None` if either has no direction.
fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Option<f64> {
    let norms = a.norm() * b.norm();
    (norms.is_finite() && norms > 0.0).then(|| {
        // atan2 of cross and dot stays exact near 0°, where acos of the dot would not.
        a.cross(b).norm().atan2(a.dot(b)).to_degrees()
    })
}

/// The signed sensor axis nearest the direction of `v`; `None` if `v` has none.
pub fn nearest_axis(v: &Vector3<f64>) -> Option<Vector3<f64>> {
    if !(v.iter().all(|c| c.is_finite()) && v.norm() > 0.0) {
        return None;
    }
    let i = v.iamax();
    let mut axis = Vector3::zeros();
    axis[i] = v[i].signum();
    Some(axis)
}

/// The face of a rest whose mean reading is `mean`: the one its references declare, if they
/// do; else, with [`Faces::Auto`], the sensor axis the mean points to when within
/// `max_angle` degrees of it; else undeclared.
pub fn rest_face(
    mean: &Vector3<f64>,
    declared: Option<(Vector3<f64>, FaceSource)>,
    faces: Faces,
    max_angle: f64,
) -> RestFace {
    if let Some((up, source)) = declared {
        return RestFace {
            up,
            source,
            angle: angle_between(mean, &up),
        };
    }
    let up = nearest_axis(mean).unwrap_or_else(Vector3::zeros);
    let angle = angle_between(mean, &up);
    let within = angle.is_some_and(|a| a <= max_angle);
    RestFace {
        up,
        source: if faces == Faces::Auto && within {
            FaceSource::Auto
        } else {
            FaceSource::Undeclared
        },
        angle,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tilted(degrees: f64) -> Vector3<f64> {
        let r = degrees.to_radians();
        Vector3::new(r.sin(), 0.0, r.cos()) * 9.8
    }

    #[test]
    fn auto_declares_a_rest_within_the_angle_of_an_axis() {
        let face = rest_face(&tilted(9.0), None, Faces::Auto, 10.0);
        assert_eq!(face.source, FaceSource::Auto);
        assert_eq!(face.declared(), Some(Vector3::z()));
        assert!((face.angle.unwrap() - 9.0).abs() < 1e-9, "{face:?}");
        let down = rest_face(&-tilted(3.0), None, Faces::Auto, 10.0);
        assert_eq!(down.declared(), Some(-Vector3::z()));
    }

    #[test]
    fn a_rest_beyond_the_angle_stays_undeclared_with_its_nearest_axis() {
        let face = rest_face(&tilted(11.0), None, Faces::Auto, 10.0);
        assert_eq!(face.source, FaceSource::Undeclared);
        assert_eq!(face.declared(), None);
        assert_eq!(face.up, Vector3::z());
        assert!((face.angle.unwrap() - 11.0).abs() < 1e-9);
        // Without `auto` nothing is declared from the data, however square.
        let marked = rest_face(&tilted(0.0), None, Faces::Marked, 10.0);
        assert_eq!(marked.source, FaceSource::Undeclared);
    }

    #[test]
    fn a_reference_overrides_what_the_mean_says() {
        let face = rest_face(
            &tilted(0.5),
            Some((Vector3::x(), FaceSource::Marked)),
            Faces::Auto,
            10.0,
        );
        assert_eq!(face.declared(), Some(Vector3::x()));
        assert_eq!(face.source, FaceSource::Marked);
        assert!((face.angle.unwrap() - 89.5).abs() < 1e-9, "{face:?}");
    }

    #[test]
    fn a_mean_without_direction_is_undeclared_without_panic() {
        for mean in [
            Vector3::zeros(),
            Vector3::new(f64::NAN, 0.0, 9.8),
            Vector3::new(f64::INFINITY, 0.0, 0.0),
        ] {
            let face = rest_face(&mean, None, Faces::Auto, 10.0);
            assert_eq!(face.source, FaceSource::Undeclared, "{mean}");
            assert_eq!(face.angle, None, "{mean}");
        }
    }

    #[test]
    fn faces_and_angles_parse_and_name() {
        assert_eq!("auto".parse::<Faces>(), Ok(Faces::Auto));
        assert!("square"
            .parse::<Faces>()
            .unwrap_err()
            .contains("marked or auto"));
        assert!(check_face_angle(10.0).is_ok());
        assert!(check_face_angle(0.0).is_err() && check_face_angle(46.0).is_err());
        assert!(check_face_angle(f64::NAN).is_err());
    }
}
