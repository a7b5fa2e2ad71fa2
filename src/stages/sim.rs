//! `kind = "sim"`: the built-in simulator as a source: the rail experiment (slides and a
//! six-face tumble), the same followed by a chamber's temperature ramp, or a two-axis-table
//! run, from a sensor whose true calibration is known.

use super::source::Pacer;
use super::{
    in_range, one_of, positive, KeyDefault, KeyError, Keys, KindSpec, PortSpec, ValueType,
};
use crate::calib::model::STANDARD_GRAVITY;
use crate::io::references;
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::Ending;
use crate::runtime::records::{Record, Sample};
use crate::runtime::stage::StageContext;
use crate::sim::{self, RailConfig, SensorConfig, TableConfig, TableRun, Truth};

pub const SPEC: KindSpec = KindSpec {
    kind: "sim",
    summary: "simulates a sensor on the rail or the two-axis table, with a known truth",
    latency_ms: 1.0,
    inputs: &[],
    outputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: false,
        help: "the simulated sensor's readings",
    }],
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[
        PathKey::new("truth", Access::Replace),
        PathKey::new("references", Access::Replace),
    ],
    run: Some(run),
};

stage_keys! {
    struct Config {
        scenario: String = KeyDefault::Str("rail"),
            "rail; thermal (the rail at 25 °C by a sensor that drifts with temperature, then six-face rounds while a chamber ramps 10 → 50 °C, 803 s; docs/thermal.md); table-train or table-verify";
        seed: i64 = KeyDefault::Integer(1),
            "selects the sensor's true calibration, the motion and the noise";
        speed: f64 = KeyDefault::Float(1.0),
            "1 real time, 20 twenty times faster, 0 as fast as possible";
        clock: String = KeyDefault::Str("session"),
            "session: `t` counts seconds from the session's start; monotonic: `t` is the host's CLOCK_MONOTONIC when the sample is due, as a sensor read live by this host (real time only, speed = 1), so a tap can measure each sample's latency";
        rate: f64 = KeyDefault::Float(200.0),
            "sample rate, Hz";
        noise: f64 = KeyDefault::Float(0.02),
            "white noise of the sensor, m/s^2 (standard deviation)";
        tumble: bool = KeyDefault::Bool(true),
            "rail and thermal: end the rail run with the six-face tumble";
        repeat as "loop": bool = KeyDefault::Bool(false),
            "repeat the run for ever (continuous calibration); the run then never ends by itself";
        batch: i64 = KeyDefault::Integer(256),
            "most samples per published batch";
        truth: Option<String> = KeyDefault::Optional(ValueType::String),
            "write the true calibration and motion times here (calibration JSON)";
        references: Option<String> = KeyDefault::Optional(ValueType::String),
            "rail and thermal: write the references of every motion here (references TOML)";
    }
}

/// The readings and truth of the configured run.
impl Keys for Config {
    fn check(&self) -> Result<(), KeyError> {
        one_of(
            "scenario",
            &self.scenario,
            &["rail", "thermal", "table-train", "table-verify"],
        )?;
        if self.seed < 0 {
            return Err(KeyError::new(
                "seed",
                format!("must not be negative, not {}", self.seed),
            ));
        }
        one_of("clock", &self.clock, &["session", "monotonic"])?;
        if self.clock == "monotonic" && self.speed != 1.0 {
            return Err(KeyError::new(
                "clock",
                format!(
                    "`monotonic` runs in real time: set `speed = 1`, not {}",
                    self.speed
                ),
            ));
        }
        positive("rate", self.rate, 100_000.0)?;
        in_range("noise", self.noise, 0.0, 100.0)?;
        super::source::check_pacing(self.speed, self.batch)
    }

    fn check_files(&self) -> Result<(), KeyError> {
        for (key, path) in [("truth", &self.truth), ("references", &self.references)] {
            if let Some(path) = path {
                super::writable(key, path)?;
            }
        }
        Ok(())
    }
}

fn generate(config: &Config, stage: &str) -> anyhow::Result<(Vec<Sample>, Truth)> {
    let seed = u64::try_from(config.seed)
        .map_err(|_| anyhow::anyhow!("stage `{stage}`: `seed` must not be negative"))?;
    let sensor = SensorConfig {
        noise_std: config.noise,
        ..SensorConfig::default()
    };
    let invalid = |e: sim::ConfigError| anyhow::anyhow!("stage `{stage}`: {e}");
    let table_run = match config.scenario.as_str() {
        "rail" | "thermal" => None,
        "table-train" => Some(TableRun::Train),
        "table-verify" => Some(TableRun::Verify),
        other => anyhow::bail!(
            "stage `{stage}`: `scenario = \"{other}\"`: expected rail, thermal, table-train or table-verify"
        ),
    };
    match table_run {
        None => {
            let rail = RailConfig {
                seed,
                rate: config.rate,
                gravity: STANDARD_GRAVITY,
                sensor,
                tumble: config.tumble,
                ..RailConfig::default()
            };
            let rail = match config.scenario.as_str() {
                "thermal" => rail.thermal(),
                _ => rail,
            };
            let scenario = sim::rail(&rail).map_err(invalid)?;
            if let Some(path) = &config.references {
                crate::io::atomic::write(
                    std::path::Path::new(path),
                    references::to_toml(&scenario.references).as_bytes(),
                )
                .map_err(|e| anyhow::anyhow!("{path}: cannot write: {e}"))?;
            }
            let samples = scenario.readings.iter().map(Sample::from).collect();
            Ok((samples, scenario.truth))
        }
        Some(run) => {
            if config.references.is_some() {
                anyhow::bail!(
                    "stage `{stage}`: `references` applies to the rail and thermal scenarios only"
                );
            }
            let scenario = sim::table(
                &TableConfig {
                    seed,
                    rate: config.rate,
                    gravity: STANDARD_GRAVITY,
                    sensor,
                    ..TableConfig::default()
                },
                run,
            )
            .map_err(invalid)?;
            // The table's reference travels with every sample, so a recording can train.
            Ok((scenario.rows, scenario.truth))
        }
    }
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    let config: Config = ctx.config()?;
    let (samples, truth) = generate(&config, ctx.name())?;
    if let Some(path) = &config.truth {
        truth.save(std::path::Path::new(path))?;
    }
    let stream = super::source::passes(samples, 1.0 / config.rate, config.repeat);
    let pacer = match config.clock.as_str() {
        "monotonic" => Pacer::monotonic(),
        _ => Pacer::new(config.speed),
    };
    super::source::play(ctx, stream, pacer, config.batch as usize)
}

#[cfg(test)]
mod tests {
    use crate::runtime::driver::Ending;
    use crate::runtime::harness::Harness;
    use crate::runtime::records::Sample;

    /// The source sends the whole simulated session, numbered from 0, then ends.
    #[test]
    fn the_whole_session_is_sent_in_order() {
        let (samples, _) = super::super::test_session();
        let mut stage = Harness::new("sim", "seed = 3\nspeed = 0")
            .output::<Sample>("samples")
            .start()
            .unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let out: Vec<Sample> = stage.received("samples");
        assert_eq!(out.len(), samples.len());
        assert!(out.iter().enumerate().all(|(i, s)| s.seq == i as u64));
        assert_eq!(out.last().unwrap().a(), samples.last().unwrap().a());
    }
}
