//! Calibration JSON (docs/formats.md): `{"schema": 2, "T": [[..],[..],[..]], "S": [[..],[..],
//! [..]], "b": [..], "g": 9.80665, "units": {..}, "sensor": "..", "created": "..",
//! "calflow_version": "..", "session": {"file": .., "sha256": ..}, "std": {...},
//! "covariance": {...}, "equations": {...}, ...}` meaning `a = T·E + S·(E∘E) + b`, row-major.
//! A file without `schema` is version 1 (T, S, b, g, std, equations and the extras only).
//! A thermal calibration (`"thermal": {..}`, docs/thermal.md) is version 3, so that a calflow
//! that cannot apply its terms refuses it instead of ignoring them; one without is still
//! version 2. Written atomically, so a reader never sees half a file.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::calib::model::{Drift, Model, STANDARD_GRAVITY};
use crate::calib::params::Thermal;

/// The layout this calflow writes for a calibration without thermal terms.
pub const SCHEMA: u32 = 2;

/// The layout of a calibration with thermal terms: the newest this calflow reads (it reads
/// every earlier one too).
pub const THERMAL_SCHEMA: u32 = 3;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    /// The layout's version; absent (version 1) in files written before it existed.
    #[serde(default = "schema_1")]
    pub schema: u32,
    #[serde(rename = "T")]
    pub t: [[f64; 3]; 3],
    #[serde(rename = "S")]
    pub s: [[f64; 3]; 3],
    pub b: [f64; 3],
    #[serde(default = "standard_gravity")]
    pub g: f64,
    /// The units of the reading `E` and of the output `a`, and of the parameters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub units: Option<UnitsInfo>,
    /// The sensor's id, as the user gave it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor: Option<String>,
    /// When the estimate was written: RFC 3339, UTC.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created: Option<String>,
    /// The calflow that wrote it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calflow_version: Option<String>,
    /// The recording it was estimated from (offline calibrations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<SessionInfo>,
    /// Per-parameter standard deviations, in the layout of `T`, `S`, `b`.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub std: serde_json::Value,
    /// The estimate's covariance over θ.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub covariance: Option<Covariance>,
    /// What the estimate rests on: counts of equations by kind, rejected ones, ...
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub equations: serde_json::Value,
    /// How `T` and `b` move with temperature (schema 3); absent: they do not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thermal: Option<ThermalInfo>,
    /// Anything else the writer adds (observability, model kind, ...), kept on rewrite.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Units of a calibration: `E` in, `a` out, and the parameters'.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnitsInfo {
    pub input: String,
    pub output: String,
    #[serde(rename = "T", default = "unit_t")]
    pub t: String,
    #[serde(rename = "S", default = "unit_s")]
    pub s: String,
    #[serde(default = "unit_mps2")]
    pub b: String,
    #[serde(default = "unit_mps2")]
    pub g: String,
    /// How the file's numbers became `E` when they were not m/s^2 (`calflow calibrate
    /// --units g|counts`): `{"from": "g"}` or `{"from": "counts", "scale": .., "offset": ..}`.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub input_conversion: serde_json::Value,
}

fn unit_t() -> String {
    "1".into()
}
fn unit_s() -> String {
    "1/(m/s^2)".into()
}
fn unit_mps2() -> String {
    "m/s^2".into()
}

impl Default for UnitsInfo {
    fn default() -> Self {
        Self {
            input: unit_mps2(),
            output: unit_mps2(),
            t: unit_t(),
            s: unit_s(),
            b: unit_mps2(),
            g: unit_mps2(),
            input_conversion: serde_json::Value::Null,
        }
    }
}

/// The thermal terms: `T_ii(ΔT) = T_ii + scale_i·ΔT`, `b_i(ΔT) = b_i + bias_i·ΔT +
/// bias2_i·ΔT²`, `ΔT = temp − t_ref`, and the temperatures the data covered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThermalInfo {
    /// `linear` or `quadratic` (the bias's degree in ΔT).
    pub model: Thermal,
    /// °C.
    pub t_ref: f64,
    /// 1/°C.
    pub scale: [f64; 3],
    /// m/s^2/°C.
    pub bias: [f64; 3],
    /// m/s^2/°C² (zero for `linear`).
    pub bias2: [f64; 3],
    /// The lowest and highest rest temperature the estimate saw, °C; samples outside it are
    /// flagged when corrected.
    #[serde(default)]
    pub range: Option<[f64; 2]>,
}

impl ThermalInfo {
    fn of(drift: &Drift) -> Self {
        let array = |v: &Vector3<f64>| [v.x, v.y, v.z];
        Self {
            model: Thermal::of(drift),
            t_ref: drift.t_ref,
            scale: array(&drift.scale),
            bias: array(&drift.bias),
            bias2: array(&drift.bias2),
            range: None,
        }
    }

    fn drift(&self) -> Drift {
        Drift {
            t_ref: self.t_ref,
            scale: Vector3::from(self.scale),
            bias: Vector3::from(self.bias),
            bias2: Vector3::from(self.bias2),
        }
    }

    /// Whether `temp` lies outside the range the estimate saw (never, without a range).
    pub fn outside(&self, temp: f64) -> bool {
        self.range
            .is_some_and(|[low, high]| !(low..=high).contains(&temp))
    }
}

/// The session file a calibration was estimated from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionInfo {
    /// The file's name as given on the command line.
    pub file: String,
    /// SHA-256 of its bytes, lower-case hex.
    pub sha256: String,
}

impl SessionInfo {
    /// Names and hashes `path`.
    pub fn of(path: &Path) -> std::io::Result<Self> {
        use sha2::{Digest, Sha256};
        use std::io::Read;
        let mut file = std::fs::File::open(path)?;
        let mut hasher = Sha256::new();
        let mut buffer = vec![0u8; 1 << 16];
        loop {
            let n = file.read(&mut buffer)?;
            if n == 0 {
                break;
            }
            hasher.update(&buffer[..n]);
        }
        let digest = hasher.finalize();
        let sha256 = digest.iter().map(|b| format!("{b:02x}")).collect();
        Ok(Self {
            file: path.display().to_string(),
            sha256,
        })
    }
}

/// The covariance of θ: `parameters` names its order (`ModelKind::names`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Covariance {
    pub parameters: Vec<String>,
    pub matrix: Vec<Vec<f64>>,
}

fn schema_1() -> u32 {
    1
}

/// `time` as RFC 3339 in UTC, to the second: `2026-12-16T03:58:12Z`.
pub fn rfc3339(time: std::time::SystemTime) -> String {
    let secs = time
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Days since 1970-01-01 to a civil date (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

fn standard_gravity() -> f64 {
    STANDARD_GRAVITY
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}:{column}: {message}")]
    Parse {
        path: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{path}: calibration schema {found} is newer than this calflow reads (1 to {THERMAL_SCHEMA})")]
    Schema { path: String, found: u32 },
    #[error("{path}: `{key}` is not finite")]
    NotFinite { path: String, key: &'static str },
    #[error("{path}: `thermal` needs schema {THERMAL_SCHEMA}, the file says {found}")]
    ThermalSchema { path: String, found: u32 },
    #[error("{path}: `thermal.model` must be linear or quadratic, not none")]
    ThermalNone { path: String },
    #[error("{path}: `g` must be a positive number of m/s^2, not {g}")]
    Gravity { path: String, g: f64 },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)]])
}

fn matrix(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| rows[r][c])
}

impl CalibrationFile {
    pub fn from_model(model: &Model, g: f64) -> Self {
        Self {
            schema: match model.thermal {
                Some(_) => THERMAL_SCHEMA,
                None => SCHEMA,
            },
            t: rows(&model.t),
            s: rows(&model.s),
            b: [model.b.x, model.b.y, model.b.z],
            g,
            units: Some(UnitsInfo::default()),
            sensor: None,
            created: None,
            calflow_version: Some(env!("CARGO_PKG_VERSION").to_string()),
            session: None,
            std: serde_json::Value::Null,
            covariance: None,
            equations: serde_json::Value::Null,
            thermal: model.thermal.as_ref().map(ThermalInfo::of),
            extra: Default::default(),
        }
    }

    pub fn model(&self) -> Model {
        Model {
            t: matrix(&self.t),
            s: matrix(&self.s),
            b: Vector3::from(self.b),
            thermal: self.thermal.as_ref().map(ThermalInfo::drift),
        }
    }

    /// Parses a calibration from JSON text; `origin` names the file in errors.
    pub fn parse(origin: &Path, text: &str) -> Result<Self, CalibrationFileError> {
        let path = origin.display().to_string();
        let file: Self = serde_json::from_str(text).map_err(|e| CalibrationFileError::Parse {
            path: path.clone(),
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        })?;
        if file.schema > THERMAL_SCHEMA {
            return Err(CalibrationFileError::Schema {
                path,
                found: file.schema,
            });
        }
        let finite = |values: &[f64]| values.iter().all(|v| v.is_finite());
        if !finite(file.t.as_flattened()) {
            return Err(CalibrationFileError::NotFinite { path, key: "T" });
        }
        if !finite(file.s.as_flattened()) {
            return Err(CalibrationFileError::NotFinite { path, key: "S" });
        }
        if !finite(&file.b) {
            return Err(CalibrationFileError::NotFinite { path, key: "b" });
        }
        if !file.g.is_finite() {
            return Err(CalibrationFileError::NotFinite { path, key: "g" });
        }
        if file.g <= 0.0 {
            return Err(CalibrationFileError::Gravity { path, g: file.g });
        }
        if let Some(thermal) = &file.thermal {
            if file.schema < THERMAL_SCHEMA {
                let found = file.schema;
                return Err(CalibrationFileError::ThermalSchema { path, found });
            }
            if thermal.model.is_none() {
                return Err(CalibrationFileError::ThermalNone { path });
            }
            let checks: [(&'static str, &[f64]); 5] = [
                ("thermal.t_ref", &[thermal.t_ref]),
                ("thermal.scale", &thermal.scale),
                ("thermal.bias", &thermal.bias),
                ("thermal.bias2", &thermal.bias2),
                (
                    "thermal.range",
                    thermal.range.as_ref().map_or(&[], |r| &r[..]),
                ),
            ];
            for (key, values) in checks {
                if !finite(values) {
                    return Err(CalibrationFileError::NotFinite { path, key });
                }
            }
        }
        Ok(file)
    }

    pub fn load(path: &Path) -> Result<Self, CalibrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(path, &text)
    }

    /// Writes the file atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        let mut text = serde_json::to_string_pretty(self).expect("calibration serialises");
        text.push('\n');
        crate::io::atomic::write(path, text.as_bytes()).map_err(|source| {
            CalibrationFileError::Write {
                path: path.display().to_string(),
                source,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let mut model = Model::identity();
        model.t[(0, 1)] = 0.01;
        model.s[(2, 2)] = 1e-4;
        model.b = Vector3::new(0.1, -0.2, 0.3);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cal.json");
        CalibrationFile::from_model(&model, 9.81)
            .save(&path)
            .unwrap();
        let back = CalibrationFile::load(&path).unwrap();
        assert_eq!(back.model(), model);
        assert_eq!(back.g, 9.81);

        let err = CalibrationFile::parse(Path::new("c.json"), "{\"T\": [[1,0,0]],\n \"S\": 3}")
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("c.json:1:"), "{err}");
    }

    #[test]
    fn version_1_files_are_read_and_newer_ones_refused() {
        let v1 = "{\"T\": [[1,0,0],[0,1,0],[0,0,1]], \"S\": [[0,0,0],[0,0,0],[0,0,0]], \
                  \"b\": [0.1, 0.2, 0.3], \"model\": \"linear\"}";
        let file = CalibrationFile::parse(Path::new("old.json"), v1).unwrap();
        assert_eq!(file.schema, 1);
        assert_eq!(file.g, STANDARD_GRAVITY);
        assert_eq!(file.units, None);
        assert_eq!(file.extra["model"], "linear");
        let v4 = v1.replacen('{', "{\"schema\": 4, ", 1);
        let err = CalibrationFile::parse(Path::new("new.json"), &v4)
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "new.json: calibration schema 4 is newer than this calflow reads (1 to 3)"
        );
        // A version-2 file keeps every field through a round trip.
        let mut file = CalibrationFile::from_model(&Model::identity(), 9.8);
        file.sensor = Some("imu-7".into());
        file.created = Some(rfc3339(std::time::SystemTime::now()));
        file.covariance = Some(Covariance {
            parameters: vec!["T_xx".into()],
            matrix: vec![vec![1e-6]],
        });
        let text = serde_json::to_string(&file).unwrap();
        assert!(text.contains("\"schema\":2"), "{text}");
        assert_eq!(CalibrationFile::parse(Path::new("x"), &text).unwrap(), file);
    }

    #[test]
    fn thermal_terms_round_trip_as_schema_3() {
        let mut model = Model::identity();
        model.b = Vector3::new(0.1, -0.2, 0.3);
        model.thermal = Some(Drift {
            t_ref: 24.5,
            scale: Vector3::new(1e-4, -2e-4, 5e-5),
            bias: Vector3::new(3e-3, 0.0, -4e-3),
            bias2: Vector3::zeros(),
        });
        let mut file = CalibrationFile::from_model(&model, 9.81);
        assert_eq!(file.schema, THERMAL_SCHEMA);
        file.thermal.as_mut().unwrap().range = Some([10.0, 50.0]);
        let text = serde_json::to_string(&file).unwrap();
        let back = CalibrationFile::parse(Path::new("x"), &text).unwrap();
        assert_eq!(back, file);
        assert_eq!(back.model(), model);
        let thermal = back.thermal.as_ref().unwrap();
        assert_eq!(thermal.model, Thermal::Linear);
        assert!(thermal.outside(9.9) && thermal.outside(50.1) && !thermal.outside(30.0));
        // Without thermal terms a file stays version 2.
        assert_eq!(
            CalibrationFile::from_model(&Model::identity(), 9.8).schema,
            SCHEMA
        );
        // Thermal terms in an older layout, or of model none, are refused in one line.
        let old = text.replacen("\"schema\":3", "\"schema\":2", 1);
        let err = CalibrationFile::parse(Path::new("t.json"), &old).unwrap_err();
        assert_eq!(
            err.to_string(),
            "t.json: `thermal` needs schema 3, the file says 2"
        );
        let none = text.replacen("\"model\":\"linear\"", "\"model\":\"none\"", 1);
        let err = CalibrationFile::parse(Path::new("t.json"), &none).unwrap_err();
        assert!(err.to_string().contains("not none"), "{err}");
    }

    #[test]
    fn rfc3339_in_utc() {
        use std::time::{Duration, UNIX_EPOCH};
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        let t = UNIX_EPOCH + Duration::from_secs(951_782_400 + 3_723); // 2000-02-29 01:02:03
        assert_eq!(rfc3339(t), "2000-02-29T01:02:03Z");
        let t = UNIX_EPOCH + Duration::from_secs(1_797_393_599); // 2026-12-16 ...
        assert_eq!(&rfc3339(t)[..10], "2026-12-16");
    }

    #[test]
    fn session_sha256() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.csv");
        std::fs::write(&path, "abc").unwrap();
        let info = SessionInfo::of(&path).unwrap();
        assert_eq!(
            info.sha256,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
