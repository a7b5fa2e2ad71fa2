//! The rail experiment: a rest, slides along the fixture's rails from rest to rest, then an
//! optional six-face tumble. The specific force is in the fixture frame: `g·up` at rest (with
//! `up` the fixture-frame direction that points up, `+z` on the level rail), plus the
//! carriage's acceleration during a slide; during a turn `up` itself rotates.

use std::f64::consts::PI;

use nalgebra::{Rotation3, Unit, Vector3};
use rand::rngs::ChaCha8Rng;
use rand::RngExt;

use super::profile::{minimum_jerk, Excursion};
use super::sensor::{Sensor, SensorConfig};
use super::thermal::Profile;
use super::truth::{MotionKind, MotionTime, RunSettings, Truth};
use super::{duration, non_negative, positive, sample_rate, ConfigError, Stream};
use crate::calib::model::{Reading, STANDARD_GRAVITY};
use crate::io::references::Reference;

/// A rail of the fixture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub fn unit(self) -> Vector3<f64> {
        match self {
            Axis::X => Vector3::x(),
            Axis::Y => Vector3::y(),
            Axis::Z => Vector3::z(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct RailConfig {
    /// Selects the sensor's truth, the motion and the noise.
    pub seed: u64,
    /// Sample rate, Hz.
    pub rate: f64,
    /// m/s^2.
    pub gravity: f64,
    pub sensor: SensorConfig,
    /// The first rest, seconds: the motion detector learns the noise level there.
    pub initial_rest: f64,
    /// The rails used, in the order they are used in each round.
    pub rails: Vec<Axis>,
    /// Slides on each rail, alternately forwards and back.
    pub slides_per_rail: usize,
    /// Whether the six-face tumble follows the slides.
    pub tumble: bool,
    /// Largest lateral play of the carriage, metres (amplitude of a sideways excursion).
    pub lateral_play: f64,
    /// Largest peak acceleration of the knocks at the start and stop of a slide, m/s^2.
    pub knock: f64,
    /// How far the rail is tilted about the fixture's y axis, degrees: its rests have
    /// `up = (sin, 0, cos)` of the tilt instead of `+z`. The tumble's faces stay square.
    pub tilt: f64,
    /// The sensor's temperature over the run (none by default: the samples carry none).
    pub temperature: Profile,
    /// After the tumble, six-face rounds until the temperature has settled, and one more
    /// (the chamber's, or a warm-up's, rests on every face at every temperature).
    pub thermal_rounds: bool,
}

impl Default for RailConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            rate: 200.0,
            gravity: STANDARD_GRAVITY,
            sensor: SensorConfig::default(),
            initial_rest: 6.0,
            rails: vec![Axis::X, Axis::Y, Axis::Z],
            slides_per_rail: 4,
            tumble: true,
            lateral_play: 5e-4,
            knock: 0.5,
            tilt: 0.0,
            temperature: Profile::None,
            thermal_rounds: false,
        }
    }
}

impl RailConfig {
    /// The `thermal` scenario as `calflow sim thermal` makes it by default: this run by the
    /// issue's drifting sensor while the chamber ramps it, with six-face rounds.
    pub fn thermal(self) -> Self {
        Self {
            sensor: SensorConfig {
                drift: crate::sim::DriftConfig::issue(),
                ..self.sensor
            },
            temperature: Profile::issue_chamber(crate::sim::CHAMBER_RATE),
            thermal_rounds: true,
            ..self
        }
    }
}

/// The rests of a thermal round, s: long enough for a rest's mean, short enough that the
/// chamber moves little during one.
const ROUND_REST: f64 = 3.0;

/// The most rounds a run may have (a slow ramp would otherwise ask for hours of samples).
const MAX_ROUNDS: usize = 200;

impl RailConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        sample_rate(self.rate)?;
        positive("gravity", self.gravity)?;
        duration("initial rest", self.initial_rest)?;
        // the detector needs a rest to learn the noise level from
        let rest = self.initial_rest;
        super::require("initial rest", rest, "at least 1 s", rest >= 1.0)?;
        let slides = self.slides_per_rail as f64;
        super::require("slides per rail", slides, "at most 1000", slides <= 1000.0)?;
        non_negative("lateral play", self.lateral_play)?;
        non_negative("knock acceleration", self.knock)?;
        let tilt = self.tilt;
        super::require("tilt", tilt, "within ±45 degrees", tilt.abs() <= 45.0)?;
        self.temperature.validate()?;
        if !self.sensor.drift.is_none() && self.temperature == Profile::None {
            let drift = self.sensor.drift.bias.max(self.sensor.drift.scale);
            return Err(ConfigError {
                name: "a drifting sensor's temperature profile",
                requirement: "given (constant, warm-up or chamber) when the sensor drifts",
                value: drift,
            });
        }
        if self.thermal_rounds && !self.tumble {
            return Err(ConfigError {
                name: "thermal rounds",
                requirement: "after a tumble (the rounds repeat it)",
                value: 1.0,
            });
        }
        Ok(())
    }
}

/// A simulated rail run.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub readings: Vec<Reading>,
    /// One per motion, in order: what a perfect operator would write.
    pub references: Vec<Reference>,
    pub truth: Truth,
}

/// The faces turned up in the tumble, starting from the level rail's `+z`. Each is a quarter
/// turn from the one before, and the last brings the fixture back level.
const TUMBLE: [[f64; 3]; 6] = [
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0],
    [0.0, -1.0, 0.0],
    [0.0, 0.0, 1.0],
];
const TUMBLE_REST: f64 = 3.0;

/// Simulates the rail experiment described by `config`.
pub fn rail(config: &RailConfig) -> Result<Scenario, ConfigError> {
    config.validate()?;
    let mut sensor = Sensor::draw(
        &config.sensor,
        config.rate,
        &mut super::rng(config.seed, Stream::Truth),
        super::rng(config.seed, Stream::RailNoise),
    )?;
    let plan = Plan::draw(config, &mut super::rng(config.seed, Stream::RailMotion));

    let mut segment = 0;
    let readings = super::sample_times(config.rate, plan.end)
        .map(|t| {
            while segment + 1 < plan.segments.len() && t >= plan.segments[segment].end() {
                segment += 1;
            }
            let a = plan.segments[segment].specific_force(t, config.gravity);
            let temp = config.temperature.reported(t, plan.chamber_start);
            Reading {
                t,
                a: sensor.read_at(&a, temp),
                temp,
            }
        })
        .collect();

    let motions = plan
        .segments
        .iter()
        .filter_map(|s| {
            let kind = match s.motion {
                Motion::Rest => return None,
                Motion::Slide(_) => MotionKind::Slide,
                Motion::Turn { .. } => MotionKind::Turn,
            };
            Some(MotionTime {
                kind,
                t0: s.t0,
                t1: s.end(),
            })
        })
        .collect();
    Ok(Scenario {
        readings,
        references: plan.references,
        truth: Truth::of(
            &sensor,
            &config.sensor,
            RunSettings {
                gravity: config.gravity,
                rate: config.rate,
                seed: config.seed,
            },
            motions,
        ),
    })
}

#[derive(Debug, Clone)]
enum Motion {
    Rest,
    /// A minimum-jerk move of `distance` along `direction`, with play and knocks on top
    /// (their times relative to the segment's start).
    Slide(Slide),
    /// `up` turns by `angle` about `axis` (fixture frame), minimum-jerk in the angle.
    Turn {
        axis: Unit<Vector3<f64>>,
        angle: f64,
    },
}

#[derive(Debug, Clone)]
struct Slide {
    direction: Vector3<f64>,
    distance: f64,
    excursions: Vec<Excursion>,
}

/// One piece of the timeline.
#[derive(Debug, Clone)]
struct Segment {
    t0: f64,
    duration: f64,
    /// The fixture-frame direction pointing up at the segment's start.
    up: Vector3<f64>,
    motion: Motion,
}

impl Segment {
    fn end(&self) -> f64 {
        self.t0 + self.duration
    }

    /// The true specific force at time `t`, fixture frame.
    fn specific_force(&self, t: f64, g: f64) -> Vector3<f64> {
        let local = t - self.t0;
        let [fraction, _, fraction_dd] = minimum_jerk(local / self.duration);
        match &self.motion {
            Motion::Rest => self.up * g,
            Motion::Slide(slide) => {
                let along = slide.direction * (slide.distance * fraction_dd)
                    / (self.duration * self.duration);
                let extra: Vector3<f64> =
                    slide.excursions.iter().map(|e| e.acceleration(local)).sum();
                along + extra + self.up * g
            }
            Motion::Turn { axis, angle } => {
                Rotation3::from_axis_angle(axis, angle * fraction) * self.up * g
            }
        }
    }
}

/// The direction up at the rail's rests, in the fixture frame, for a rail tilted by `degrees`
/// about y: exactly `+z` when level.
fn tilted_rail(degrees: f64) -> Vector3<f64> {
    let (sin, cos) = degrees.to_radians().sin_cos();
    Vector3::new(sin, 0.0, cos)
}

/// The drawn timeline and the references that describe it.
struct Plan {
    segments: Vec<Segment>,
    references: Vec<Reference>,
    end: f64,
    up: Vector3<f64>,
    /// When the chamber (if any) starts: the end of the first tumble.
    chamber_start: f64,
}

impl Plan {
    fn draw(config: &RailConfig, rng: &mut ChaCha8Rng) -> Self {
        let mut plan = Plan {
            segments: Vec::new(),
            references: Vec::new(),
            end: 0.0,
            up: tilted_rail(config.tilt),
            chamber_start: 0.0,
        };
        plan.push(config.initial_rest, Motion::Rest);
        for round in 0..config.slides_per_rail {
            let sign = if round % 2 == 0 { 1.0 } else { -1.0 };
            for &rail in &config.rails {
                plan.slide(rail, sign, config, rng);
                plan.push(rng.random_range(2.0..=4.0), Motion::Rest);
            }
        }
        if config.tumble {
            for face in TUMBLE {
                plan.turn(Vector3::from(face), rng.random_range(1.8..=2.4));
                plan.push(TUMBLE_REST, Motion::Rest);
            }
        }
        plan.chamber_start = plan.end;
        if config.thermal_rounds {
            let settled = config.temperature.settled(plan.chamber_start);
            let mut rounds = 0;
            while rounds < MAX_ROUNDS && (plan.end < settled || rounds == 0) {
                for face in TUMBLE {
                    plan.turn(Vector3::from(face), rng.random_range(1.8..=2.4));
                    plan.push(ROUND_REST, Motion::Rest);
                }
                rounds += 1;
            }
            // one more round at the final temperature
            for face in TUMBLE {
                plan.turn(Vector3::from(face), rng.random_range(1.8..=2.4));
                plan.push(ROUND_REST, Motion::Rest);
            }
        }
        plan
    }

    fn push(&mut self, duration: f64, motion: Motion) {
        self.segments.push(Segment {
            t0: self.end,
            duration,
            up: self.up,
            motion,
        });
        self.end += duration;
    }

    /// A slide of 0.1–0.5 m (to the caliper's 0.1 mm, so the reference is exact) in the
    /// direction `sign` along `rail`, taking longer the longer it is, like a hand.
    fn slide(&mut self, rail: Axis, sign: f64, config: &RailConfig, rng: &mut ChaCha8Rng) {
        let length = (rng.random_range(0.1..=0.5) * 1e4_f64).round() / 1e4;
        let duration = (1.0 + 4.0 * length + rng.random_range(-0.3..=0.3)).clamp(1.0, 3.0);
        let direction = rail.unit();
        let distance = sign * length;
        let across = [Axis::X, Axis::Y, Axis::Z]
            .into_iter()
            .filter(|&a| a != rail)
            .map(Axis::unit);

        let mut excursions: Vec<Excursion> = across
            .clone()
            .map(|side| Excursion {
                start: 0.0,
                duration,
                amplitude: side * rng.random_range(-config.lateral_play..=config.lateral_play),
                cycles: rng.random_range(1..=3) as f64,
                phase: rng.random_range(0.0..2.0 * PI),
            })
            .collect();
        // a knock just after the start and one just before the stop, mostly along the rail
        let mut knock = |at_stop: bool| {
            let width = rng.random_range(0.05..=0.1);
            let margin = rng.random_range(0.02..=0.08) * duration;
            let start = if at_stop {
                duration - margin - width
            } else {
                margin
            };
            let mut peak = direction * rng.random_range(-config.knock..=config.knock);
            for side in across.clone() {
                peak += side * rng.random_range(-0.3 * config.knock..=0.3 * config.knock);
            }
            Excursion::knock(start, width, peak)
        };
        let knocks = [knock(false), knock(true)];
        excursions.extend(knocks);

        self.push(
            duration,
            Motion::Slide(Slide {
                direction,
                distance,
                excursions,
            }),
        );
        self.references.push(Reference::Slide {
            direction,
            distance,
        });
    }

    /// A turn that brings `face` up; `face` must be a quarter turn from the current up.
    fn turn(&mut self, face: Vector3<f64>, duration: f64) {
        let axis = Unit::new_normalize(self.up.cross(&face));
        let angle = self.up.dot(&face).clamp(-1.0, 1.0).acos();
        self.push(duration, Motion::Turn { axis, angle });
        self.up = face;
        self.references.push(Reference::Pose { up: face });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::model::Model;

    /// The true specific force of each sample, recovered by applying the truth to noiseless
    /// readings (exact to rounding, see the sensor's tests).
    fn true_forces(scenario: &Scenario) -> Vec<(f64, Vector3<f64>)> {
        let model: Model = scenario.truth.model;
        scenario
            .readings
            .iter()
            .map(|r| (r.t, model.apply(&r.a)))
            .collect()
    }

    fn noiseless(seed: u64) -> Scenario {
        rail(&RailConfig {
            seed,
            sensor: SensorConfig::noiseless(),
            ..RailConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn slides_integrate_to_the_references_and_end_at_rest() {
        let scenario = noiseless(11);
        let forces = true_forces(&scenario);
        let g = scenario.truth.gravity;
        let dt = 1.0 / scenario.truth.rate;
        let mut slides = 0;
        for (motion, reference) in scenario.truth.motions.iter().zip(&scenario.references) {
            let Reference::Slide {
                direction,
                distance,
            } = reference
            else {
                assert_eq!(motion.kind, MotionKind::Turn);
                continue;
            };
            assert_eq!(motion.kind, MotionKind::Slide);
            // trapezoid rule over the window widened by a sample on each side (the force
            // there is exactly g·up, so the widening adds nothing)
            let window: Vec<_> = forces
                .iter()
                .filter(|(t, _)| *t >= motion.t0 - dt && *t <= motion.t1 + dt)
                .map(|(_, a)| a - Vector3::new(0.0, 0.0, g))
                .collect();
            let (mut v, mut p) = (Vector3::zeros(), Vector3::zeros());
            for pair in window.windows(2) {
                let v_next = v + (pair[0] + pair[1]) * (dt / 2.0);
                p += (v + v_next) * (dt / 2.0);
                v = v_next;
            }
            // the brief asks for < 1 mm; the trapezoid error at 200 Hz is ~1e-5 m, so the
            // caliper's 0.1 mm is the bound
            assert!(
                (p - direction * *distance).norm() < 1e-4,
                "{p} vs {distance}"
            );
            // the profiles' own sampling error is ~1e-5 m/s; a missing term would be ≫ 1e-4
            assert!(v.norm() < 1e-4, "ends at {v} m/s");
            assert!((0.1..=0.5).contains(&distance.abs()));
            assert!((1.0..=3.0).contains(&(motion.t1 - motion.t0)));
            slides += 1;
        }
        assert_eq!(slides, 12, "4 slides on each of x, y, z");
        assert_eq!(scenario.references.len(), scenario.truth.motions.len());
    }

    /// The issue's session: the rail at 25 °C, then rounds on every face while the chamber
    /// goes from 10 to 50 °C; each reading is the drifted truth's at its own temperature, and
    /// a sensor without drift is the one its seed always gave.
    #[test]
    fn a_chamber_session_drifts_with_its_temperature() {
        let config = RailConfig {
            seed: 5,
            sensor: SensorConfig {
                drift: crate::sim::DriftConfig::issue(),
                ..SensorConfig::noiseless()
            },
            temperature: Profile::issue_chamber(8.0),
            thermal_rounds: true,
            ..RailConfig::default()
        };
        let scenario = rail(&config).unwrap();
        let truth = scenario.truth.model;
        let drift = truth.thermal.expect("a drifting truth");
        assert_eq!(drift.t_ref, 25.0);
        assert!(drift.bias.abs().max() <= crate::sim::thermal::ISSUE_BIAS_DRIFT);
        assert!(drift.scale.abs().max() <= 2e-4 && drift.scale.abs().max() > 0.0);
        let temps: Vec<f64> = scenario.readings.iter().map(|r| r.temp).collect();
        assert_eq!(temps[0], 25.0);
        assert_eq!(temps.iter().copied().fold(f64::INFINITY, f64::min), 10.0);
        assert_eq!(*temps.last().unwrap(), 50.0);
        // Rest readings give gravity under the truth at their own temperature.
        let g = scenario.truth.gravity;
        let last = scenario.readings.last().unwrap();
        let at = truth.apply_at(&last.a, last.temp);
        assert!((at.norm() - g).abs() < 1e-9, "{at}");
        assert!((truth.apply(&last.a).norm() - g).abs() > 1e-3);
        // Turns of the rounds reference their faces like the tumble's.
        let turns = scenario
            .truth
            .motions
            .iter()
            .filter(|m| m.kind == MotionKind::Turn);
        assert!(turns.count() >= 6 * 6, "rounds after the tumble");
        let plain = rail(&RailConfig {
            seed: 5,
            sensor: SensorConfig::noiseless(),
            ..RailConfig::default()
        })
        .unwrap();
        assert_eq!(plain.truth.model.thermal, None);
        assert_eq!(plain.truth.model.t, truth.t);
        assert_eq!(plain.truth.model.b, truth.b);
        let drifting_without_profile = RailConfig {
            temperature: Profile::None,
            ..config
        };
        let err = rail(&drifting_without_profile).unwrap_err().to_string();
        assert!(err.contains("temperature profile"), "{err}");
    }

    #[test]
    fn rests_feel_gravity_on_the_face_that_is_up() {
        let scenario = noiseless(12);
        let forces = true_forces(&scenario);
        let g = scenario.truth.gravity;
        let motions = &scenario.truth.motions;
        // the rest after motion i lasts until motion i+1 (or the end); the level rail's rests
        // and everything before the first turn are +z up
        let mut up = Vector3::z();
        let mut checked = 0;
        for (i, motion) in motions.iter().enumerate() {
            if let Reference::Pose { up: face } = scenario.references[i] {
                up = face;
            }
            let until = motions.get(i + 1).map_or(f64::INFINITY, |m| m.t0);
            for (_, a) in forces.iter().filter(|(t, _)| *t > motion.t1 && *t < until) {
                assert!(
                    (a - up * g).norm() < 1e-9,
                    "{a} at rest, expected {}",
                    up * g
                );
                checked += 1;
            }
        }
        for (_, a) in forces.iter().filter(|(t, _)| *t < motions[0].t0) {
            assert!((a - Vector3::z() * g).norm() < 1e-9);
        }
        assert!(checked > 1000, "{checked}");
        let poses: Vec<_> = scenario
            .references
            .iter()
            .filter_map(|r| match r {
                Reference::Pose { up } => Some(*up),
                _ => None,
            })
            .collect();
        assert_eq!(poses, TUMBLE.map(Vector3::from).to_vec());
        // the first rest is long enough for the detector: at least 5 s
        assert!(motions[0].t0 >= 5.0);
    }

    #[test]
    fn slides_contain_knocks_and_play() {
        let scenario = noiseless(13);
        let forces = true_forces(&scenario);
        let g = Vector3::new(0.0, 0.0, scenario.truth.gravity);
        let first = scenario.truth.motions[0];
        // an x slide: a knock inside the first tenth of the window, and sideways forces
        let early: Vec<Vector3<f64>> = forces
            .iter()
            .filter(|(t, _)| *t > first.t0 && *t < first.t0 + 0.15 * (first.t1 - first.t0))
            .map(|(_, a)| a - g)
            .collect();
        let jerkiest = early
            .windows(2)
            .map(|w| (w[1] - w[0]).norm())
            .fold(0.0, f64::max);
        // a minimum-jerk move alone changes by < 0.01 m/s^2 per sample there
        assert!(jerkiest > 0.01, "no knock: {jerkiest}");
        let sideways = early.iter().map(|a| a.y.abs()).fold(0.0, f64::max);
        assert!(sideways > 1e-3, "no lateral force: {sideways}");
    }

    #[test]
    fn options_select_rails_and_tumble() {
        let scenario = rail(&RailConfig {
            rails: vec![Axis::Y],
            slides_per_rail: 3,
            tumble: false,
            ..RailConfig::default()
        })
        .unwrap();
        assert_eq!(scenario.references.len(), 3);
        for (i, r) in scenario.references.iter().enumerate() {
            let Reference::Slide {
                direction,
                distance,
            } = r
            else {
                panic!("not a slide: {r:?}");
            };
            assert_eq!(*direction, Vector3::y());
            assert_eq!(distance.signum(), if i % 2 == 0 { 1.0 } else { -1.0 });
        }
        let bad = RailConfig {
            rate: 0.0,
            ..RailConfig::default()
        };
        assert_eq!(
            rail(&bad).unwrap_err().to_string(),
            "sample rate must be finite, > 0 and <= 100000 Hz, got 0"
        );
    }

    #[test]
    fn a_tilted_rail_tilts_its_rests_and_not_the_tumble() {
        let tilt = 12.0_f64;
        let scenario = rail(&RailConfig {
            seed: 12,
            sensor: SensorConfig::noiseless(),
            tilt,
            ..RailConfig::default()
        })
        .unwrap();
        let forces = true_forces(&scenario);
        let g = scenario.truth.gravity;
        let motions = &scenario.truth.motions;
        let at_rest_after = |i: usize| {
            let until = motions.get(i + 1).map_or(f64::INFINITY, |m| m.t0);
            let t = (motions[i].t1 + until.min(motions[i].t1 + 1.0)) / 2.0;
            forces.iter().find(|(at, _)| *at >= t).unwrap().1
        };
        let angle_off_z = |a: Vector3<f64>| a.angle(&Vector3::z()).to_degrees();
        // Before the first motion and after every slide, the rail's tilt.
        assert!((angle_off_z(forces[0].1) - tilt).abs() < 1e-9);
        let first_turn = motions
            .iter()
            .position(|m| m.kind == MotionKind::Turn)
            .unwrap();
        for i in 0..first_turn {
            assert!(
                (angle_off_z(at_rest_after(i)) - tilt).abs() < 1e-9,
                "rest {i}"
            );
        }
        // The tumble's faces are square again, down to the last one, +z.
        for i in first_turn..motions.len() {
            let a = at_rest_after(i);
            assert!((a.norm() - g).abs() < 1e-9);
            assert!(a.amax() > g * (1.0 - 1e-12), "rest after motion {i}: {a}");
        }
        assert!(rail(&RailConfig {
            tilt: 50.0,
            ..RailConfig::default()
        })
        .is_err());
    }

    #[test]
    fn same_seed_same_run_other_seed_other_truth() {
        let config = RailConfig {
            seed: 42,
            ..RailConfig::default()
        };
        let a = rail(&config).unwrap();
        assert_eq!(a, rail(&config).unwrap());
        let b = rail(&RailConfig { seed: 43, ..config }).unwrap();
        assert_ne!(a.truth.model, b.truth.model);
        assert_ne!(a.references, b.references);
        // the sample stream is as designed: 200 Hz from t = 0
        assert_eq!(a.readings[0].t, 0.0);
        assert!((a.readings[1].t - 0.005).abs() < 1e-15);
    }
}
