//! `calflow sim rail|thermal|table-train|table-verify|static --seed N --out FILE.csv [--truth
//! FILE.json] [--refs FILE.toml]`: writes a simulated run, the truth it was made from and, for
//! the rail, the references a perfect operator would write.

use std::path::PathBuf;

use anyhow::{anyhow, bail};

use crate::calib::model::STANDARD_GRAVITY;
use crate::io::{atomic, csv, references};
use crate::runtime::records::Sample;
use crate::sim::{
    self, Axis, DriftConfig, Profile, RailConfig, RestConfig, SensorConfig, TableConfig, TableRun,
    Truth, CHAMBER_RATE, WARM_UP_TAU,
};

/// The experiment to simulate.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimScenario {
    /// Slides along the fixture's rails, then a six-face tumble.
    Rail,
    /// The rail run at 25 °C by a sensor that drifts with temperature, then six-face rounds
    /// while a chamber ramps it from 10 to 50 °C (or while it warms up); samples carry `temp`.
    Thermal,
    /// 24 constant-acceleration experiments on the two-axis table.
    TableTrain,
    /// A periodically varying acceleration on the two-axis table.
    TableVerify,
    /// The sensor at rest, +z up, for its noise figures (`calflow allan`).
    Static,
}

#[derive(clap::Args, Debug)]
pub struct SimArgs {
    #[arg(value_enum)]
    pub scenario: SimScenario,
    /// Selects the sensor (its true calibration), the motion and the noise.
    #[arg(long)]
    pub seed: u64,
    /// The samples: t,ax,ay,az (table runs add ref_ax,ref_ay,ref_az).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the true calibration, the settings and the motion times (calibration JSON).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Also write the references of every motion (references TOML; rail only).
    #[arg(long)]
    pub refs: Option<PathBuf>,
    /// Sample rate, Hz [default: 200 for the rail, 100 for the table and static].
    #[arg(long)]
    pub rate: Option<f64>,
    /// Sensor white noise, standard deviation in m/s^2.
    #[arg(long, default_value_t = SensorConfig::default().noise_std)]
    pub noise: f64,
    /// More white noise as a density, m/s^2/√Hz (its `N`; per sample N·√rate).
    #[arg(long, default_value_t = SensorConfig::default().noise_density)]
    pub noise_density: f64,
    /// Bias random walk, m/s^3/√Hz (its `K`; per sample a step of K/√rate).
    #[arg(long, default_value_t = SensorConfig::default().bias_walk)]
    pub bias_walk: f64,
    /// Static only: length of the recording, s [default: 3600].
    #[arg(long)]
    pub duration: Option<f64>,
    /// Quantisation step of the readings, m/s^2 (0 for none).
    #[arg(long, default_value_t = SensorConfig::default().quantisation)]
    pub quantisation: f64,
    /// Gravity, m/s^2.
    #[arg(long, default_value_t = STANDARD_GRAVITY)]
    pub gravity: f64,
    /// table-train only: the pose set, 0 for the designed grid, others for jittered grids [default: 0].
    #[arg(long)]
    pub poses: Option<u64>,
    /// Rail only: leave out the six-face tumble.
    #[arg(long)]
    pub no_tumble: bool,
    /// Rail only: the rails to slide along, comma separated [default: x,y,z].
    #[arg(long, value_enum, value_delimiter = ',')]
    pub rails: Option<Vec<Axis>>,
    /// Rail only: slides on each rail, alternately forwards and back [default: 4].
    #[arg(long)]
    pub slides: Option<usize>,
    /// Rail only: the rail tilted by this many degrees about the fixture's y axis, so that
    /// its rests are not square to gravity [default: 0, level].
    #[arg(long, allow_negative_numbers = true)]
    pub tilt: Option<f64>,
    /// Thermal only: how the temperature moves after the rail's tumble [default: chamber].
    #[arg(long, value_enum)]
    pub profile: Option<ProfileName>,
    /// Thermal only: the chamber's ramp, °C per minute (10 to 50 °C) [default: 4].
    #[arg(long)]
    pub chamber_rate: Option<f64>,
    /// Thermal only: largest bias drift, m/s^2/°C [default: 0.6 mg/°C = 0.00588].
    #[arg(long)]
    pub bias_drift: Option<f64>,
    /// Thermal only: largest scale drift, 1/°C [default: 0.02 %/°C = 0.0002].
    #[arg(long)]
    pub scale_drift: Option<f64>,
}

/// The temperature profile of a thermal run.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProfileName {
    /// 25 °C on the rail, then soaked at 10 °C and ramped to 50 °C.
    Chamber,
    /// Powered on at 10 °C, warming towards 50 °C (time constant 400 s) from the start.
    WarmUp,
}

pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    crate::io::paths::check_distinct(
        &[],
        &[
            ("--out", Some(&args.out)),
            ("--truth", args.truth.as_deref()),
            ("--refs", args.refs.as_deref()),
        ],
    )
    .map_err(|m| anyhow!("calflow sim: {m}"))?;
    let sensor = SensorConfig {
        noise_std: args.noise,
        noise_density: args.noise_density,
        bias_walk: args.bias_walk,
        quantisation: args.quantisation,
        ..SensorConfig::default()
    };
    let invalid = |e: sim::ConfigError| anyhow!("calflow sim: {e}");
    if args.duration.is_some() && args.scenario != SimScenario::Static {
        bail!("calflow sim: --duration applies to static only; the other runs last as their motions do");
    }
    if args.scenario != SimScenario::Thermal {
        let given = [
            ("--profile", args.profile.is_some()),
            ("--chamber-rate", args.chamber_rate.is_some()),
            ("--bias-drift", args.bias_drift.is_some()),
            ("--scale-drift", args.scale_drift.is_some()),
        ];
        if let Some((flag, _)) = given.iter().find(|(_, given)| *given) {
            bail!(
                "calflow sim: {flag} applies to thermal only; the other runs keep one temperature"
            );
        }
    }
    let (truth, samples): (Truth, usize) = match args.scenario {
        SimScenario::Rail
        | SimScenario::Thermal
        | SimScenario::TableVerify
        | SimScenario::Static
            if args.poses.is_some() =>
        {
            bail!("calflow sim: --poses applies to table-train only; the other runs have no poses")
        }
        SimScenario::Static => {
            refuse_rail_options(args, "a static run has no motions")?;
            let defaults = RestConfig::default();
            let config = RestConfig {
                seed: args.seed,
                rate: args.rate.unwrap_or(defaults.rate),
                duration: args.duration.unwrap_or(defaults.duration),
                gravity: args.gravity,
                sensor,
            };
            let scenario = sim::rest(&config).map_err(invalid)?;
            let samples: Vec<Sample> = scenario.readings.iter().map(Sample::from).collect();
            csv::write_samples(&args.out, &csv::Layout::readings(), &samples)?;
            (scenario.truth, scenario.readings.len())
        }
        SimScenario::Rail | SimScenario::Thermal => {
            let defaults = RailConfig::default();
            let thermal = args.scenario == SimScenario::Thermal;
            let issue = DriftConfig::issue();
            let sensor = SensorConfig {
                drift: match thermal {
                    true => DriftConfig {
                        bias: args.bias_drift.unwrap_or(issue.bias),
                        scale: args.scale_drift.unwrap_or(issue.scale),
                        ..issue
                    },
                    false => DriftConfig::default(),
                },
                ..sensor
            };
            let temperature = match (thermal, args.profile) {
                (false, _) => Profile::None,
                (true, None | Some(ProfileName::Chamber)) => {
                    Profile::issue_chamber(args.chamber_rate.unwrap_or(CHAMBER_RATE))
                }
                (true, Some(ProfileName::WarmUp)) if args.chamber_rate.is_some() => {
                    bail!("calflow sim: --chamber-rate applies to --profile chamber only")
                }
                (true, Some(ProfileName::WarmUp)) => Profile::WarmUp {
                    from: 10.0,
                    to: 50.0,
                    tau: WARM_UP_TAU,
                },
            };
            let config = RailConfig {
                seed: args.seed,
                rate: args.rate.unwrap_or(defaults.rate),
                gravity: args.gravity,
                sensor,
                rails: args.rails.clone().unwrap_or(defaults.rails.clone()),
                slides_per_rail: args.slides.unwrap_or(defaults.slides_per_rail),
                tumble: !args.no_tumble,
                tilt: args.tilt.unwrap_or(defaults.tilt),
                temperature,
                thermal_rounds: thermal,
                ..defaults
            };
            let scenario = sim::rail(&config).map_err(invalid)?;
            let samples: Vec<Sample> = scenario.readings.iter().map(Sample::from).collect();
            let layout = match thermal {
                true => csv::Layout::readings_with_temperature(),
                false => csv::Layout::readings(),
            };
            csv::write_samples(&args.out, &layout, &samples)?;
            if let Some(path) = &args.refs {
                let text = references::to_toml(&scenario.references);
                atomic::write(path, text.as_bytes())
                    .map_err(|e| anyhow!("{}: cannot write: {e}", path.display()))?;
            }
            (scenario.truth, scenario.readings.len())
        }
        SimScenario::TableTrain | SimScenario::TableVerify => {
            refuse_rail_options(
                args,
                "a table run has no rail motions (every row of its CSV carries its reference)",
            )?;
            let defaults = TableConfig::default();
            let config = TableConfig {
                seed: args.seed,
                pose_set: args.poses.unwrap_or(defaults.pose_set),
                rate: args.rate.unwrap_or(defaults.rate),
                gravity: args.gravity,
                sensor,
                ..defaults
            };
            let run = if args.scenario == SimScenario::TableTrain {
                TableRun::Train
            } else {
                TableRun::Verify
            };
            let scenario = sim::table(&config, run).map_err(invalid)?;
            csv::write_table(&args.out, &scenario.rows)?;
            (scenario.truth, scenario.rows.len())
        }
    };
    if let Some(path) = &args.truth {
        truth.save(path)?;
    }
    eprintln!(
        "wrote {samples} samples ({:.1} s at {} Hz) to {}",
        samples as f64 / truth.rate,
        truth.rate,
        args.out.display()
    );
    Ok(())
}

/// A table or static run has no motions to reference and no rails; `why` says so.
fn refuse_rail_options(args: &SimArgs, why: &str) -> anyhow::Result<()> {
    let given = [
        ("--refs", args.refs.is_some()),
        ("--no-tumble", args.no_tumble),
        ("--rails", args.rails.is_some()),
        ("--slides", args.slides.is_some()),
        ("--tilt", args.tilt.is_some()),
    ];
    if let Some((flag, _)) = given.iter().find(|(_, given)| *given) {
        bail!("calflow sim: {flag} applies to the rail only; {why}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        sim: SimArgs,
    }

    fn args(line: &str) -> SimArgs {
        Cli::try_parse_from(std::iter::once("sim").chain(line.split_whitespace()))
            .unwrap()
            .sim
    }

    #[test]
    fn rail_writes_samples_truth_and_references() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().display();
        run(&args(&format!(
            "rail --seed 4 --out {d}/r.csv --truth {d}/t.json --refs {d}/r.toml --no-tumble --rails x,z --slides 2"
        )))
        .unwrap();
        let readings =
            csv::read_readings(&dir.path().join("r.csv"), csv::Units::default()).unwrap();
        let refs = references::load(&dir.path().join("r.toml")).unwrap();
        let truth = Truth::load(&dir.path().join("t.json")).unwrap();
        assert_eq!(refs.len(), 4, "two slides on each of two rails, no tumble");
        assert_eq!(truth.motions.len(), 4);
        assert_eq!(truth.seed, 4);
        assert_eq!(truth.rate, 200.0);
        // the file holds what the library generated, to the CSV's 9 decimals
        let scenario = sim::rail(&RailConfig {
            seed: 4,
            rails: vec![Axis::X, Axis::Z],
            slides_per_rail: 2,
            tumble: false,
            ..RailConfig::default()
        })
        .unwrap();
        assert_eq!(readings.len(), scenario.readings.len());
        for (file, generated) in readings.iter().zip(&scenario.readings) {
            assert!((file.a - generated.a).norm() < 1e-8);
        }
        assert_eq!(refs, scenario.references);
        // serde_json reads floats back to within an ulp or so, not always bit for bit
        let model = scenario.truth.model;
        assert!((truth.model.t - model.t).norm() < 1e-12);
        assert!((truth.model.s - model.s).norm() < 1e-15);
        assert!((truth.model.b - model.b).norm() < 1e-12);
        for (file, generated) in truth.motions.iter().zip(&scenario.truth.motions) {
            assert_eq!(file.kind, generated.kind);
            assert!((file.t0 - generated.t0).abs() + (file.t1 - generated.t1).abs() < 1e-12);
        }
    }

    #[test]
    fn static_runs_carry_the_noise_figures_in_their_truth() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().display();
        run(&args(&format!(
            "static --seed 2 --out {d}/s.csv --truth {d}/s.json --duration 20 --rate 50 \
             --noise 0 --noise-density 0.001 --bias-walk 0.0002"
        )))
        .unwrap();
        let readings =
            csv::read_readings(&dir.path().join("s.csv"), csv::Units::default()).unwrap();
        assert_eq!(readings.len(), 1000, "20 s at 50 Hz");
        let truth = Truth::load(&dir.path().join("s.json")).unwrap();
        assert_eq!((truth.noise_density, truth.bias_walk), (0.001, 0.0002));
        assert_eq!(truth.rate, 50.0);
        let err = run(&args(&format!(
            "rail --seed 1 --out {d}/r.csv --duration 5"
        )))
        .unwrap_err()
        .to_string();
        assert!(
            err.starts_with("calflow sim: --duration applies to static only"),
            "{err}"
        );
        let err = run(&args(&format!(
            "static --seed 1 --out {d}/r.csv --slides 2"
        )))
        .unwrap_err()
        .to_string();
        assert!(err.ends_with("a static run has no motions"), "{err}");
        assert!(!dir.path().join("r.csv").exists());
    }

    #[test]
    fn table_runs_write_references_per_row_and_refuse_rail_options() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().display();
        run(&args(&format!(
            "table-verify --seed 4 --out {d}/v.csv --rate 50"
        )))
        .unwrap();
        let rows = csv::read_table(&dir.path().join("v.csv")).unwrap();
        assert_eq!(rows.len(), 3000, "60 s at 50 Hz");

        let err = run(&args(&format!(
            "table-train --seed 4 --out {d}/t.csv --refs {d}/t.toml"
        )))
        .unwrap_err()
        .to_string();
        assert!(
            err.starts_with("calflow sim: --refs applies to the rail only"),
            "{err}"
        );
        assert!(
            !dir.path().join("t.csv").exists(),
            "nothing written on refusal"
        );

        let err = run(&args(&format!(
            "rail --seed 1 --out {d}/r.csv --noise=-0.1"
        )))
        .unwrap_err()
        .to_string();
        assert_eq!(
            err,
            "calflow sim: sensor noise standard deviation must be finite and >= 0, got -0.1"
        );
    }
}
