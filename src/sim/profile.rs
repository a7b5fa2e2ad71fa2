//! Smooth motion profiles with analytic derivatives: the specific force is exact at every
//! sample, and integrates back to exactly the intended displacement.

use std::f64::consts::PI;

use nalgebra::Vector3;

/// The minimum-jerk move from 0 to 1 at normalised time `tau` (clamped to [0, 1]): the
/// fraction done and its first and second derivatives with respect to `tau`. It starts and
/// ends at rest with zero acceleration, like a careful hand.
pub fn minimum_jerk(tau: f64) -> [f64; 3] {
    let t = tau.clamp(0.0, 1.0);
    let t2 = t * t;
    let t3 = t2 * t;
    [
        t3 * (10.0 - 15.0 * t + 6.0 * t2),
        30.0 * t2 * (1.0 - 2.0 * t + t2),
        60.0 * t - 180.0 * t2 + 120.0 * t3,
    ]
}

/// A displacement that leaves its rest position and returns to it:
/// `amplitude · sinⁿ(πσ) · cos(2π·cycles·σ + phase)` for `σ = (t − start)/duration` in
/// [0, 1], zero elsewhere, with `n = ENVELOPE_POWER`. Position, velocity and acceleration
/// vanish at both ends, so it adds play or a knock to a slide without changing where the
/// carriage stops.
/// The envelope's power: the acceleration starts and ends like `σⁿ⁻²`, smooth enough that
/// sampling at the rail's rate integrates it back to zero to well below a micrometre.
const ENVELOPE_POWER: i32 = 6;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Excursion {
    pub start: f64,
    pub duration: f64,
    pub amplitude: Vector3<f64>,
    pub cycles: f64,
    pub phase: f64,
}

impl Excursion {
    /// A single bump of `duration` seconds whose acceleration is `peak` (m/s^2) in its
    /// middle: with `cycles = 0` the acceleration there is `−n·π²·amplitude/duration²`.
    pub fn knock(start: f64, duration: f64, peak: Vector3<f64>) -> Self {
        Self {
            start,
            duration,
            amplitude: -peak * duration * duration / (f64::from(ENVELOPE_POWER) * PI * PI),
            cycles: 0.0,
            phase: 0.0,
        }
    }

    /// The acceleration (m/s^2) at time `t`.
    pub fn acceleration(&self, t: f64) -> Vector3<f64> {
        let sigma = (t - self.start) / self.duration;
        if !(0.0..=1.0).contains(&sigma) {
            return Vector3::zeros();
        }
        let (s, c) = (PI * sigma).sin_cos();
        // envelope f = sinⁿ(πσ) and carrier g = cos(ωσ + φ), differentiated in σ
        let n = f64::from(ENVELOPE_POWER);
        let s_n2 = s.powi(ENVELOPE_POWER - 2);
        let f = s_n2 * s * s;
        let df = n * PI * s_n2 * s * c;
        let ddf = n * PI * PI * s_n2 * ((n - 1.0) - n * s * s);
        let omega = 2.0 * PI * self.cycles;
        let (gs, g) = (omega * sigma + self.phase).sin_cos();
        let dg = -omega * gs;
        let ddg = -omega * omega * g;
        let d2 = ddf * g + 2.0 * df * dg + f * ddg;
        self.amplitude * (d2 / (self.duration * self.duration))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Integrates `acceleration` twice by the trapezoid rule on a fine grid.
    fn integrate(e: &Excursion, end: f64, dt: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (mut v, mut p) = (Vector3::zeros(), Vector3::zeros());
        let mut previous = e.acceleration(0.0);
        let steps = (end / dt).round() as usize;
        for k in 1..=steps {
            let a = e.acceleration(k as f64 * dt);
            let v_next = v + (previous + a) * (dt / 2.0);
            p += (v + v_next) * (dt / 2.0);
            v = v_next;
            previous = a;
        }
        (v, p)
    }

    #[test]
    fn minimum_jerk_derivatives_match_finite_differences() {
        let h = 1e-6;
        for tau in [0.1, 0.3, 0.5, 0.77, 0.9] {
            let [s, ds, dds] = minimum_jerk(tau);
            let [sp, dsp, _] = minimum_jerk(tau + h);
            let [sm, dsm, _] = minimum_jerk(tau - h);
            assert!(((sp - sm) / (2.0 * h) - ds).abs() < 1e-6, "ds at {tau}");
            assert!(((dsp - dsm) / (2.0 * h) - dds).abs() < 1e-5, "dds at {tau}");
            assert!((0.0..=1.0).contains(&s));
        }
        assert_eq!(minimum_jerk(0.0), [0.0, 0.0, 0.0]);
        assert_eq!(minimum_jerk(1.0), [1.0, 0.0, 0.0]);
    }

    #[test]
    fn excursion_returns_to_rest() {
        let e = Excursion {
            start: 0.2,
            duration: 1.3,
            amplitude: Vector3::new(1e-3, -2e-3, 5e-4),
            cycles: 3.0,
            phase: 0.7,
        };
        let (v, p) = integrate(&e, 2.0, 1e-4);
        // exact answer is zero; the trapezoid error at this step is far below these bounds
        assert!(v.norm() < 1e-9, "velocity {v}");
        assert!(p.norm() < 1e-6 * e.amplitude.norm(), "displacement {p}");
        // the peak of the acceleration is where the amplitude says, not zero
        let peak = (0..1000)
            .map(|k| e.acceleration(0.2 + 1.3 * k as f64 / 1000.0).norm())
            .fold(0.0, f64::max);
        assert!(peak > 1e-3, "{peak}");
    }

    #[test]
    fn knock_peaks_as_asked() {
        let peak = Vector3::new(0.8, 0.1, 0.0);
        let knock = Excursion::knock(1.0, 0.05, peak);
        assert!((knock.acceleration(1.025) - peak).norm() < 1e-12);
        assert_eq!(knock.acceleration(0.99), Vector3::zeros());
        // it ends where it started, to a tiny fraction of its own excursion
        let (v, p) = integrate(&knock, 1.2, 1e-4);
        assert!(v.norm() < 1e-9, "{v}");
        assert!(p.norm() < 1e-6 * knock.amplitude.norm(), "{p}");
    }
}
