//! The whole chain: rests, motions and references in, equations into the recursive
//! estimator, a calibration out. The live `rls` stage feeds it event by event; the offline
//! [`calibrate_recording`] runs the detector and integrator over a recording first and, at
//! the end, iterates the nonlinear gravity rows over the stored rests.

use std::fmt::Write as _;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::calib::detector::{Detector, DetectorConfig, RestSummary, Segment};
use crate::calib::equations::{gravity_row, pose_rows, slide_rows, ExtraNoise, Row, RowKind};
use crate::calib::integrate::{Integrator, IntegratorConfig, MotionRegressors};
use crate::calib::model::{Model, Reading, STANDARD_GRAVITY};
use crate::calib::observability;
use crate::calib::outliers;
use crate::calib::params::{Layout, ModelKind, Prior, Thermal};
use crate::calib::references::{
    check_slide, rest_face, FaceSource, Faces, Matched, ReferenceQueue, RejectionBound, RestFace,
    DEFAULT_FACE_ANGLE,
};
use crate::calib::rls::{Rls, UpdateError};
use crate::io::calibration_file::CalibrationFile;
use crate::io::references::{axis_name, Reference};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibratorConfig {
    pub model: ModelKind,
    /// Local gravity, m/s^2.
    pub gravity: f64,
    pub prior: Prior,
    /// Forgetting factor in (0, 1]; 1 keeps all history.
    pub forgetting: f64,
    /// Whether the operator gives references. Without, every rest is of unknown orientation
    /// and motions give no equations.
    pub references: bool,
    /// The face up of a rest on the rail (before or after a slide); `None`: unknown.
    pub rail_up: Option<Vector3<f64>>,
    pub rejection: RejectionBound,
    pub noise: ExtraNoise,
    /// Whether a rest no reference declares is declared the face its mean points to.
    #[serde(default)]
    pub faces: Faces,
    /// How far, degrees, a rest's mean may point from a sensor axis for `Faces::Auto`.
    #[serde(default = "default_face_angle")]
    pub face_angle: f64,
    /// Which temperature terms to fit (docs/thermal.md).
    #[serde(default)]
    pub thermal: Thermal,
    /// The temperature the thermal terms are about, °C; `None`: the first rest's.
    #[serde(default)]
    pub t_ref: Option<f64>,
}

fn default_face_angle() -> f64 {
    DEFAULT_FACE_ANGLE
}

impl Default for CalibratorConfig {
    fn default() -> Self {
        Self {
            model: ModelKind::default(),
            gravity: STANDARD_GRAVITY,
            prior: Prior::default(),
            forgetting: 1.0,
            references: true,
            rail_up: Some(Vector3::z()),
            rejection: RejectionBound::default(),
            noise: ExtraNoise::default(),
            faces: Faces::default(),
            face_angle: DEFAULT_FACE_ANGLE,
            thermal: Thermal::None,
            t_ref: None,
        }
    }
}

impl CalibratorConfig {
    /// The parameter vector this configuration fits.
    pub fn layout(&self) -> Layout {
        Layout::new(self.model, self.thermal)
    }
}

/// The temperature the thermal terms are about while no rest has given one, °C (the
/// terms are then at their prior, zero, so it changes nothing).
pub const DEFAULT_T_REF: f64 = 25.0;

/// An equation as used, with the rest a gravity row is linearised from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Equation {
    row: Row,
    gravity_of_rest: Option<usize>,
    /// The slide (index into `slides`) a slide row comes from.
    #[serde(default)]
    slide: Option<usize>,
}

/// A slide that gave equations: its motion and its reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UsedSlide {
    /// The motion's position in the stream, from 0 (its reference has the same).
    pub motion: usize,
    pub t0: f64,
    pub t1: f64,
    pub direction: Vector3<f64>,
    pub distance: f64,
}

/// A slide whose residual is an outlier against the other slides' (see `calib::outliers`):
/// most likely a misread caliper or a knock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuspectSlide {
    pub slide: UsedSlide,
    /// Its position residual `d·u − (T·P + S·P2)` at the current estimate, m.
    pub residual: Vector3<f64>,
    /// Its modified z-score among the slides.
    pub score: f64,
}

impl SuspectSlide {
    /// One line for the operator, naming the slide by its reference (numbered from 1, as
    /// marks are) and saying how to drop it.
    pub fn describe(&self) -> String {
        let s = &self.slide;
        let reference = Reference::Slide {
            direction: s.direction,
            distance: s.distance,
        };
        format!(
            "suspect reference {n} ({}; motion {n}, {:.2}-{:.2} s): residual {:.4} m, an outlier \
             among the slides (modified z {:.1} > {}); if misread, make reference {n} `ignore` \
             and calibrate again",
            crate::io::references::describe(&reference),
            s.t0,
            s.t1,
            self.residual.norm(),
            self.score,
            outliers::THRESHOLD,
            n = s.motion + 1,
        )
    }
}

/// A slide that contradicted its reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rejection {
    /// The motion's number, from 1 as the marks are.
    pub motion: usize,
    pub t0: f64,
    pub t1: f64,
    pub reason: String,
}

/// What is known after the latest update.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    pub model: Model,
    /// Per-parameter standard deviations in θ order (see `ModelKind::names`).
    pub std: Vec<f64>,
    /// Names of the parameters still poorly determined.
    pub unobservable: Vec<String>,
    /// Which motions would determine them.
    pub hints: Vec<String>,
    /// The temperatures of the rests that gave equations, if any had one.
    pub coverage: Option<observability::Coverage>,
    pub updates: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibrator {
    config: CalibratorConfig,
    rls: Rls,
    rests: Vec<RestSummary>,
    /// Rests before this index have given their equations.
    rests_done: usize,
    /// The face of every rest done, in order.
    #[serde(default)]
    faces: Vec<RestFace>,
    queue: ReferenceQueue,
    equations: Vec<Equation>,
    rejections: Vec<Rejection>,
    #[serde(default)]
    slides: Vec<UsedSlide>,
    /// No more motions or references will come.
    finished: bool,
    /// The temperature the thermal terms are about, once decided (thermal models only).
    #[serde(default)]
    t_ref: Option<f64>,
}

impl Calibrator {
    pub fn new(config: CalibratorConfig) -> Self {
        Self {
            rls: Rls::new(config.layout(), &config.prior, config.forgetting),
            config,
            rests: Vec::new(),
            rests_done: 0,
            faces: Vec::new(),
            queue: ReferenceQueue::default(),
            equations: Vec::new(),
            rejections: Vec::new(),
            slides: Vec::new(),
            finished: false,
            t_ref: None,
        }
    }

    /// The temperature the thermal terms are about, °C: the configured one, else the first
    /// rest's that had one ([`DEFAULT_T_REF`] before it).
    pub fn t_ref(&self) -> f64 {
        self.t_ref.unwrap_or(DEFAULT_T_REF)
    }

    /// `temp − T_ref` for the equations (zero without thermal terms, which ignore it).
    fn dt(&self, temp: f64) -> f64 {
        match self.config.thermal {
            Thermal::None => 0.0,
            _ => temp - self.t_ref(),
        }
    }

    /// The lowest and highest mean temperature of the rests, °C, if any had one.
    pub fn temperature_range(&self) -> Option<(f64, f64)> {
        self.temperature_coverage().map(|c| (c.low, c.high))
    }

    /// The temperatures of the rests that have given their equations, if any had one: a rest
    /// still waiting for its motion's reference has not informed the thermal terms, so its
    /// temperature is no part of the range the estimate holds over.
    pub fn temperature_coverage(&self) -> Option<observability::Coverage> {
        let temps: Vec<f64> = self.rests[..self.rests_done]
            .iter()
            .map(|r| r.temp)
            .collect();
        observability::Coverage::of(&temps)
    }

    pub fn config(&self) -> &CalibratorConfig {
        &self.config
    }

    pub fn model(&self) -> Model {
        self.rls.model(self.t_ref())
    }

    pub fn rests(&self) -> &[RestSummary] {
        &self.rests
    }

    /// The face of each rest whose orientation is decided, in order.
    pub fn faces(&self) -> &[RestFace] {
        &self.faces
    }

    /// Motions seen so far, with or without their reference.
    pub fn motions(&self) -> usize {
        self.queue.motions()
    }

    pub fn rejections(&self) -> &[Rejection] {
        &self.rejections
    }

    pub fn push_rest(&mut self, rest: RestSummary) -> Result<(), UpdateError> {
        if !self.config.thermal.is_none() && self.t_ref.is_none() {
            self.t_ref = self
                .config
                .t_ref
                .or(rest.temp.is_finite().then_some(rest.temp));
        }
        self.rests.push(rest);
        self.process_rests()
    }

    pub fn push_motion(&mut self, motion: MotionRegressors) -> Result<(), UpdateError> {
        match self.queue.push_motion(motion) {
            Some(matched) => self.use_match(matched),
            None => Ok(()),
        }
    }

    pub fn push_reference(&mut self, reference: Reference) -> Result<(), UpdateError> {
        if let Some(matched) = self.queue.push_reference(reference) {
            self.use_match(matched)?;
        }
        self.process_rests()
    }

    /// The end of the stream: rests still waiting for a reference that will not come are
    /// used as of unknown orientation.
    pub fn finish(&mut self) -> Result<(), UpdateError> {
        self.finished = true;
        self.process_rests()
    }

    /// Re-runs all equations from the prior with every gravity row linearised at the
    /// previous pass's estimate, until θ changes by less than 1e-12 relative; returns the
    /// passes made. Offline only: the live estimator never refits its history.
    pub fn relinearise(&mut self, max_passes: usize) -> Result<usize, UpdateError> {
        for pass in 1..=max_passes {
            let before = self.rls.theta();
            let at = self.model();
            let mut rls = Rls::new(
                self.config.layout(),
                &self.config.prior,
                self.config.forgetting,
            );
            let mut equations = Vec::with_capacity(self.equations.len());
            for equation in &self.equations {
                let row = match equation.gravity_of_rest {
                    Some(rest) => match self.gravity_row(rest, &at) {
                        Some(row) => row,
                        None => continue,
                    },
                    None => equation.row.clone(),
                };
                rls.update(&row)?;
                equations.push(Equation {
                    row,
                    ..equation.clone()
                });
            }
            self.rls = rls;
            self.equations = equations;
            let after = self.rls.theta();
            let scale = after.iter().fold(1.0_f64, |m, v| m.max(v.abs()));
            let change = before
                .iter()
                .zip(&after)
                .fold(0.0_f64, |m, (a, b)| m.max((a - b).abs()));
            if change <= 1e-12 * scale {
                return Ok(pass);
            }
        }
        Ok(max_passes)
    }

    fn gravity_row(&self, rest: usize, at: &Model) -> Option<Row> {
        let c = &self.config;
        let rest = &self.rests[rest];
        gravity_row(
            c.layout(),
            rest,
            c.gravity,
            at,
            &c.noise,
            self.dt(rest.temp),
        )
    }

    fn update(&mut self, row: Row, gravity_of_rest: Option<usize>) -> Result<(), UpdateError> {
        self.rls.update(&row)?;
        self.equations.push(Equation {
            row,
            gravity_of_rest,
            slide: None,
        });
        Ok(())
    }

    /// Every equation used so far, in order (gravity rows as last linearised).
    pub fn rows(&self) -> impl Iterator<Item = &Row> {
        self.equations.iter().map(|e| &e.row)
    }

    fn use_match(&mut self, matched: Matched) -> Result<(), UpdateError> {
        let Reference::Slide {
            direction,
            distance,
        } = matched.reference
        else {
            return Ok(());
        };
        let motion = &matched.motion;
        let c = self.config;
        if let Err(reason) = check_slide(&self.model(), motion, &direction, distance, &c.rejection)
        {
            let number = matched.index + 1;
            tracing::warn!(motion = number, "slide rejected: {reason}");
            self.rejections.push(Rejection {
                motion: number,
                t0: motion.t0,
                t1: motion.t1,
                reason,
            });
            return Ok(());
        }
        let slide = self.slides.len();
        self.slides.push(UsedSlide {
            motion: matched.index,
            t0: motion.t0,
            t1: motion.t1,
            direction,
            distance,
        });
        let dt = self.dt(crate::calib::equations::slide_temperature(motion));
        for row in slide_rows(c.layout(), motion, &direction, distance, &c.noise, dt) {
            let position = row.kind == RowKind::Slide;
            self.update(row, None)?;
            if position {
                self.equations.last_mut().expect("just pushed").slide = Some(slide);
            }
        }
        Ok(())
    }

    /// Every slide that gave equations, in order.
    pub fn slides(&self) -> &[UsedSlide] {
        &self.slides
    }

    /// Each slide's position residual at the current estimate, with its noise (the norm of
    /// its rows' standard deviations), m.
    fn slide_residuals(&self) -> Vec<(Vector3<f64>, f64)> {
        let theta = self.rls.theta();
        let mut out = vec![(Vector3::zeros(), 0.0_f64); self.slides.len()];
        let mut axis = vec![0; self.slides.len()];
        for equation in &self.equations {
            let Some(slide) = equation.slide else {
                continue;
            };
            let row = &equation.row;
            let fitted: f64 = row.h.iter().zip(&theta).map(|(h, t)| h * t).sum();
            let (residual, sigma) = &mut out[slide];
            residual[axis[slide].min(2)] = row.y - fitted;
            *sigma = sigma.hypot(row.sigma);
            axis[slide] += 1;
        }
        out
    }

    /// The slides whose residual, over its noise, is an outlier among the slides'.
    pub fn suspect_slides(&self) -> Vec<SuspectSlide> {
        let residuals = self.slide_residuals();
        let normalised: Vec<f64> = residuals
            .iter()
            .map(|(r, sigma)| r.norm() / sigma)
            .collect();
        outliers::outliers(&normalised)
            .into_iter()
            .map(|o| SuspectSlide {
                slide: self.slides[o.index],
                residual: residuals[o.index].0,
                score: o.score,
            })
            .collect()
    }

    /// Gives each rest its equations, in order, as soon as its orientation is decided.
    fn process_rests(&mut self) -> Result<(), UpdateError> {
        while self.rests_done < self.rests.len() {
            let index = self.rests_done;
            let Some(declared) = self.orientation(index) else {
                break;
            };
            let c = self.config;
            let face = rest_face(&self.rests[index].mean, declared, c.faces, c.face_angle);
            self.faces.push(face);
            match face.declared() {
                Some(up) => {
                    let rest = &self.rests[index];
                    let dt = self.dt(rest.temp);
                    for row in pose_rows(c.layout(), rest, &up, c.gravity, &c.noise, dt) {
                        self.update(row, None)?;
                    }
                }
                None => {
                    if let Some(row) = self.gravity_row(index, &self.model()) {
                        self.update(row, Some(index))?;
                    }
                }
            }
            self.rests_done += 1;
        }
        Ok(())
    }

    /// The face up of rest `index` (between motions `index − 1` and `index`) as its
    /// references declare it: `Some(Some)` declared, `Some(None)` not by them, `None` not
    /// decidable until a reference arrives.
    fn orientation(&self, index: usize) -> Option<Option<(Vector3<f64>, FaceSource)>> {
        if !self.config.references {
            return Some(None);
        }
        // `Some(reference)` once known; `Some(None)` if it never will be.
        let known = |motion: usize| match self.queue.reference(motion) {
            Some(reference) => Some(Some(reference)),
            None if self.finished => Some(None),
            None => None,
        };
        let rail = self.config.rail_up.map(|up| (up, FaceSource::Rail));
        let before = match index {
            0 => None,
            _ => known(index - 1)?,
        };
        match before {
            Some(Reference::Pose { up }) => return Some(Some((up, FaceSource::Marked))),
            Some(Reference::Slide { .. }) => return Some(rail),
            _ => {}
        }
        match known(index)? {
            Some(Reference::Slide { .. }) => Some(rail),
            _ => Some(None),
        }
    }

    pub fn status(&self) -> Status {
        let std = self.rls.std();
        let poorly = observability::poorly_determined(&std, self.rls.prior_std());
        let layout = self.config.layout();
        let names = layout.names();
        let declared: Option<Vec<Vector3<f64>>> = (self.config.references
            || self.config.faces == Faces::Auto)
            .then(|| self.faces.iter().filter_map(RestFace::declared).collect());
        let mut hints = observability::hints(self.config.model, &poorly, declared.as_deref());
        let coverage = self.temperature_coverage();
        hints.extend(observability::thermal_hints(layout, &poorly, coverage));
        Status {
            coverage,
            model: self.model(),
            unobservable: poorly.iter().map(|&i| names[i].clone()).collect(),
            hints,
            std,
            updates: self.rls.updates(),
        }
    }

    /// RMS over the rests of `|model(Ē)| − g`, m/s^2.
    pub fn gravity_residual_rms(&self, model: &Model) -> f64 {
        if self.rests.is_empty() {
            return 0.0;
        }
        let sum: f64 = self
            .rests
            .iter()
            .map(|r| (model.apply_at(&r.mean, r.temp).norm() - self.config.gravity).powi(2))
            .sum();
        (sum / self.rests.len() as f64).sqrt()
    }

    fn count(&self, kind: RowKind) -> usize {
        self.rows().filter(|row| row.kind == kind).count()
    }

    pub fn calibration_file(&self) -> CalibrationFile {
        let status = self.status();
        let kind = self.config.model;
        let layout = self.config.layout();
        let std_of = |index: Option<usize>| index.map_or(Value::Null, |i| json!(status.std[i]));
        let matrix = |index: &dyn Fn(usize, usize) -> Option<usize>| {
            Value::Array(
                (0..3)
                    .map(|r| Value::Array((0..3).map(|c| std_of(index(r, c))).collect()))
                    .collect(),
            )
        };
        let mut file = CalibrationFile::from_model(&status.model, self.config.gravity);
        file.created = Some(crate::io::calibration_file::rfc3339(
            std::time::SystemTime::now(),
        ));
        file.covariance = Some(crate::io::calibration_file::Covariance {
            parameters: layout.names(),
            matrix: self.rls.covariance(),
        });
        file.std = json!({
            "T": matrix(&|r, c| Some(kind.t_index(r, c))),
            "S": matrix(&|r, c| kind.s_index(r, c)),
            "b": (0..3).map(|r| std_of(Some(kind.b_index(r)))).collect::<Vec<_>>(),
        });
        if let (Some(thermal), Value::Object(std)) = (&mut file.thermal, &mut file.std) {
            let of = |index: &dyn Fn(usize) -> Option<usize>| {
                (0..3).map(|r| std_of(index(r))).collect::<Vec<_>>()
            };
            std.insert(
                "thermal".into(),
                json!({
                    "scale": of(&|r| layout.scale_slope_index(r)),
                    "bias": of(&|r| layout.bias_slope_index(r)),
                    "bias2": of(&|r| layout.bias_curvature_index(r)),
                }),
            );
            thermal.model = self.config.thermal;
            thermal.range = self.temperature_range().map(|(low, high)| [low, high]);
        }
        file.equations = json!({
            "slide": self.count(RowKind::Slide),
            "velocity": self.count(RowKind::Velocity),
            "pose": self.count(RowKind::Pose),
            "gravity": self.count(RowKind::Gravity),
            "rests": self.rests.len(),
            "motions": self.queue.motions(),
            "references": self.queue.references(),
            "motions_without_reference": self.queue.unmatched_motions(),
            "rejected": self.rejections,
            "suspect": self.suspect_slides().iter().map(|s| json!({
                "reference": s.slide.motion + 1,
                "t0": s.slide.t0,
                "t1": s.slide.t1,
                "axis": crate::io::references::axis_name(&s.slide.direction),
                "distance": s.slide.distance,
                "residual": s.residual.norm(),
                "score": s.score,
            })).collect::<Vec<_>>(),
        });
        file.extra.insert("model".into(), json!(kind.name()));
        file.extra.insert(
            "faces".into(),
            json!({"mode": self.config.faces.name(), "max_angle": self.config.face_angle}),
        );
        file.extra.insert("rests".into(), self.rests_json());
        file.extra
            .insert("unobservable".into(), json!(status.unobservable));
        file.extra
            .insert("observability".into(), json!(status.hints));
        file.extra.insert(
            "gravity_residual_rms".into(),
            json!({
                "uncalibrated": self.gravity_residual_rms(&Model::identity()),
                "calibrated": self.gravity_residual_rms(&status.model),
            }),
        );
        file
    }

    /// Every rest with its face, as the calibration file lists them.
    fn rests_json(&self) -> Value {
        let rests = self.rests.iter().enumerate().map(|(i, rest)| {
            let face = self.faces.get(i);
            json!({
                "t0": rest.t0,
                "t1": rest.t1,
                // `null` while a reference may still decide it.
                "face": face.map(|f| axis_name(&f.up)),
                "by": face.map(|f| f.source.name()),
                "angle": face.and_then(|f| f.angle),
            })
        });
        Value::Array(rests.collect())
    }

    /// Rests by how they came by their face, and the undeclared ones (numbered from 1).
    fn faces_line(&self) -> String {
        let count = |source| self.faces.iter().filter(|f| f.source == source).count();
        let undeclared: Vec<String> = self
            .faces
            .iter()
            .enumerate()
            .filter(|(_, f)| f.source == FaceSource::Undeclared)
            .map(|(i, f)| match f.angle {
                Some(angle) => format!("{} ({angle:.1}° off {})", i + 1, axis_name(&f.up)),
                None => format!("{} (no direction)", i + 1),
            })
            .collect();
        let mut line = format!(
            "faces ({}): {} marked, {} rail, {} auto, {} undeclared",
            self.config.faces,
            count(FaceSource::Marked),
            count(FaceSource::Rail),
            count(FaceSource::Auto),
            undeclared.len(),
        );
        if !undeclared.is_empty() {
            line.push_str(&format!(
                "; gravity magnitude only: rest {}",
                undeclared.join(", ")
            ));
        }
        line
    }

    /// The temperatures the rests covered and the reference of the thermal terms.
    fn thermal_line(&self) -> String {
        let range = match self.temperature_range() {
            Some((low, high)) => format!("rests from {low:.1} to {high:.1} °C"),
            None => "no rest with a temperature".to_string(),
        };
        format!(
            "thermal ({}): about T_ref = {:.2} °C; {range}",
            self.config.thermal,
            self.t_ref()
        )
    }

    /// More references than motions: the last ones matched nothing (a file of another
    /// session, or motions the detector did not see).
    pub fn unused_references(&self) -> Option<String> {
        let (references, motions) = (self.queue.references(), self.queue.motions());
        (self.config.references && references > motions).then(|| {
            format!(
                "{references} references for {motions} motions: the last {} matched no motion and gave no equation",
                references - motions
            )
        })
    }

    /// A human-readable account of the estimate and what it rests on.
    pub fn summary(&self) -> String {
        let status = self.status();
        let layout = self.config.layout();
        let names = layout.names();
        let theta = layout.theta(&status.model);
        let mut out = String::new();
        let _ = writeln!(
            out,
            "model {}: {} rests, {} motions, {} references; equations: {} slide, {} velocity, \
             {} pose, {} gravity",
            layout,
            self.rests.len(),
            self.queue.motions(),
            self.queue.references(),
            self.count(RowKind::Slide),
            self.count(RowKind::Velocity),
            self.count(RowKind::Pose),
            self.count(RowKind::Gravity),
        );
        for (i, name) in names.iter().enumerate() {
            let _ = writeln!(
                out,
                "  {name:5} = {:>13.6e} ± {:.2e}",
                theta[i], status.std[i]
            );
        }
        let _ = writeln!(
            out,
            "gravity residual RMS over the rests: {:.6} m/s^2 uncalibrated, {:.6} m/s^2 calibrated",
            self.gravity_residual_rms(&Model::identity()),
            self.gravity_residual_rms(&status.model),
        );
        let _ = writeln!(out, "{}", self.faces_line());
        if !self.config.thermal.is_none() {
            let _ = writeln!(out, "{}", self.thermal_line());
        }
        if let Some(warning) = self.unused_references() {
            let _ = writeln!(out, "{warning}");
        }
        if !self.config.references && self.config.faces == Faces::Auto {
            let _ = writeln!(out, "no references: rests only, faces found from the data");
        } else if !self.config.references {
            let _ = writeln!(out, "no references: rests only, all of unknown orientation");
        } else if self.queue.unmatched_motions() > 0 {
            let _ = writeln!(
                out,
                "{} motions had no reference and gave no equation",
                self.queue.unmatched_motions()
            );
        }
        for r in &self.rejections {
            let _ = writeln!(
                out,
                "rejected motion {} ({:.2}-{:.2} s): {}",
                r.motion, r.t0, r.t1, r.reason
            );
        }
        for suspect in self.suspect_slides() {
            let _ = writeln!(out, "{}", suspect.describe());
        }
        for hint in &status.hints {
            let _ = writeln!(out, "poorly determined: {hint}");
        }
        out
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OfflineConfig {
    pub detector: DetectorConfig,
    pub calibrator: CalibratorConfig,
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("sample {index}: time goes backwards ({t} s after {previous} s)")]
    TimeBackwards { index: usize, t: f64, previous: f64 },
    #[error("no rest found: the recording must start at rest for at least {learn} s")]
    NoRest { learn: f64 },
    #[error("no usable rest: {found} rest(s) found, {why}; the recording must start at rest for at least {learn} s")]
    NoUsableRest {
        found: usize,
        why: String,
        learn: f64,
    },
    #[error("{0}")]
    Update(#[from] UpdateError),
}

/// Calibrates a recording: detection, integration, references matched in order, recursive
/// least squares, then the gravity rows iterated to convergence.
pub fn calibrate_recording(
    readings: &[Reading],
    references: &[Reference],
    config: &OfflineConfig,
) -> Result<Calibrator, CalibrateError> {
    let mut detector = Detector::new(config.detector);
    let mut integrator = Integrator::new(IntegratorConfig::for_detector(&config.detector));
    let mut calibrator = Calibrator::new(config.calibrator);
    if config.calibrator.references {
        for reference in references {
            calibrator.push_reference(*reference)?;
        }
    }
    let mut previous = f64::NEG_INFINITY;
    for (index, reading) in readings.iter().enumerate() {
        if reading.t < previous {
            return Err(CalibrateError::TimeBackwards {
                index,
                t: reading.t,
                previous,
            });
        }
        previous = reading.t;
        let segment = detector.push(reading);
        integrator.push_sample(reading);
        if let Some(segment) = segment {
            feed(&mut integrator, &mut calibrator, segment)?;
        }
    }
    for segment in detector.finish() {
        feed(&mut integrator, &mut calibrator, segment)?;
    }
    if calibrator.rests.is_empty() {
        return Err(CalibrateError::NoRest {
            learn: config.detector.learn,
        });
    }
    if let Some(why) = no_usable_rest(&calibrator.rests, &config.detector) {
        return Err(CalibrateError::NoUsableRest {
            found: calibrator.rests.len(),
            why,
            learn: config.detector.learn,
        });
    }
    calibrator.finish()?;
    calibrator.relinearise(50)?;
    Ok(calibrator)
}

/// The most a rest's readings may scatter (standard deviation, m/s^2, all axes together):
/// tens of times an accelerometer's noise at rest, a small fraction of what a hand moving
/// it gives.
pub const MAX_REST_STD: f64 = 0.5;

/// Why none of `rests` can anchor a calibration, if none can: each is shorter than
/// `min_rest`, or scattered like a motion (a recording all in motion is one long "rest"
/// when the noise is learned from motion).
fn no_usable_rest(rests: &[RestSummary], detector: &DetectorConfig) -> Option<String> {
    let usable = |r: &RestSummary| {
        r.t1 - r.t0 >= detector.min_rest
            && r.mean.iter().all(|v| v.is_finite())
            && r.std.norm() <= MAX_REST_STD
    };
    if rests.iter().any(usable) {
        return None;
    }
    let longest = rests
        .iter()
        .max_by(|a, b| (a.t1 - a.t0).total_cmp(&(b.t1 - b.t0)))?;
    Some(if longest.t1 - longest.t0 < detector.min_rest {
        format!(
            "the longest {:.3} s of {} sample(s), and a rest needs {} s",
            longest.t1 - longest.t0,
            longest.n,
            detector.min_rest
        )
    } else {
        format!(
            "their readings scatter by {:.3} m/s^2 or more (std), a motion, not a rest (at most {MAX_REST_STD})",
            rests.iter().map(|r| r.std.norm()).fold(f64::INFINITY, f64::min)
        )
    })
}

/// Hands one segment to the integrator and what comes out of it to the calibrator.
fn feed(
    integrator: &mut Integrator,
    calibrator: &mut Calibrator,
    segment: Segment,
) -> Result<(), UpdateError> {
    if let Some(motion) = integrator.push_segment(&segment) {
        calibrator.push_motion(motion)?;
    }
    match segment {
        Segment::Rest(rest) => calibrator.push_rest(rest),
        Segment::Motion { .. } => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::batch;
    use crate::calib::testkit::{error_rms, rail_slides, six_face_tumble, true_sensor, Recording};

    /// Rail slides along x, y, z and a six-face tumble at 200 Hz with 0.02 m/s^2 noise.
    fn rail_and_tumble(seed: u64) -> Recording {
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, seed);
        rail_slides(&mut rec, 4);
        six_face_tumble(&mut rec, 6.0);
        rec
    }

    fn calibrate(rec: &Recording, model: ModelKind) -> Calibrator {
        let config = OfflineConfig {
            calibrator: CalibratorConfig {
                model,
                ..CalibratorConfig::default()
            },
            ..OfflineConfig::default()
        };
        calibrate_recording(&rec.readings, &rec.references, &config).expect("calibrates")
    }

    #[test]
    fn rail_and_tumble_reach_a_millimetre_per_second_squared() {
        let rec = rail_and_tumble(11);
        let calibrator = calibrate(&rec, ModelKind::Quadratic);
        assert!(
            calibrator.rejections().is_empty(),
            "{:?}",
            calibrator.rejections()
        );
        let error = error_rms(&rec.sensor, &calibrator.model(), 1);
        // The figure: at most 0.001 m/s^2 per axis over directions up to 1.5 g.
        assert!(error.max() <= 1e-3, "{error}\n{}", calibrator.summary());
        let uncalibrated = error_rms(&rec.sensor, &Model::identity(), 1);
        assert!(uncalibrated.min() > 0.05, "{uncalibrated}");
    }

    /// `true_sensor` with a bias drift of up to 0.6 mg/°C, a scale drift of up to 0.02 %/°C
    /// and, for `quadratic`, a bias curvature, about 25 °C.
    fn thermal_sensor(quadratic: bool) -> Model {
        let mut sensor = true_sensor();
        sensor.thermal = Some(crate::calib::model::Drift {
            t_ref: 25.0,
            scale: Vector3::new(2e-4, -1.5e-4, 1e-4),
            bias: Vector3::new(5.9e-3, -4e-3, 3e-3),
            bias2: match quadratic {
                true => Vector3::new(5e-5, 0.0, -4e-5),
                false => Vector3::zeros(),
            },
        });
        sensor
    }

    /// The session in small: slides and the tumble at 25 °C, then a tumble at each
    /// step of a chamber going from 10 to 50 °C.
    fn thermal_session(sensor: Model, seed: u64) -> Recording {
        let mut rec = Recording::new(sensor, 200.0, 0.02, seed);
        rec.temp = 25.0;
        rail_slides(&mut rec, 4);
        six_face_tumble(&mut rec, 6.0);
        for temp in [10.0, 20.0, 30.0, 40.0, 50.0] {
            rec.temp = temp;
            six_face_tumble(&mut rec, 4.0);
        }
        rec
    }

    fn calibrate_thermal(rec: &Recording, thermal: Thermal) -> Calibrator {
        let config = OfflineConfig {
            calibrator: CalibratorConfig {
                thermal,
                ..CalibratorConfig::default()
            },
            ..OfflineConfig::default()
        };
        calibrate_recording(&rec.readings, &rec.references, &config).expect("calibrates")
    }

    /// Per-axis corrected error RMS at `temp` of a thermal truth and estimate.
    fn error_at(truth: &Model, estimate: &Model, temp: f64) -> Vector3<f64> {
        error_rms(&truth.at(temp), &estimate.at(temp), 7)
    }

    #[test]
    fn thermal_terms_follow_the_drift_from_10_to_50_degrees() {
        for (quadratic, thermal) in [(false, Thermal::Linear), (true, Thermal::Quadratic)] {
            let truth = thermal_sensor(quadratic);
            let rec = thermal_session(truth, 41);
            let calibrator = calibrate_thermal(&rec, thermal);
            let model = calibrator.model();
            assert_eq!(model.thermal.unwrap().t_ref, 25.0);
            assert_eq!(calibrator.temperature_range(), Some((10.0, 50.0)));
            let plain = calibrate(&rec, ModelKind::Quadratic).model();
            for temp in [10.0, 30.0, 50.0] {
                let error = error_at(&truth, &model, temp);
                assert!(
                    error.max() <= 2e-3,
                    "{thermal} at {temp} °C: {error}\n{}",
                    calibrator.summary()
                );
                // Without the thermal terms the same data cannot follow the drift.
                let without = error_rms(&truth.at(temp), &plain, 7);
                assert!(
                    without.max() > 5.0 * error.max(),
                    "{temp}: {without} vs {error}"
                );
            }
            let status = calibrator.status();
            assert!(
                status.unobservable.iter().all(|n| !n.starts_with('d')),
                "{:?}",
                status.unobservable
            );
        }
    }

    /// References that stop after the 25 °C part: live, the rests past them wait and widen
    /// neither the range nor the terms' support; at the end of the stream they give their
    /// gravity rows, at their temperatures, and the range follows.
    #[test]
    fn the_temperature_range_is_that_of_the_rests_used() {
        let mut rec = Recording::new(thermal_sensor(false), 200.0, 0.02, 43);
        rec.temp = 25.0;
        rail_slides(&mut rec, 2);
        six_face_tumble(&mut rec, 6.0);
        let at_25 = rec.references.len();
        for temp in [10.0, 50.0] {
            rec.temp = temp;
            six_face_tumble(&mut rec, 4.0);
        }
        let config = OfflineConfig {
            calibrator: CalibratorConfig {
                thermal: Thermal::Linear,
                ..CalibratorConfig::default()
            },
            ..OfflineConfig::default()
        };
        let mut detector = Detector::new(config.detector);
        let mut integrator = Integrator::new(IntegratorConfig::for_detector(&config.detector));
        let mut calibrator = Calibrator::new(config.calibrator);
        for reference in &rec.references[..at_25] {
            calibrator.push_reference(*reference).unwrap();
        }
        for reading in &rec.readings {
            let segment = detector.push(reading);
            integrator.push_sample(reading);
            if let Some(segment) = segment {
                feed(&mut integrator, &mut calibrator, segment).unwrap();
            }
        }
        for segment in detector.finish() {
            feed(&mut integrator, &mut calibrator, segment).unwrap();
        }
        let (_, high) = calibrator.temperature_range().unwrap();
        assert_eq!(high, 25.0, "{:?}", calibrator.temperature_range());
        calibrator.finish().unwrap();
        assert_eq!(calibrator.temperature_range(), Some((10.0, 50.0)));
    }

    #[test]
    fn thermal_recursive_and_batch_agree() {
        let rec = thermal_session(thermal_sensor(true), 42);
        for thermal in [Thermal::Linear, Thermal::Quadratic] {
            let calibrator = calibrate_thermal(&rec, thermal);
            let layout = calibrator.config().layout();
            let rows: Vec<Row> = calibrator.rows().cloned().collect();
            assert!(rows.iter().all(|r| r.h.len() == layout.len()));
            let batch = batch::solve(layout, &calibrator.config().prior, &rows).expect("solves");
            let recursive = layout.theta(&calibrator.model());
            for (i, (r, b)) in recursive.iter().zip(&batch).enumerate() {
                // The thermal terms are small numbers: relative to their own prior's scale.
                let scale = b.abs().max(1e-3 * calibrator.config().prior.std(layout)[i]);
                let relative = (r - b).abs() / scale.max(1e-9);
                assert!(relative < 1e-9, "{layout} θ[{i}]: {r} vs {b}");
            }
        }
    }

    /// At one temperature the thermal terms cannot be determined: they stay at their prior,
    /// the rest of the estimate is the plain one's, and the hint says to let it warm.
    #[test]
    fn one_temperature_leaves_the_thermal_terms_open_and_says_so() {
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, 43);
        rec.temp = 25.0;
        rail_slides(&mut rec, 4);
        six_face_tumble(&mut rec, 6.0);
        let calibrator = calibrate_thermal(&rec, Thermal::Linear);
        let status = calibrator.status();
        let thermal: Vec<&String> = status
            .unobservable
            .iter()
            .filter(|n| n.starts_with('d'))
            .collect();
        assert_eq!(thermal.len(), 6, "{:?}", status.unobservable);
        let hint = status
            .hints
            .iter()
            .find(|h| h.starts_with("bias against temperature"))
            .expect("a thermal hint");
        assert!(hint.contains("rests at one temperature only"), "{hint}");
        assert!(hint.contains("let it warm further"), "{hint}");
        let plain = calibrate(&rec, ModelKind::Quadratic).model();
        let error = error_rms(&rec.sensor, &calibrator.model().at(25.0), 3);
        assert!(error.max() <= 1e-3, "{error}");
        assert!(largest_difference(&plain, &calibrator.model().at(25.0)) < 1e-6);
        let summary = calibrator.summary();
        assert!(
            summary
                .contains("thermal (linear): about T_ref = 25.00 °C; rests from 25.0 to 25.0 °C"),
            "{summary}"
        );
    }

    /// `thermal = none` is the estimator of before, whatever the samples' temperatures.
    #[test]
    fn thermal_none_ignores_the_temperatures() {
        let mut rec = rail_and_tumble(12);
        let before = calibrate(&rec, ModelKind::Quadratic);
        for (k, r) in rec.readings.iter_mut().enumerate() {
            r.temp = 20.0 + (k % 100) as f64 * 0.3;
        }
        let after = calibrate(&rec, ModelKind::Quadratic);
        assert_eq!(before.model(), after.model());
        assert_eq!(before.rls.theta(), after.rls.theta());
        assert_eq!(before.rls.std(), after.rls.std());
    }

    #[test]
    fn recursive_and_batch_agree() {
        let rec = rail_and_tumble(12);
        for kind in [ModelKind::Linear, ModelKind::Quadratic, ModelKind::Full] {
            let calibrator = calibrate(&rec, kind);
            let rows: Vec<Row> = calibrator.rows().cloned().collect();
            let batch = batch::solve(kind, &calibrator.config().prior, &rows).expect("solves");
            let recursive = kind.theta(&calibrator.model());
            for (i, (r, b)) in recursive.iter().zip(&batch).enumerate() {
                let relative = (r - b).abs() / b.abs().max(1e-3);
                assert!(relative < 1e-9, "{kind} θ[{i}]: {r} vs {b}");
            }
        }
    }

    /// On rail slides alone the second-order terms are nearly unobservable; held at their
    /// prior they must not make the quadratic fit worse than a linear batch fit.
    #[test]
    fn rail_slides_alone_are_no_worse_than_linear_batch() {
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, 13);
        rail_slides(&mut rec, 6);
        let linear = calibrate(&rec, ModelKind::Linear);
        let rows: Vec<Row> = linear.rows().cloned().collect();
        let prior = linear.config().prior;
        let batch =
            ModelKind::Linear.model(&batch::solve(ModelKind::Linear, &prior, &rows).unwrap());
        let batch_error = error_rms(&rec.sensor, &batch, 2);
        for kind in [ModelKind::Quadratic, ModelKind::Full] {
            let calibrator = calibrate(&rec, kind);
            let error = error_rms(&rec.sensor, &calibrator.model(), 2);
            // 2 %: the quadratic fit may trade a little along directions the rail never saw.
            assert!(
                error.norm() <= 1.02 * batch_error.norm(),
                "{kind}: {error} vs linear {batch_error}"
            );
            let status = calibrator.status();
            assert!(
                status.unobservable.iter().any(|n| n.starts_with("S_")),
                "{:?}",
                status.unobservable
            );
        }
    }

    #[test]
    fn a_wrong_reference_is_rejected_and_reported() {
        let mut rec = rail_and_tumble(14);
        // The operator wrote the fourth slide's distance with the wrong sign.
        if let Reference::Slide { distance, .. } = &mut rec.references[3] {
            *distance = -*distance;
        }
        let calibrator = calibrate(&rec, ModelKind::Quadratic);
        let rejected: Vec<usize> = calibrator.rejections().iter().map(|r| r.motion).collect();
        assert_eq!(rejected, vec![4]);
        assert!(calibrator.rejections()[0]
            .reason
            .contains("from the reference"));
        // Motions are counted from 1 in words, as marks are.
        assert!(calibrator.summary().contains("rejected motion 4"));
        let file = calibrator.calibration_file();
        assert_eq!(file.equations["rejected"][0]["motion"], 4);
        // Without the bad slide the calibration is still good.
        assert!(error_rms(&rec.sensor, &calibrator.model(), 3).max() <= 1e-3);
    }

    /// The caliper digit swap: the fifth slide (+y, 0.250 m) given as 0.205 m passes
    /// the rejection bound but stands out among the slides; made `ignore`, the calibration
    /// is the clean one's again, and a clean session has no suspect.
    #[test]
    fn a_misread_caliper_is_a_suspect_slide_until_ignored() {
        let clean = calibrate(&rail_and_tumble(17), ModelKind::Quadratic);
        assert!(clean.suspect_slides().is_empty(), "{}", clean.summary());
        assert_eq!(clean.calibration_file().equations["suspect"], json!([]));

        let mut rec = rail_and_tumble(17);
        let Reference::Slide { distance, .. } = &mut rec.references[4] else {
            panic!("the fifth motion is a slide");
        };
        assert_eq!(*distance, 0.25);
        *distance = 0.205;
        let swapped = calibrate(&rec, ModelKind::Quadratic);
        assert!(swapped.rejections().is_empty(), "{}", swapped.summary());
        let suspects = swapped.suspect_slides();
        assert_eq!(suspects.len(), 1, "{}", swapped.summary());
        let suspect = &suspects[0];
        assert_eq!(suspect.slide.motion, 4);
        assert_eq!(suspect.slide.distance, 0.205);
        assert!(
            (suspect.residual.norm() - 0.045).abs() < 0.005,
            "{suspect:?}"
        );
        assert!(
            swapped
                .summary()
                .contains("suspect reference 5 (slide +y, 0.205 m; motion 5, "),
            "{}",
            swapped.summary()
        );
        let file = swapped.calibration_file();
        assert_eq!(file.equations["suspect"][0]["reference"], 5);
        assert_eq!(file.equations["suspect"][0]["axis"], "+y");

        rec.references[4] = Reference::Ignore;
        let ignored = calibrate(&rec, ModelKind::Quadratic);
        assert!(ignored.suspect_slides().is_empty(), "{}", ignored.summary());
        let (a, b, truth) = (clean.model(), ignored.model(), &rec.sensor);
        let from_clean = (a.t - b.t).abs().max().max((a.b - b.b).abs().max());
        assert!(from_clean < 1e-6, "{from_clean}");
        assert!(error_rms(truth, &b, 3).max() <= 1e-3);
    }

    /// References may arrive before or after their motions, and a calibrator restored from
    /// its serialised state continues exactly where it stopped.
    #[test]
    fn late_references_and_restarts_give_the_same_estimate() {
        let rec = rail_and_tumble(15);
        let early = calibrate(&rec, ModelKind::Quadratic);

        let detector_config = DetectorConfig::default();
        let mut detector = Detector::new(detector_config);
        let mut integrator = Integrator::new(IntegratorConfig::for_detector(&detector_config));
        let mut calibrator = Calibrator::new(*early.config());
        let mut references = rec.references.iter();
        let mut rests = 0;
        let mut handle =
            |segment: Segment, integrator: &mut Integrator, calibrator: &mut Calibrator| {
                feed(integrator, calibrator, segment).unwrap();
                if matches!(segment, Segment::Rest(_)) {
                    rests += 1;
                    // The operator types each reference after its motion, then the stage restarts.
                    if rests > 1 {
                        calibrator
                            .push_reference(*references.next().unwrap())
                            .unwrap();
                        let saved = serde_json::to_string(&*calibrator).unwrap();
                        *calibrator = serde_json::from_str(&saved).unwrap();
                    }
                }
            };
        for r in &rec.readings {
            let segment = detector.push(r);
            integrator.push_sample(r);
            if let Some(segment) = segment {
                handle(segment, &mut integrator, &mut calibrator);
            }
        }
        for segment in detector.finish() {
            handle(segment, &mut integrator, &mut calibrator);
        }
        calibrator.finish().unwrap();
        calibrator.relinearise(50).unwrap();
        let (a, b) = (early.model(), calibrator.model());
        let difference = [
            (a.t - b.t).abs().max(),
            (a.s - b.s).abs().max(),
            (a.b - b.b).abs().max(),
        ];
        assert!(difference.iter().all(|d| *d < 1e-12), "{difference:?}");
    }

    fn with_faces(faces: Faces, references: bool) -> OfflineConfig {
        OfflineConfig {
            calibrator: CalibratorConfig {
                faces,
                references,
                ..CalibratorConfig::default()
            },
            ..OfflineConfig::default()
        }
    }

    fn largest_difference(a: &Model, b: &Model) -> f64 {
        [
            (a.t - b.t).abs().max(),
            (a.s - b.s).abs().max(),
            (a.b - b.b).abs().max(),
        ]
        .into_iter()
        .fold(0.0, f64::max)
    }

    /// The simulator's six-face tumble without a single reference gives the calibration its
    /// pose references give: every face found is the face marked.
    #[test]
    fn a_tumble_without_references_finds_the_faces_its_references_mark() {
        let scenario = crate::sim::rail(&crate::sim::RailConfig {
            seed: 31,
            slides_per_rail: 0,
            ..crate::sim::RailConfig::default()
        })
        .unwrap();
        let readings = &scenario.readings;
        let found = calibrate_recording(readings, &[], &with_faces(Faces::Auto, false)).unwrap();
        // The rest before the first motion is the one no reference can mark: `auto` declares
        // it in both runs, and the marks decide every other.
        let marked = calibrate_recording(
            readings,
            &scenario.references,
            &with_faces(Faces::Auto, true),
        )
        .unwrap();
        let sources = |c: &Calibrator| c.faces().iter().map(|f| f.source).collect::<Vec<_>>();
        assert_eq!(sources(&found), vec![FaceSource::Auto; 7]);
        let mut expected = vec![FaceSource::Marked; 7];
        expected[0] = FaceSource::Auto;
        assert_eq!(sources(&marked), expected);
        let ups = |c: &Calibrator| c.faces().iter().map(|f| f.up).collect::<Vec<_>>();
        assert_eq!(ups(&found), ups(&marked));
        let difference = largest_difference(&found.model(), &marked.model());
        assert!(difference <= 1e-6, "{difference:e}");
        // The faces are the tumble's, so the calibration is the truth's, up to the noise.
        let error = error_rms(&scenario.truth.model, &found.model(), 6);
        assert!(error.max() <= 1e-2, "{error}\n{}", found.summary());
        assert_eq!(found.count(RowKind::Gravity), 0);
        let summary = found.summary();
        assert!(
            summary.contains("0 marked, 0 rail, 7 auto, 0 undeclared"),
            "{summary}"
        );
        // Without `auto` the first rest counts by the magnitude of gravity only.
        let plain = calibrate_recording(
            readings,
            &scenario.references,
            &with_faces(Faces::Marked, true),
        )
        .unwrap();
        assert_eq!(plain.faces()[0].source, FaceSource::Undeclared);
        assert_eq!(plain.count(RowKind::Gravity), 1);
    }

    /// On a rail tilted beyond the face angle the rail's rests stay gravity-magnitude rows;
    /// the tumble's square faces are still found.
    #[test]
    fn a_tilted_rail_leaves_its_rests_undeclared() {
        let tilt = 15.0;
        let scenario = crate::sim::rail(&crate::sim::RailConfig {
            seed: 32,
            tilt,
            ..crate::sim::RailConfig::default()
        })
        .unwrap();
        let calibrator =
            calibrate_recording(&scenario.readings, &[], &with_faces(Faces::Auto, false)).unwrap();
        let motions = &scenario.truth.motions;
        let faces = calibrator.faces();
        assert_eq!(faces.len(), motions.len() + 1, "{}", calibrator.summary());
        // Rest i follows motion i − 1: the rail's rests are those up to the first turn.
        let first_turn = motions
            .iter()
            .position(|m| m.kind == crate::sim::MotionKind::Turn)
            .unwrap();
        for (i, face) in faces.iter().enumerate() {
            if i <= first_turn {
                assert_eq!(face.source, FaceSource::Undeclared, "rest {i}: {face:?}");
                assert_eq!(face.up, Vector3::z());
                // The sensor's own misalignment and bias move it by well under a degree.
                assert!(
                    (face.angle.unwrap() - tilt).abs() < 1.0,
                    "rest {i}: {face:?}"
                );
            } else {
                assert_eq!(face.source, FaceSource::Auto, "rest {i}: {face:?}");
            }
        }
        assert_eq!(calibrator.count(RowKind::Gravity), first_turn + 1);
        let summary = calibrator.summary();
        assert!(
            summary.contains(&format!(
                "{} undeclared; gravity magnitude only: rest 1 (",
                first_turn + 1
            )),
            "{summary}"
        );
        let file = calibrator.calibration_file();
        assert_eq!(file.extra["rests"][0]["by"], "undeclared");
        assert_eq!(file.extra["rests"][first_turn + 1]["by"], "auto");
        assert_eq!(file.extra["faces"]["mode"], "auto");
    }

    /// Slides with their marks work as before: every rest is declared by a reference, so
    /// `auto` finds nothing to declare and changes nothing.
    #[test]
    fn auto_faces_change_nothing_when_the_references_declare_every_rest() {
        let rec = rail_and_tumble(17);
        let marked = calibrate_recording(
            &rec.readings,
            &rec.references,
            &with_faces(Faces::Marked, true),
        )
        .unwrap();
        let auto = calibrate_recording(
            &rec.readings,
            &rec.references,
            &with_faces(Faces::Auto, true),
        )
        .unwrap();
        assert_eq!(largest_difference(&marked.model(), &auto.model()), 0.0);
        assert!(auto.faces().iter().all(|f| f.source != FaceSource::Auto));
        assert_eq!(auto.count(RowKind::Slide), marked.count(RowKind::Slide));
    }

    #[test]
    fn unknown_orientations_still_calibrate_scale_and_bias() {
        // Turns into many orientations, no references: gravity magnitude only.
        let mut rec = Recording::new(true_sensor(), 100.0, 0.02, 16);
        rec.rest(4.0);
        let mut rng = crate::calib::testkit::Rng::new(99);
        for _ in 0..30 {
            rec.turn(rng.direction(), 2.0).rest(5.0);
        }
        let config = OfflineConfig {
            calibrator: CalibratorConfig {
                model: ModelKind::Quadratic,
                references: false,
                ..CalibratorConfig::default()
            },
            ..OfflineConfig::default()
        };
        let calibrator = calibrate_recording(&rec.readings, &[], &config).unwrap();
        assert_eq!(calibrator.rests().len(), 31);
        // Gravity magnitudes fix the model up to a rotation of its output: compare what a
        // rotation leaves alone, the magnitude of the corrected specific force.
        let (truth, estimate) = (rec.sensor, calibrator.model());
        let mut rng = crate::calib::testkit::Rng::new(5);
        for _ in 0..500 {
            let a = rng.direction() * (1.5 * STANDARD_GRAVITY * rng.uniform());
            let e = crate::calib::testkit::reading_for(&truth, &a);
            // 31 rests of 500 samples: each mean to 1e-3 m/s^2, the fit to a few 1e-4.
            let error = (estimate.apply(&e).norm() - a.norm()).abs();
            assert!(error < 2e-3, "{a}: {error}");
        }
        let status = calibrator.status();
        assert_eq!(status.hints.len(), 3, "{:?}", status.hints);
        assert!(status.hints.iter().all(|h| h.starts_with("rotation about")));
        assert!(calibrator.gravity_residual_rms(&estimate) < 0.01);
    }
}
