//! Synthetic recordings for the unit tests: a known sensor, min-jerk slides, turns between
//! faces, rests, seeded white noise.

use nalgebra::{Matrix3, Vector3};

use crate::calib::model::{Model, Reading, STANDARD_GRAVITY};
use crate::io::references::Reference;

/// SplitMix64 with Box–Muller normals: tiny, seeded, good enough for test noise.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(f64::MIN_POSITIVE);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
    }

    /// A uniformly random unit vector.
    pub fn direction(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(self.normal(), self.normal(), self.normal());
            if v.norm() > 1e-6 {
                return v.normalize();
            }
        }
    }
}

/// A sensor that is off by a few percent, with second-order terms and bias.
pub fn true_sensor() -> Model {
    Model {
        t: Matrix3::new(
            1.02, 0.005, -0.003, 0.004, 0.985, 0.006, -0.002, 0.003, 1.01,
        ),
        s: Matrix3::from_diagonal(&Vector3::new(2e-4, -1.5e-4, 1e-4)),
        b: Vector3::new(0.05, -0.08, 0.12),
        thermal: None,
    }
}

/// The reading `E` with `model.apply(E) = a` (Newton's method from the linear solution).
pub fn reading_for(model: &Model, a: &Vector3<f64>) -> Vector3<f64> {
    let mut e = model.t.try_inverse().expect("invertible T") * (a - model.b);
    for _ in 0..6 {
        let jacobian = model.t + model.s * Matrix3::from_diagonal(&(e * 2.0));
        let step = jacobian.try_inverse().expect("invertible Jacobian") * (model.apply(&e) - a);
        e -= step;
    }
    e
}

/// Builds a recording and the references a perfect operator would write.
pub struct Recording {
    pub sensor: Model,
    pub rate: f64,
    pub noise: f64,
    pub gravity: f64,
    pub readings: Vec<Reading>,
    pub references: Vec<Reference>,
    /// The temperature of the samples from now on, °C (NaN: none); a thermal sensor's
    /// readings follow it.
    pub temp: f64,
    /// The true extent of every motion.
    pub motions: Vec<(f64, f64)>,
    /// The face up now.
    up: Vector3<f64>,
    t: f64,
    rng: Rng,
}

impl Recording {
    pub fn new(sensor: Model, rate: f64, noise: f64, seed: u64) -> Self {
        Self {
            sensor,
            rate,
            noise,
            gravity: STANDARD_GRAVITY,
            readings: Vec::new(),
            references: Vec::new(),
            temp: f64::NAN,
            motions: Vec::new(),
            up: Vector3::z(),
            t: 0.0,
            rng: Rng::new(seed),
        }
    }

    fn sample(&mut self, specific_force: Vector3<f64>) {
        let e = reading_for(&self.sensor.at(self.temp), &specific_force);
        let noise = Vector3::from_fn(|_, _| self.noise * self.rng.normal());
        self.readings.push(Reading {
            t: self.t,
            a: e + noise,
            temp: self.temp,
        });
        self.t += 1.0 / self.rate;
    }

    fn samples(&mut self, duration: f64) -> usize {
        (duration * self.rate).round() as usize
    }

    pub fn rest(&mut self, duration: f64) -> &mut Self {
        for _ in 0..self.samples(duration) {
            self.sample(self.up * self.gravity);
        }
        self
    }

    /// A min-jerk slide by `distance` along the unit `direction`.
    pub fn slide(&mut self, direction: Vector3<f64>, distance: f64, duration: f64) -> &mut Self {
        let n = self.samples(duration);
        self.motions.push((self.t, self.t + duration));
        for k in 0..n {
            let s = k as f64 / n as f64;
            let a = distance / duration.powi(2) * (60.0 * s - 180.0 * s * s + 120.0 * s.powi(3));
            self.sample(self.up * self.gravity + direction * a);
        }
        self.references.push(Reference::Slide {
            direction,
            distance,
        });
        self
    }

    /// A turn onto face `up` (gravity swings smoothly from the old face to the new one).
    pub fn turn(&mut self, up: Vector3<f64>, duration: f64) -> &mut Self {
        let n = self.samples(duration);
        self.motions.push((self.t, self.t + duration));
        let from = self.up;
        for k in 0..n {
            let s = k as f64 / n as f64;
            let blend = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
            // Through a side face when turning upside down, so the path never passes zero.
            let side = if from.dot(&up) < -0.5 {
                from.cross(&Vector3::x())
                    .try_normalize(1e-6)
                    .unwrap_or(Vector3::y())
            } else {
                Vector3::zeros()
            };
            let bulge = side * (std::f64::consts::PI * s).sin();
            let direction = (from * (1.0 - blend) + up * blend + bulge).normalize();
            self.sample(direction * self.gravity);
        }
        self.up = up;
        self.references.push(Reference::Pose { up });
        self
    }
}

/// Per-axis RMS of the corrected error over random specific forces up to 1.5 g.
pub fn error_rms(sensor: &Model, estimate: &Model, seed: u64) -> Vector3<f64> {
    let mut rng = Rng::new(seed);
    let mut sum = Vector3::zeros();
    let n = 2000;
    for _ in 0..n {
        let a = rng.direction() * (1.5 * STANDARD_GRAVITY * rng.uniform());
        let error = estimate.apply(&reading_for(sensor, &a)) - a;
        sum += error.component_mul(&error);
    }
    (sum / n as f64).map(f64::sqrt)
}

/// Rail slides along x, y and z of the fixture, alternately forwards and back.
pub fn rail_slides(recording: &mut Recording, per_axis: usize) {
    let lengths = [0.25, 0.18, 0.3, 0.12, 0.22, 0.27];
    recording.rest(4.0);
    for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
        for k in 0..per_axis {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            recording
                .slide(axis, sign * lengths[k % lengths.len()], 2.0)
                .rest(3.0);
        }
    }
}

/// Turns onto each of the six faces in turn and rests there.
pub fn six_face_tumble(recording: &mut Recording, rest: f64) {
    for up in [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        -Vector3::z(),
        Vector3::z(),
    ] {
        recording.turn(up, 2.0).rest(rest);
    }
}
