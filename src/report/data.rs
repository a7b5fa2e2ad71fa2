//! The numbers a report shows, gathered from the calibration JSON, the session recording and
//! the verify data.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context as _};
use nalgebra::Vector3;

use crate::calib::calibrator::{calibrate_recording, CalibratorConfig, OfflineConfig};
use crate::calib::detector::{Detector, Segment};
use crate::calib::equations::{Row, RowKind};
use crate::calib::model::{Model, Reading};
use crate::calib::params::{Layout, ModelKind, Thermal};
use crate::calib::references::FaceSource;
use crate::calib::rls::Rls;
use crate::io::calibration_file::CalibrationFile;
use crate::io::csv::{read_readings, read_table, Units};
use crate::io::references;
use crate::nn::metrics::Metrics;
use crate::sim::Truth;

/// Most points a time series keeps for drawing: enough for a page-wide figure.
const MAX_PLOT_POINTS: usize = 4000;

/// Where the verify data's true specific force comes from.
#[derive(Debug, Clone)]
pub enum VerifyData {
    /// A sample CSV from the simulator and its truth file.
    Truth { samples: PathBuf, truth: PathBuf },
    /// A table CSV: every row carries its reference.
    Table(PathBuf),
}

/// What a report is made from.
#[derive(Debug, Clone)]
pub struct Inputs {
    pub calibration: PathBuf,
    /// The session the calibration was estimated from (sample CSV).
    pub recording: Option<PathBuf>,
    /// The session's references; without, every rest is of unknown orientation.
    pub references: Option<PathBuf>,
    pub verify: Option<VerifyData>,
    /// A network to put beside the calibration on the verify data (its Table 1 row).
    pub network: Option<PathBuf>,
}

/// The estimate after one equation.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub theta: Vec<f64>,
    pub std: Vec<f64>,
}

/// A stretch of the recording as the detector saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Span {
    pub t0: f64,
    pub t1: f64,
    pub motion: bool,
}

/// A rest and how far the calibrated magnitude of its mean is from gravity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestResidual {
    pub t0: f64,
    pub t1: f64,
    /// `|model(Ē)| − g`, m/s^2.
    pub residual: f64,
    /// The face up, as the calibrated mean says: `+z`, `-x`, ...
    pub face: &'static str,
}

/// The session, replayed.
#[derive(Debug, Clone)]
pub struct Session {
    pub recording: PathBuf,
    /// The prior first, then the estimate after each equation.
    pub history: Vec<Step>,
    pub row_kinds: Vec<RowKind>,
    /// Position residual `d·u − (T·P + S·P2)` of every slide used, m.
    pub slides: Vec<Vector3<f64>>,
    /// The noise standard deviation of each slide's three position rows, m.
    pub slide_sigma: Vec<Vector3<f64>>,
    /// What each slide was, from its reference: `x +0.250 m`; empty without references.
    pub slide_labels: Vec<String>,
    /// Whether the session's references were given (without, rests only).
    pub with_references: bool,
    pub rests: Vec<RestResidual>,
    pub spans: Vec<Span>,
    /// The raw stream, thinned for drawing.
    pub samples: Vec<Reading>,
    /// Largest difference between the replayed estimate and the file's, over θ.
    pub disagreement: f64,
    /// For a thermal calibration: every rest's drift and the model's, against temperature.
    pub thermal: Option<ThermalDrift>,
}

/// Raw and corrected error on data with a known specific force.
#[derive(Debug, Clone)]
pub struct Verify {
    pub source: PathBuf,
    /// Thinned for drawing: time, raw error, corrected error (m/s^2 per axis).
    pub t: Vec<f64>,
    pub raw_error: Vec<[f64; 3]>,
    pub corrected_error: Vec<[f64; 3]>,
    /// Over every sample.
    pub raw: Metrics,
    pub corrected: Metrics,
    /// The network of `--network` on the same data: its file and metrics.
    pub network: Option<(PathBuf, String, Metrics)>,
}

/// Everything a report shows.
#[derive(Debug, Clone)]
pub struct Report {
    pub calibration_path: PathBuf,
    pub calibration: CalibrationFile,
    /// The parameters the file holds: its model kind and its thermal terms, if any.
    pub layout: Layout,
    pub session: Option<Session>,
    pub verify: Option<Verify>,
    /// The sensor's true calibration, when the verify data come with a truth file.
    pub truth: Option<Model>,
    /// When the report was made, RFC 3339 UTC.
    pub generated: String,
    /// Whether the recording's SHA-256 is the one the calibration file names (`None`: the
    /// file names none, or no recording was given).
    pub session_hash_matches: Option<bool>,
}

pub fn gather(inputs: &Inputs) -> anyhow::Result<Report> {
    let path = &inputs.calibration;
    let calibration = CalibrationFile::load(path)?;
    let kind = match calibration.extra.get("model") {
        None => ModelKind::default(),
        Some(value) => value
            .as_str()
            .ok_or_else(|| "is not a string".to_string())
            .and_then(str::parse)
            .map_err(|e| anyhow!("{}: `model`: {e}", path.display()))?,
    };
    let thermal = calibration
        .thermal
        .as_ref()
        .map_or(Thermal::None, |t| t.model);
    let layout = Layout::new(kind, thermal);
    let session = match &inputs.recording {
        Some(recording) => Some(replay(
            recording,
            inputs.references.as_deref(),
            layout,
            &calibration,
        )?),
        None => None,
    };
    let mut verify = match &inputs.verify {
        Some(data) => Some(verify(data, &calibration.model())?),
        None => None,
    };
    if let (Some(net_path), Some(v)) = (&inputs.network, &mut verify) {
        let network = crate::nn::file::load(net_path)?;
        let readings = known_readings(inputs.verify.as_ref().unwrap())?;
        let corrected: Vec<[f64; 3]> = readings
            .readings
            .iter()
            .map(|e| network.correct((*e).into()))
            .collect();
        let mode = match network.mode() {
            crate::nn::network::Mode::Paper => "paper",
            _ => "residual",
        };
        v.network = Some((
            net_path.clone(),
            mode.to_string(),
            Metrics::of(&corrected, &readings.reference),
        ));
    }
    let truth = match &inputs.verify {
        Some(VerifyData::Truth { truth, .. }) => Some(Truth::load(truth)?.model),
        _ => None,
    };
    let session_hash_matches = match (&calibration.session, &inputs.recording) {
        (Some(info), Some(recording)) => Some(
            crate::io::calibration_file::SessionInfo::of(recording)
                .map_err(|e| anyhow!("{}: cannot read: {e}", recording.display()))?
                .sha256
                == info.sha256,
        ),
        _ => None,
    };
    Ok(Report {
        calibration_path: path.clone(),
        calibration,
        layout,
        session,
        verify,
        truth,
        generated: crate::io::calibration_file::rfc3339(std::time::SystemTime::now()),
        session_hash_matches,
    })
}

/// Runs the session through the offline calibrator, then its equations one by one through a
/// fresh estimator, keeping the estimate after each. A thermal file's session is replayed
/// with its thermal terms about its `T_ref`, as `calflow calibrate --thermal` fitted them.
fn replay(
    recording: &Path,
    references: Option<&Path>,
    layout: Layout,
    file: &CalibrationFile,
) -> anyhow::Result<Session> {
    let readings = read_readings(recording, Units::default())?;
    if let Some(thermal) = &file.thermal {
        if let Some(index) = readings.iter().position(|r| !r.temp.is_finite()) {
            return Err(anyhow!(
                "{}: the calibration has thermal terms ({}), and sample {} (t = {} s) has no \
                 temperature (a `temp` column): give the session it was estimated from",
                recording.display(),
                thermal.model,
                index + 1,
                readings[index].t
            ));
        }
    }
    let refs = match references {
        Some(path) => references::load(path)?,
        None => Vec::new(),
    };
    let config = OfflineConfig {
        calibrator: CalibratorConfig {
            model: layout.kind,
            gravity: file.g,
            references: references.is_some(),
            thermal: layout.thermal,
            t_ref: file.thermal.as_ref().map(|t| t.t_ref),
            ..faces_of(file)
        },
        ..OfflineConfig::default()
    };
    let calibrator = calibrate_recording(&readings, &refs, &config)
        .map_err(|e| anyhow!("{}: {e}", recording.display()))?;
    let c = calibrator.config();
    let mut rls = Rls::new(layout, &c.prior, c.forgetting);
    let step = |rls: &Rls| Step {
        theta: rls.theta(),
        std: rls.std(),
    };
    let mut history = vec![step(&rls)];
    let rows: Vec<&Row> = calibrator.rows().collect();
    for row in &rows {
        rls.update(row)
            .with_context(|| format!("{}: replaying the equations", recording.display()))?;
        history.push(step(&rls));
    }
    let model = rls.model(calibrator.t_ref());
    let theta = layout.theta(&model);
    let disagreement = theta
        .iter()
        .zip(layout.theta(&file.model()))
        .fold(0.0_f64, |m, (a, b)| m.max((a - b).abs()));
    let slides = slide_residuals(&rows, &theta);
    let slide_sigma: Vec<Vector3<f64>> = rows
        .iter()
        .filter(|r| r.kind == RowKind::Slide)
        .map(|r| r.sigma)
        .collect::<Vec<_>>()
        .chunks_exact(3)
        .map(Vector3::from_column_slice)
        .collect();
    let slide_labels = slide_labels(&refs, &file.equations, slides.len());
    let rests = calibrator
        .rests()
        .iter()
        .map(|r| {
            let a = model.apply_at(&r.mean, r.temp);
            RestResidual {
                t0: r.t0,
                t1: r.t1,
                residual: a.norm() - c.gravity,
                face: face_up(&a),
            }
        })
        .collect();
    let thermal = file
        .thermal
        .as_ref()
        .map(|info| thermal_drift(&calibrator, &file.model(), info.range));
    Ok(Session {
        recording: recording.to_path_buf(),
        history,
        row_kinds: rows.iter().map(|r| r.kind).collect(),
        slides,
        slide_sigma,
        slide_labels,
        with_references: references.is_some(),
        rests,
        spans: spans(&readings, &config),
        samples: thin(&readings),
        disagreement,
        thermal,
    })
}

/// How a rest lies for one axis: level (the axis horizontal), or pointing up or down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lie {
    Level,
    Up,
    Down,
}

impl Lie {
    pub const ALL: [Lie; 3] = [Lie::Level, Lie::Up, Lie::Down];

    /// How axis `i` lies on the face `up` (a unit axis).
    pub fn of(up: &Vector3<f64>, i: usize) -> Lie {
        match up[i] {
            v if v > 0.5 => Lie::Up,
            v if v < -0.5 => Lie::Down,
            _ => Lie::Level,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Lie::Level => "level",
            Lie::Up => "up",
            Lie::Down => "down",
        }
    }
}

/// A rest of known temperature and what the calibration at `T_ref` misses there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftPoint {
    /// The rest's mean temperature, °C.
    pub temp: f64,
    /// Its face up: a unit sensor axis.
    pub up: Vector3<f64>,
    /// `g·up − M_ref(Ē)`, m/s²: what the thermal terms must supply at `temp`, the bias's
    /// drift on a level axis, the bias's and `±g` times the scale's on a vertical one.
    pub miss: Vector3<f64>,
}

/// The thermal terms' own account of the same, against temperature.
#[derive(Debug, Clone, PartialEq)]
pub struct ThermalDrift {
    /// °C.
    pub t_ref: f64,
    /// The rest temperatures the estimate saw (the file's `thermal.range`), °C.
    pub range: Option<[f64; 2]>,
    pub points: Vec<DriftPoint>,
    /// Temperatures, °C, for the fitted curves.
    pub temps: Vec<f64>,
    /// At each of `temps`, per axis and per [`Lie`] (in `Lie::ALL` order): the model's
    /// `g·up − M_ref(E)` for the reading `E` its thermal form gives at rest there, m/s².
    pub fit: Vec<[[f64; 3]; 3]>,
}

/// Points to draw a fitted curve with.
const DRIFT_CURVE_POINTS: usize = 121;

/// The rests of a thermal session with a temperature and a face (declared, else the axis
/// their mean points along, within the face angle), and `model`'s prediction of their miss.
fn thermal_drift(
    calibrator: &crate::calib::calibrator::Calibrator,
    model: &Model,
    range: Option<[f64; 2]>,
) -> ThermalDrift {
    let c = calibrator.config();
    let t_ref = model.thermal.map_or(calibrator.t_ref(), |d| d.t_ref);
    let at_ref = model.at(t_ref);
    let points: Vec<DriftPoint> = calibrator
        .rests()
        .iter()
        .zip(calibrator.faces())
        .filter(|(rest, face)| {
            let on_a_face = face.source != FaceSource::Undeclared
                || face.angle.is_some_and(|a| a <= c.face_angle);
            rest.temp.is_finite() && on_a_face && face.up.norm() > 0.5
        })
        .map(|(rest, face)| DriftPoint {
            temp: rest.temp,
            up: face.up,
            miss: c.gravity * face.up - at_ref.apply(&rest.mean),
        })
        .collect();
    let ends = points
        .iter()
        .map(|p| p.temp)
        .chain(range.into_iter().flatten())
        .chain([t_ref]);
    let (low, high) = ends.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), t| {
        (l.min(t), h.max(t))
    });
    let temps: Vec<f64> = (0..DRIFT_CURVE_POINTS)
        .map(|k| low + (high - low) * k as f64 / (DRIFT_CURVE_POINTS - 1) as f64)
        .collect();
    let fit = temps
        .iter()
        .map(|&temp| predicted_miss(model, &at_ref, c.gravity, temp))
        .collect();
    ThermalDrift {
        t_ref,
        range,
        points,
        temps,
        fit,
    }
}

/// Per axis and [`Lie`]: `g·up − M_ref(E)`, with `E` the reading `model` at `temp` maps onto
/// `g·up`; a level axis's is the mean over the four faces that leave it level.
fn predicted_miss(model: &Model, at_ref: &Model, g: f64, temp: f64) -> [[f64; 3]; 3] {
    let at = model.at(temp);
    let miss = |up: Vector3<f64>| g * up - at_ref.apply(&reading_for(&at, &(g * up)));
    let faces: Vec<(Vector3<f64>, Vector3<f64>)> = (0..6)
        .map(|f| {
            let sign = if f < 3 { 1.0 } else { -1.0 };
            let up = sign * Vector3::ith(f % 3, 1.0);
            (up, miss(up))
        })
        .collect();
    [0, 1, 2].map(|i| {
        Lie::ALL.map(|lie| {
            let of_lie: Vec<f64> = faces
                .iter()
                .filter(|(up, _)| Lie::of(up, i) == lie)
                .map(|(_, m)| m[i])
                .collect();
            of_lie.iter().sum::<f64>() / of_lie.len() as f64
        })
    })
}

/// The reading `E` with `model.apply(E) = a`: Newton's method from the linear solution (`S`
/// is small, so a few steps reach rounding); NaN when `T` is singular.
fn reading_for(model: &Model, a: &Vector3<f64>) -> Vector3<f64> {
    let Some(t_inverse) = model.t.try_inverse() else {
        return Vector3::repeat(f64::NAN);
    };
    let mut e = t_inverse * (a - model.b);
    for _ in 0..8 {
        let jacobian = model.t + model.s * nalgebra::Matrix3::from_diagonal(&(2.0 * e));
        match jacobian.try_inverse() {
            Some(inverse) => e -= inverse * (model.apply(&e) - a),
            None => break,
        }
    }
    e
}

/// The defaults, with the faces the file was made with (`faces`; absent: marked).
fn faces_of(file: &CalibrationFile) -> CalibratorConfig {
    let defaults = CalibratorConfig::default();
    let faces = &file.extra.get("faces");
    CalibratorConfig {
        faces: faces
            .and_then(|f| f["mode"].as_str())
            .and_then(|m| m.parse().ok())
            .unwrap_or(defaults.faces),
        face_angle: faces
            .and_then(|f| f["max_angle"].as_f64())
            .unwrap_or(defaults.face_angle),
        ..defaults
    }
}

/// The face pointing up at a rest: the axis along which the specific force mostly lies.
fn face_up(a: &Vector3<f64>) -> &'static str {
    const FACES: [[&str; 2]; 3] = [["+x", "-x"], ["+y", "-y"], ["+z", "-z"]];
    let i = a.iamax();
    FACES[i][usize::from(a[i] < 0.0)]
}

/// `x +0.250 m` for every slide used, from the references in motion order, skipping those
/// the calibration rejected; empty when they do not add up to `count`.
fn slide_labels(
    refs: &[crate::io::references::Reference],
    equations: &serde_json::Value,
    count: usize,
) -> Vec<String> {
    use crate::io::references::Reference;
    let rejected: Vec<u64> = equations["rejected"]
        .as_array()
        .map(|a| a.iter().filter_map(|r| r["motion"].as_u64()).collect())
        .unwrap_or_default();
    let labels: Vec<String> = refs
        .iter()
        .enumerate()
        .filter(|(i, _)| !rejected.contains(&(*i as u64 + 1)))
        .filter_map(|(_, r)| match r {
            Reference::Slide {
                direction,
                distance,
            } => {
                let axis = match direction.iamax() {
                    i if direction[i].abs() > 0.999 => ["x", "y", "z"][i].to_string(),
                    _ => format!("[{:.2},{:.2},{:.2}]", direction.x, direction.y, direction.z),
                };
                let sign = if direction[direction.iamax()] < 0.0 {
                    -1.0
                } else {
                    1.0
                };
                Some(format!("{axis} {:+.3} m", sign * distance))
            }
            _ => None,
        })
        .collect();
    if labels.len() == count {
        labels
    } else {
        Vec::new()
    }
}

/// A slide gives three position rows in a row (x, y, z of `d·u`); their residuals at the
/// final estimate, per slide.
fn slide_residuals(rows: &[&Row], theta: &[f64]) -> Vec<Vector3<f64>> {
    let residuals: Vec<f64> = rows
        .iter()
        .filter(|r| r.kind == RowKind::Slide)
        .map(|r| r.y - r.h.iter().zip(theta).map(|(h, t)| h * t).sum::<f64>())
        .collect();
    residuals
        .chunks_exact(3)
        .map(Vector3::from_column_slice)
        .collect()
}

/// The rests and motions of the recording, as the calibration's detector finds them.
fn spans(readings: &[Reading], config: &OfflineConfig) -> Vec<Span> {
    let mut detector = Detector::new(config.detector);
    let mut segments: Vec<Segment> = readings.iter().filter_map(|r| detector.push(r)).collect();
    segments.extend(detector.finish());
    segments
        .iter()
        .map(|s| match s {
            Segment::Rest(rest) => Span {
                t0: rest.t0,
                t1: rest.t1,
                motion: false,
            },
            Segment::Motion { t0, t1 } => Span {
                t0: *t0,
                t1: *t1,
                motion: true,
            },
        })
        .collect()
}

/// Verify data: times, readings, their temperatures (°C, NaN unknown) and the true specific
/// force.
struct Known {
    times: Vec<f64>,
    readings: Vec<Vector3<f64>>,
    temps: Vec<f64>,
    reference: Vec<[f64; 3]>,
}

/// Times, readings and the true specific force of verify data (a thermal truth's at each
/// sample's temperature).
fn known_readings(data: &VerifyData) -> anyhow::Result<Known> {
    Ok(match data {
        VerifyData::Truth { samples, truth } => {
            let readings = read_readings(samples, Units::default())?;
            let truth = Truth::load(truth)?;
            Known {
                times: readings.iter().map(|r| r.t).collect(),
                readings: readings.iter().map(|r| r.a).collect(),
                temps: readings.iter().map(|r| r.temp).collect(),
                reference: readings
                    .iter()
                    .map(|r| truth.model.apply_at(&r.a, r.temp).into())
                    .collect(),
            }
        }
        VerifyData::Table(path) => {
            let rows = read_table(path)?;
            Known {
                times: rows.iter().map(|r| r.t).collect(),
                readings: rows.iter().map(|r| Vector3::from(r.a())).collect(),
                temps: rows.iter().map(|r| r.temp).collect(),
                reference: rows.iter().map(|r| r.reference()).collect(),
            }
        }
    })
}

fn verify(data: &VerifyData, model: &Model) -> anyhow::Result<Verify> {
    let source: &Path = match data {
        VerifyData::Truth { samples, .. } => samples,
        VerifyData::Table(path) => path,
    };
    let Known {
        times,
        readings,
        temps,
        reference,
    } = known_readings(data)?;
    if let Some(thermal) = model.thermal {
        if let Some(index) = temps.iter().position(|t| !t.is_finite()) {
            return Err(anyhow!(
                "{}: the calibration has thermal terms (T_ref {} °C), and sample {} (t = {} s) \
                 has no temperature (a `temp` column) to correct it at",
                source.display(),
                thermal.t_ref,
                index + 1,
                times[index]
            ));
        }
    }
    let raw: Vec<[f64; 3]> = readings.iter().map(|e| (*e).into()).collect();
    let corrected: Vec<[f64; 3]> = readings
        .iter()
        .zip(&temps)
        .map(|(e, temp)| model.apply_at(e, *temp).into())
        .collect();
    let error = |values: &[[f64; 3]]| -> Vec<[f64; 3]> {
        let all: Vec<[f64; 3]> = values
            .iter()
            .zip(&reference)
            .map(|(v, r)| [0, 1, 2].map(|i| v[i] - r[i]))
            .collect();
        thin(&all)
    };
    Ok(Verify {
        source: source.to_path_buf(),
        t: thin(&times),
        raw_error: error(&raw),
        corrected_error: error(&corrected),
        raw: Metrics::of(&raw, &reference),
        corrected: Metrics::of(&corrected, &reference),
        network: None,
    })
}

/// Every n-th item, so that at most [`MAX_PLOT_POINTS`] remain.
fn thin<T: Clone>(items: &[T]) -> Vec<T> {
    let step = items.len().div_ceil(MAX_PLOT_POINTS).max(1);
    items.iter().step_by(step).cloned().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::model::STANDARD_GRAVITY;
    use crate::io::csv::{write_samples, Layout as CsvLayout};
    use crate::runtime::records::Sample;
    use crate::sim::RailConfig;

    /// The simulator's thermal session (rail at 25 °C, then six-face rounds from 10 to
    /// 50 °C), calibrated with linear thermal terms, and its report's data; the truth too.
    fn thermal_report(dir: &Path) -> (Report, Model) {
        let config = RailConfig {
            seed: 7,
            ..RailConfig::default()
        }
        .thermal();
        let scenario = crate::sim::rail(&config).unwrap();
        let (csv, refs, cal) = (dir.join("s.csv"), dir.join("refs.toml"), dir.join("c.json"));
        let samples: Vec<Sample> = scenario.readings.iter().map(Sample::from).collect();
        write_samples(&csv, &CsvLayout::readings_with_temperature(), &samples).unwrap();
        std::fs::write(&refs, references::to_toml(&scenario.references)).unwrap();
        let offline = OfflineConfig {
            calibrator: CalibratorConfig {
                thermal: Thermal::Linear,
                ..CalibratorConfig::default()
            },
            ..OfflineConfig::default()
        };
        let calibrator =
            calibrate_recording(&scenario.readings, &scenario.references, &offline).unwrap();
        calibrator.calibration_file().save(&cal).unwrap();
        let report = gather(&Inputs {
            calibration: cal,
            recording: Some(csv),
            references: Some(refs),
            verify: None,
            network: None,
        })
        .unwrap();
        (report, scenario.truth.model)
    }

    /// Each rest's miss of the calibration at T_ref is the truth's drift at the rest's
    /// temperature: the bias's alone on a level axis, plus ±g times the scale's on a
    /// vertical one; and the fitted curves pass through the points.
    #[test]
    fn thermal_points_follow_the_true_drift_and_the_fit_through_them() {
        let dir = tempfile::tempdir().unwrap();
        let (report, truth) = thermal_report(dir.path());
        let session = report.session.as_ref().unwrap();
        assert_eq!(report.layout.thermal, Thermal::Linear);
        assert!(session.disagreement < 1e-6, "{}", session.disagreement);
        let thermal = session.thermal.as_ref().unwrap();
        let drift = truth.thermal.unwrap();
        assert_eq!(thermal.t_ref, 25.0);
        assert_eq!(thermal.range, Some([10.0, 50.0]));
        assert!(thermal.points.len() > 100, "{}", thermal.points.len());
        // Half a mg: several times a rest mean's noise, a tenth of the drift at the ends.
        let tolerance = 5e-3;
        let mut largest = 0.0_f64;
        let mut lies = [0; 3];
        for p in &thermal.points {
            let dt = p.temp - drift.t_ref;
            // The fit between the two curve points either side of the rest's temperature.
            let temps = &thermal.temps;
            let k = temps
                .partition_point(|t| *t < p.temp)
                .clamp(1, temps.len() - 1);
            let w = (p.temp - temps[k - 1]) / (temps[k] - temps[k - 1]);
            let fit = |i: usize, lie: Lie| {
                let (a, b) = (
                    thermal.fit[k - 1][i][lie as usize],
                    thermal.fit[k][i][lie as usize],
                );
                a + w * (b - a)
            };
            for i in 0..3 {
                let lie = Lie::of(&p.up, i);
                lies[lie as usize] += 1;
                let bias = drift.bias[i] * dt + drift.bias2[i] * dt * dt;
                let expected = match lie {
                    Lie::Level => bias,
                    _ => bias + p.up[i] * STANDARD_GRAVITY * drift.scale[i] * dt / truth.t[(i, i)],
                };
                largest = largest.max(expected.abs());
                let miss = p.miss[i];
                assert!(
                    (miss - expected).abs() < tolerance,
                    "axis {i} {} at {:.1} °C: {miss} vs the truth's {expected}",
                    lie.name(),
                    p.temp
                );
                let curve = fit(i, lie);
                assert!(
                    (miss - curve).abs() < tolerance,
                    "axis {i} {} at {:.1} °C: {miss} vs the fit's {curve}",
                    lie.name(),
                    p.temp
                );
            }
        }
        assert!(lies.iter().all(|n| *n > 20), "{lies:?}");
        assert!(
            largest > 10.0 * tolerance,
            "the drift is too small to test: {largest}"
        );
    }
}
