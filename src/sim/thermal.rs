//! Temperature in the simulator: how the sensor's calibration drifts with it, and how it
//! moves over a run (docs/thermal.md).

use super::{non_negative, require, ConfigError};

/// How far the drawn sensor drifts with temperature. All zero: it does not, and draws
/// nothing (the truths of every seed stay those they always were).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftConfig {
    /// Largest bias slope: `db_i` in `± bias`, m/s^2/°C.
    pub bias: f64,
    /// Largest scale slope: `dT_ii` in `± scale`, 1/°C.
    pub scale: f64,
    /// Largest bias curvature: `d2b_i` in `± curvature`, m/s^2/°C².
    pub curvature: f64,
    /// The temperature the drawn `T`, `S`, `b` hold at, °C.
    pub t_ref: f64,
}

/// 0.6 mg/°C, the issue's bias drift.
pub const ISSUE_BIAS_DRIFT: f64 = 0.6e-3 * crate::calib::model::STANDARD_GRAVITY;
/// 0.02 %/°C, the issue's scale drift.
pub const ISSUE_SCALE_DRIFT: f64 = 2e-4;

impl Default for DriftConfig {
    fn default() -> Self {
        Self {
            bias: 0.0,
            scale: 0.0,
            curvature: 0.0,
            t_ref: 25.0,
        }
    }
}

impl DriftConfig {
    /// The issue's sensor: bias drift up to 0.6 mg/°C, scale drift up to 0.02 %/°C.
    pub fn issue() -> Self {
        Self {
            bias: ISSUE_BIAS_DRIFT,
            scale: ISSUE_SCALE_DRIFT,
            ..Self::default()
        }
    }

    pub fn is_none(&self) -> bool {
        self.bias == 0.0 && self.scale == 0.0 && self.curvature == 0.0
    }

    pub(super) fn validate(&self) -> Result<(), ConfigError> {
        non_negative("bias drift", self.bias)?;
        non_negative("scale drift", self.scale)?;
        non_negative("bias curvature", self.curvature)?;
        let t = self.t_ref;
        require(
            "reference temperature",
            t,
            "within -60..=150 °C",
            (-60.0..=150.0).contains(&t),
        )?;
        // the scale factors stay far from zero over any temperature the profiles reach
        let scale = self.scale;
        require("scale drift", scale, "at most 0.002 per °C", scale <= 2e-3)
    }
}

/// The temperature of the sensor over a run, °C.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Profile {
    /// No temperature: the samples carry none (NaN), and a drifting sensor is refused.
    #[default]
    None,
    Constant(f64),
    /// Powered on at `from`, warming towards `to` with time constant `tau` seconds.
    WarmUp {
        from: f64,
        to: f64,
        tau: f64,
    },
    /// At `before` until the chamber starts (after the rail's tumble), then soaked at `from`
    /// for `soak` seconds, ramped to `to` at `rate` °C per second, and held there.
    Chamber {
        before: f64,
        from: f64,
        soak: f64,
        to: f64,
        rate: f64,
    },
}

/// The resolution of the simulated sensor's temperature output: steps of 0.01 °C.
pub const REPORTED_STEPS_PER_DEGREE: f64 = 100.0;

/// The chamber's default ramp, °C per minute.
pub const CHAMBER_RATE: f64 = 4.0;
/// The warm-up's time constant, s.
pub const WARM_UP_TAU: f64 = 400.0;

impl Profile {
    /// The issue's session: 25 °C on the rail, then a chamber at 10 °C for a minute (two
    /// rounds of rests) and ramped to 50 °C at `per_minute` °C per minute.
    pub fn issue_chamber(per_minute: f64) -> Self {
        Profile::Chamber {
            before: 25.0,
            from: 10.0,
            soak: 60.0,
            to: 50.0,
            rate: per_minute / 60.0,
        }
    }

    pub(super) fn validate(&self) -> Result<(), ConfigError> {
        let temperature =
            |name, t: f64| require(name, t, "within -60..=150 °C", (-60.0..=150.0).contains(&t));
        match *self {
            Profile::None => Ok(()),
            Profile::Constant(t) => temperature("temperature", t),
            Profile::WarmUp { from, to, tau } => {
                temperature("warm-up start", from)?;
                temperature("warm-up end", to)?;
                super::duration("warm-up time constant", tau)
            }
            Profile::Chamber {
                before,
                from,
                soak,
                to,
                rate,
            } => {
                non_negative("chamber soak", soak)?;
                require("chamber soak", soak, "at most 3600 s", soak <= 3600.0)?;
                temperature("temperature before the chamber", before)?;
                temperature("chamber start", from)?;
                temperature("chamber end", to)?;
                let minutes = (to - from).abs() / rate.max(f64::MIN_POSITIVE) / 60.0;
                super::positive("chamber rate", rate)?;
                require(
                    "chamber ramp",
                    minutes,
                    "at most 50 minutes long",
                    minutes <= 50.0,
                )
            }
        }
    }

    /// The temperature the sensor reports at time `t` (the chamber, if any, started at
    /// `chamber_start`), in its steps of 0.01 °C; the sensor drifts by it too. A CSV's
    /// `temp` column (three decimals) holds it exactly (a step count divided, not multiplied,
    /// is the nearest double of its decimal), so a recording calibrates as the live stream.
    pub fn reported(&self, t: f64, chamber_start: f64) -> f64 {
        (self.at(t, chamber_start) * REPORTED_STEPS_PER_DEGREE).round() / REPORTED_STEPS_PER_DEGREE
    }

    /// The temperature at time `t`, with the chamber (if any) started at `chamber_start`.
    pub fn at(&self, t: f64, chamber_start: f64) -> f64 {
        match *self {
            Profile::None => f64::NAN,
            Profile::Constant(c) => c,
            Profile::WarmUp { from, to, tau } => to + (from - to) * (-t / tau).exp(),
            Profile::Chamber {
                before,
                from,
                soak,
                to,
                rate,
            } => {
                if t < chamber_start {
                    return before;
                }
                let ramped = (t - chamber_start - soak).max(0.0) * rate;
                from + (to - from).signum() * ramped.min((to - from).abs())
            }
        }
    }

    /// When the temperature has (practically) stopped moving, s: the end of the chamber's
    /// ramp, five time constants of a warm-up; 0 for a constant one.
    pub fn settled(&self, chamber_start: f64) -> f64 {
        match *self {
            Profile::None | Profile::Constant(_) => 0.0,
            Profile::WarmUp { tau, .. } => 5.0 * tau,
            Profile::Chamber {
                from,
                soak,
                to,
                rate,
                ..
            } => chamber_start + soak + (to - from).abs() / rate,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profiles_follow_their_description() {
        let chamber = Profile::issue_chamber(4.0);
        assert_eq!(chamber.at(10.0, 100.0), 25.0);
        assert_eq!(chamber.at(100.0, 100.0), 10.0);
        assert_eq!(chamber.at(160.0, 100.0), 10.0);
        assert!((chamber.at(160.0 + 300.0, 100.0) - 30.0).abs() < 1e-9);
        assert_eq!(chamber.at(160.0 + 700.0, 100.0), 50.0);
        assert_eq!(chamber.settled(100.0), 760.0);
        let warm = Profile::WarmUp {
            from: 10.0,
            to: 50.0,
            tau: 100.0,
        };
        assert_eq!(warm.at(0.0, 0.0), 10.0);
        assert!((warm.at(warm.settled(0.0), 0.0) - 50.0).abs() < 0.3);
        assert!(Profile::None.at(1.0, 0.0).is_nan());
        assert!(Profile::issue_chamber(0.1).validate().is_err());
        assert!(DriftConfig::issue().validate().is_ok());
        assert!(DriftConfig::default().is_none());
    }
}
