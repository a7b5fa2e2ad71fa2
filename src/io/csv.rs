//! Sample and table CSV files (docs/formats.md): `t,ax,ay,az[,temp,...]` and
//! `t,ax,ay,az,ref_ax,ref_ay,ref_az`. Header optional, comma or whitespace separated, extra
//! columns allowed. Every error names the file and the line.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter};
use std::path::{Path, PathBuf};

use crate::calib::model::Reading;

/// A reading of a table run: the sensor's output and the table's reference specific force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableRow {
    pub t: f64,
    pub a: [f64; 3],
    pub reference: [f64; 3],
}

#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error("{path}: cannot open: {source}")]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// How raw numbers in a file become m/s^2.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Units {
    /// Already m/s^2.
    #[default]
    MetresPerSecond2,
    /// Multiples of standard gravity.
    G,
    /// Raw counts: `a = (raw - offset) / scale`, per axis.
    Counts { scale: [f64; 3], offset: [f64; 3] },
}

impl Units {
    pub fn convert(&self, raw: [f64; 3]) -> [f64; 3] {
        match self {
            Units::MetresPerSecond2 => raw,
            Units::G => raw.map(|v| v * crate::calib::model::STANDARD_GRAVITY),
            Units::Counts { scale, offset } => [0, 1, 2].map(|i| (raw[i] - offset[i]) / scale[i]),
        }
    }
}

/// The largest magnitude of a value in a file (raw counts included): its square and sums of
/// squares stay far from overflow, so no statistic of the file becomes infinite or NaN.
pub const MAX_VALUE: f64 = 1e12;

/// Splits a line on commas and/or whitespace.
pub fn fields(line: &str) -> impl Iterator<Item = &str> {
    line.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|f| !f.is_empty())
}

/// One parsed line: time, the three axes, and the reference of a table file.
pub type Row = (f64, [f64; 3], Option<[f64; 3]>);

/// Which column holds which quantity.
#[derive(Debug, Clone, PartialEq)]
pub struct Columns {
    pub t: usize,
    pub a: [usize; 3],
    pub temp: Option<usize>,
    pub reference: Option<[usize; 3]>,
}

impl Default for Columns {
    fn default() -> Self {
        Self {
            t: 0,
            a: [1, 2, 3],
            temp: None,
            reference: None,
        }
    }
}

impl Columns {
    /// Reads a header line; `None` if the line is data (its first field is a number).
    pub fn from_header(line: &str) -> Option<Result<Self, String>> {
        let names: Vec<String> = fields(line)
            .map(|f| f.trim().to_ascii_lowercase())
            .collect();
        if names.is_empty() || names[0].parse::<f64>().is_ok() {
            return None;
        }
        let find = |n: &str| names.iter().position(|x| x == n);
        let need = |n: &str| find(n).ok_or_else(|| format!("header has no column `{n}`"));
        Some((|| {
            let t = need("t")?;
            let a = [need("ax")?, need("ay")?, need("az")?];
            let reference = match (find("ref_ax"), find("ref_ay"), find("ref_az")) {
                (Some(x), Some(y), Some(z)) => Some([x, y, z]),
                _ => None,
            };
            Ok(Columns {
                t,
                a,
                temp: find("temp"),
                reference,
            })
        })())
    }

    fn width(&self) -> usize {
        let mut w = self.t.max(self.a[0]).max(self.a[1]).max(self.a[2]);
        if let Some(r) = self.reference {
            w = w.max(r[0]).max(r[1]).max(r[2]);
        }
        w + 1
    }

    /// Parses one data line.
    pub fn parse(&self, line: &str) -> Result<Row, String> {
        let values: Vec<&str> = fields(line).collect();
        if values.len() < self.width() {
            return Err(format!(
                "expected at least {} fields, found {}",
                self.width(),
                values.len()
            ));
        }
        let num = |i: usize| -> Result<f64, String> {
            let quoted = crate::io::text::quoted(values[i]);
            let v: f64 = values[i]
                .parse()
                .map_err(|_| format!("field {} `{quoted}` is not a number", i + 1))?;
            if !v.is_finite() {
                Err(format!("field {} `{quoted}` is not finite", i + 1))
            } else if v.abs() > MAX_VALUE {
                Err(format!(
                    "field {} `{quoted}` is out of range (beyond ±{MAX_VALUE:e})",
                    i + 1
                ))
            } else {
                Ok(v)
            }
        };
        let t = num(self.t)?;
        let a = [num(self.a[0])?, num(self.a[1])?, num(self.a[2])?];
        let reference = match self.reference {
            Some(r) => Some([num(r[0])?, num(r[1])?, num(r[2])?]),
            None => None,
        };
        Ok((t, a, reference))
    }
}

/// Calls `row` for every data line of a file, with the columns from its header (or the
/// defaults), checking that time never goes backwards.
fn for_each_row(
    path: &Path,
    default_columns: Columns,
    mut row: impl FnMut(usize, f64, [f64; 3], Option<[f64; 3]>) -> Result<(), String>,
) -> Result<(), CsvError> {
    let file = File::open(path).map_err(|source| CsvError::Open {
        path: path.into(),
        source,
    })?;
    let line_error = |line: usize, message: String| CsvError::Line {
        path: path.into(),
        line,
        message,
    };
    let mut columns: Option<Columns> = None;
    let mut last_t = f64::NEG_INFINITY;
    for (index, line) in BufReader::new(file).lines().enumerate() {
        let number = index + 1;
        let line = line.map_err(|e| line_error(number, format!("cannot read: {e}")))?;
        // A byte order mark, as some editors and spreadsheets write, is not part of the header.
        let text = match number {
            1 => line.trim_start_matches('\u{feff}').trim(),
            _ => line.trim(),
        };
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let cols = match &columns {
            Some(c) => c,
            None => match Columns::from_header(text) {
                Some(header) => {
                    columns = Some(header.map_err(|m| line_error(number, m))?);
                    continue;
                }
                None => columns.insert(default_columns.clone()),
            },
        };
        let (t, a, reference) = cols.parse(text).map_err(|m| line_error(number, m))?;
        if t < last_t {
            return Err(line_error(
                number,
                format!("time goes backwards ({t} after {last_t})"),
            ));
        }
        last_t = t;
        row(number, t, a, reference).map_err(|m| line_error(number, m))?;
    }
    Ok(())
}

/// Reads a sample CSV, converting each reading with `units`.
pub fn read_samples(path: &Path, units: Units) -> Result<Vec<Reading>, CsvError> {
    let mut out = Vec::new();
    for_each_sample(path, units, |reading| {
        out.push(reading);
        Ok(())
    })?;
    Ok(out)
}

/// Hands each reading of a sample CSV to `sample` as it is read, converted with `units`,
/// without holding the file in memory; an error `sample` returns is reported at its line.
pub fn for_each_sample(
    path: &Path,
    units: Units,
    mut sample: impl FnMut(Reading) -> Result<(), String>,
) -> Result<(), CsvError> {
    let mut any = false;
    for_each_row(path, Columns::default(), |_, t, a, _| {
        let a = units.convert(a);
        if let Some(v) = a.iter().find(|v| v.is_nan() || v.abs() > MAX_VALUE) {
            return Err(format!(
                "acceleration {v:e} m/s^2 (after units) is out of range (beyond ±{MAX_VALUE:e})"
            ));
        }
        any = true;
        sample(Reading::new(t, a))
    })?;
    if !any {
        return Err(CsvError::File {
            path: path.into(),
            message: "no samples".into(),
        });
    }
    Ok(())
}

/// Reads a table CSV (`t,ax,ay,az,ref_ax,ref_ay,ref_az`).
pub fn read_table(path: &Path) -> Result<Vec<TableRow>, CsvError> {
    let columns = Columns {
        reference: Some([4, 5, 6]),
        ..Columns::default()
    };
    let mut out = Vec::new();
    for_each_row(path, columns, |_, t, a, reference| {
        let reference = reference.ok_or("no reference columns ref_ax, ref_ay, ref_az")?;
        out.push(TableRow { t, a, reference });
        Ok(())
    })?;
    if out.is_empty() {
        return Err(CsvError::File {
            path: path.into(),
            message: "no samples".into(),
        });
    }
    Ok(out)
}

/// Writes `header` and then one line per row; the file appears complete or not at all.
fn write_rows<I: IntoIterator<Item = String>>(
    path: &Path,
    header: &str,
    rows: I,
) -> Result<(), CsvError> {
    crate::io::atomic::write_with(path, |w| {
        writeln!(w, "{header}")?;
        for row in rows {
            writeln!(w, "{row}")?;
        }
        Ok(())
    })
    .map_err(|source| CsvError::Write {
        path: path.into(),
        source,
    })
}

pub fn write_samples(path: &Path, readings: &[Reading]) -> Result<(), CsvError> {
    write_rows(
        path,
        "t,ax,ay,az",
        readings
            .iter()
            .map(|r| format_row(r.t, &[r.a.x, r.a.y, r.a.z])),
    )
}

pub fn write_table(path: &Path, rows: &[TableRow]) -> Result<(), CsvError> {
    write_rows(
        path,
        "t,ax,ay,az,ref_ax,ref_ay,ref_az",
        rows.iter().map(|r| {
            let mut v = r.a.to_vec();
            v.extend_from_slice(&r.reference);
            format_row(r.t, &v)
        }),
    )
}

/// `t,v0,v1,...` with enough digits to round-trip.
pub fn format_row(t: f64, values: &[f64]) -> String {
    let mut s = format!("{t:.6}");
    for v in values {
        let _ = write!(s, ",{v:.9}");
    }
    s
}

/// A buffered writer for streaming CSV output.
pub fn create_writer(path: &Path) -> Result<BufWriter<File>, CsvError> {
    File::create(path)
        .map(BufWriter::new)
        .map_err(|source| CsvError::Write {
            path: path.into(),
            source,
        })
}
