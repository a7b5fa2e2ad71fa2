//! `calflow calibrate --input FILE.csv [--references REFS.toml] [--gravity G] --output CAL.json
//! [--model linear|quadratic|full] [--thermal none|linear|quadratic]`: the calibration chain of the live pipeline, run over a
//! file without processes. Without references every rest is of unknown orientation.

use std::path::PathBuf;

use anyhow::{anyhow, bail};

use crate::calib::calibrator::{calibrate_recording, CalibratorConfig, OfflineConfig};
use crate::calib::model::STANDARD_GRAVITY;
use crate::calib::params::{ModelKind, Thermal};
use crate::calib::references::{check_face_angle, Faces, DEFAULT_FACE_ANGLE};
use crate::io::calibration_file::{CalibrationFile, SessionInfo};
use crate::io::csv::{read_readings, Units};
use crate::io::references;

/// How the numbers in the input file become m/s^2.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnitsName {
    /// Already m/s^2.
    Mps2,
    /// Multiples of standard gravity.
    G,
    /// Raw counts: (raw − offset) / scale, per axis.
    Counts,
}

#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// The samples: t,ax,ay,az.
    #[arg(long)]
    pub input: PathBuf,
    /// One reference per detected motion, in order (references TOML).
    #[arg(long)]
    pub references: Option<PathBuf>,
    /// Local gravity, m/s^2.
    #[arg(long, default_value_t = STANDARD_GRAVITY)]
    pub gravity: f64,
    /// The calibration JSON to write.
    /// (`-` for standard output).
    #[arg(long)]
    pub output: PathBuf,
    /// Which second-order terms to fit.
    #[arg(long, default_value_t = ModelKind::default())]
    pub model: ModelKind,
    /// Units of the input's acceleration columns.
    #[arg(long, value_enum, default_value_t = UnitsName::Mps2)]
    pub units: UnitsName,
    /// Counts per m/s^2 per axis (with `--units counts`).
    #[arg(long, value_delimiter = ',', num_args = 3, value_names = ["SX", "SY", "SZ"])]
    pub scale: Option<Vec<f64>>,
    /// Counts at zero per axis (with `--units counts`).
    #[arg(long, value_delimiter = ',', num_args = 3, value_names = ["OX", "OY", "OZ"])]
    pub offset: Option<Vec<f64>>,
    /// Forgetting factor in (0, 1]; 1 keeps all history.
    #[arg(long, default_value_t = 1.0)]
    pub forgetting: f64,
    /// The sensor's id, written into the calibration file.
    #[arg(long)]
    pub sensor: Option<String>,
    /// `auto`: a rest no reference declares is declared the face its mean points to, when
    /// within `--face-angle` of a sensor axis (`marked`: only references declare faces).
    #[arg(long, default_value_t = Faces::default())]
    pub faces: Faces,
    /// With `--faces auto`: how far a rest's mean may point from a sensor axis, degrees.
    #[arg(long, default_value_t = DEFAULT_FACE_ANGLE)]
    pub face_angle: f64,
    /// Temperature terms to fit: the scale factors linear in temperature and the bias
    /// linear or quadratic (docs/thermal.md); needs a `temp` column.
    #[arg(long, default_value_t = Thermal::None)]
    pub thermal: Thermal,
    /// With `--thermal`: the temperature the terms are about, °C [default: the first rest's].
    #[arg(long, allow_negative_numbers = true)]
    pub t_ref: Option<f64>,
}

fn three(values: &Option<Vec<f64>>, option: &str) -> anyhow::Result<[f64; 3]> {
    let Some(values) = values else {
        bail!("--units counts needs --{option} X,Y,Z");
    };
    match values.as_slice() {
        [x, y, z] if [x, y, z].iter().all(|v| v.is_finite()) => Ok([*x, *y, *z]),
        _ => bail!("--{option} needs three finite numbers X,Y,Z"),
    }
}

impl CalibrateArgs {
    fn units(&self) -> anyhow::Result<Units> {
        Ok(match self.units {
            UnitsName::Mps2 => Units::MetresPerSecond2,
            UnitsName::G => Units::G,
            UnitsName::Counts => {
                let scale = three(&self.scale, "scale")?;
                if scale.contains(&0.0) {
                    bail!("--scale must not be zero");
                }
                Units::Counts {
                    scale,
                    offset: three(&self.offset, "offset")?,
                }
            }
        })
    }
}

pub fn run(args: &CalibrateArgs) -> anyhow::Result<()> {
    if !(args.gravity.is_finite() && args.gravity > 0.0) {
        bail!("--gravity must be a positive number of m/s^2");
    }
    if !(args.forgetting > 0.0 && args.forgetting <= 1.0) {
        bail!("--forgetting must be in (0, 1]");
    }
    check_face_angle(args.face_angle).map_err(|m| anyhow!("--face-angle {m}"))?;
    crate::io::paths::check_distinct(
        &[
            ("--input", Some(&args.input)),
            ("--references", args.references.as_deref()),
        ],
        &[("--output", Some(&args.output))],
    )
    .map_err(|m| anyhow!("calflow calibrate: {m}"))?;
    if args.t_ref.is_some() && args.thermal.is_none() {
        bail!("--t-ref applies to --thermal linear or quadratic only");
    }
    if let Some(t_ref) = args.t_ref.filter(|t| !t.is_finite()) {
        bail!("--t-ref must be a finite temperature in °C, not {t_ref}");
    }
    let readings = read_readings(&args.input, args.units()?)?;
    if !args.thermal.is_none() {
        if let Some(index) = readings.iter().position(|r| !r.temp.is_finite()) {
            bail!(
                "{}: --thermal {} needs every sample's temperature, and sample {} (t = {} s) has \
                 none (a `temp` column)",
                args.input.display(),
                args.thermal,
                index + 1,
                readings[index].t
            );
        }
    }
    let refs = match &args.references {
        Some(path) => references::load(path)?,
        None => Vec::new(),
    };
    let config = OfflineConfig {
        calibrator: CalibratorConfig {
            model: args.model,
            gravity: args.gravity,
            forgetting: args.forgetting,
            references: args.references.is_some(),
            faces: args.faces,
            face_angle: args.face_angle,
            thermal: args.thermal,
            t_ref: args.t_ref,
            ..CalibratorConfig::default()
        },
        ..OfflineConfig::default()
    };
    let calibrator = calibrate_recording(&readings, &refs, &config)
        .map_err(|e| anyhow!("{}: {e}", args.input.display()))?;
    if let (Some(warning), Some(path)) = (calibrator.unused_references(), &args.references) {
        tracing::warn!("{}: {warning}", path.display());
    }
    let mut file: CalibrationFile = calibrator.calibration_file();
    file.sensor = args.sensor.clone();
    file.session = Some(
        SessionInfo::of(&args.input)
            .map_err(|e| anyhow!("{}: cannot read: {e}", args.input.display()))?,
    );
    if let Some(units) = &mut file.units {
        units.input_conversion = match args.units {
            UnitsName::Mps2 => serde_json::Value::Null,
            UnitsName::G => serde_json::json!({"from": "g"}),
            UnitsName::Counts => serde_json::json!({
                "from": "counts", "scale": args.scale, "offset": args.offset,
            }),
        };
    }
    file.save(&args.output)?;
    // With `--output -` the calibration is standard output, and the summary goes beside it.
    let summary = format!("{}wrote {}\n", calibrator.summary(), args.output.display());
    match crate::io::atomic::is_stdout(&args.output) {
        true => eprint!("{summary}"),
        false => print!("{summary}"),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::testkit::{error_rms, rail_slides, six_face_tumble, true_sensor, Recording};
    use crate::io::csv::{write_samples, Layout};
    use crate::runtime::records::Sample;

    fn args(dir: &std::path::Path, references: bool) -> CalibrateArgs {
        CalibrateArgs {
            input: dir.join("run.csv"),
            references: references.then(|| dir.join("refs.toml")),
            gravity: STANDARD_GRAVITY,
            output: dir.join("cal.json"),
            model: ModelKind::Quadratic,
            units: UnitsName::Mps2,
            scale: None,
            offset: None,
            forgetting: 1.0,
            sensor: Some("imu-7".into()),
            faces: Faces::Marked,
            face_angle: DEFAULT_FACE_ANGLE,
            thermal: Thermal::None,
            t_ref: None,
        }
    }

    #[test]
    fn calibrates_a_file_with_references() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, 21);
        rail_slides(&mut rec, 4);
        six_face_tumble(&mut rec, 6.0);
        let samples: Vec<Sample> = rec.readings.iter().map(Sample::from).collect();
        write_samples(&dir.path().join("run.csv"), &Layout::readings(), &samples).unwrap();
        std::fs::write(
            dir.path().join("refs.toml"),
            references::to_toml(&rec.references),
        )
        .unwrap();
        run(&args(dir.path(), true)).unwrap();
        let file = CalibrationFile::load(&dir.path().join("cal.json")).unwrap();
        // The CSV keeps 9 decimals; the file's model is as good as the library's.
        assert!(error_rms(&rec.sensor, &file.model(), 4).max() <= 1e-3);
        assert_eq!(file.extra["model"], "quadratic");
        assert_eq!(file.equations["slide"], 36);
        assert!(file.std["b"][0].as_f64().unwrap() > 0.0);
        // What the file says of itself.
        assert_eq!(file.schema, crate::io::calibration_file::SCHEMA);
        assert_eq!(file.sensor.as_deref(), Some("imu-7"));
        assert_eq!(
            file.calflow_version.as_deref(),
            Some(env!("CARGO_PKG_VERSION"))
        );
        let created = file.created.as_deref().unwrap();
        assert!(created.len() == 20 && created.ends_with('Z'), "{created}");
        let session = file.session.as_ref().unwrap();
        assert_eq!(
            session.file,
            dir.path().join("run.csv").display().to_string()
        );
        assert_eq!(session.sha256.len(), 64);
        assert_eq!(file.units.as_ref().unwrap().s, "1/(m/s^2)");
        let covariance = file.covariance.as_ref().unwrap();
        assert_eq!(covariance.parameters.len(), 15);
        let b_x = covariance
            .parameters
            .iter()
            .position(|p| p == "b_x")
            .unwrap();
        let std_b_x = file.std["b"][0].as_f64().unwrap();
        assert!((covariance.matrix[b_x][b_x].sqrt() - std_b_x).abs() <= 1e-12);
    }

    #[test]
    fn a_thermal_calibration_needs_every_temperature() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = Recording::new(true_sensor(), 200.0, 0.02, 22);
        rec.temp = 25.0;
        rail_slides(&mut rec, 1);
        rec.readings[40].temp = f64::NAN;
        let samples: Vec<Sample> = rec.readings.iter().map(Sample::from).collect();
        let layout = Layout::readings_with_temperature();
        write_samples(&dir.path().join("run.csv"), &layout, &samples).unwrap();
        let mut thermal = args(dir.path(), false);
        thermal.thermal = Thermal::Linear;
        let err = run(&thermal).unwrap_err().to_string();
        assert_eq!(
            err,
            format!(
                "{}: --thermal linear needs every sample's temperature, and sample 41 (t = 0.2 s) \
                 has none (a `temp` column)",
                dir.path().join("run.csv").display()
            )
        );
        let mut stray = args(dir.path(), false);
        stray.t_ref = Some(20.0);
        let err = run(&stray).unwrap_err().to_string();
        assert_eq!(err, "--t-ref applies to --thermal linear or quadratic only");
    }

    #[test]
    fn counts_need_scale_and_offset() {
        let dir = tempfile::tempdir().unwrap();
        let mut bad = args(dir.path(), false);
        bad.units = UnitsName::Counts;
        let err = run(&bad).unwrap_err().to_string();
        assert_eq!(err, "--units counts needs --scale X,Y,Z");
    }
}
