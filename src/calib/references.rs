//! Matching the operator's references to the detected motions, in order, and rejecting
//! slides whose integrated displacement contradicts their reference.

use std::collections::VecDeque;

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
