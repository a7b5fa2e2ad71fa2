//! The sample CSV (docs/formats.md): `t,ax,ay,az` first, then named optional columns, the
//! fields of [`Sample`] (`temp`, `seq`, `flags`, `segment`, `ref_ax`, `ref_ay`, `ref_az`), then
//! any others, kept as text. The one reader and the one writer of every command and stage.
//! Header optional, comma or whitespace separated, columns in any order after a header. Every
//! error names the file and the line.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter};
use std::path::{Path, PathBuf};

use crate::calib::model::Reading;
use crate::runtime::records::{Record, Sample};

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

/// The columns of a sample file: some of [`Sample`]'s fields, in the order of its `fields`
/// (`t,ax,ay,az` always, first), then columns calflow does not know, in the file's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Indices into [`sample_columns`], ascending.
    known: Vec<usize>,
    extra: Vec<String>,
}

/// The names of [`Sample`]'s fields, which are the sample columns calflow knows.
pub fn sample_columns() -> Vec<&'static str> {
    Sample::default().fields().iter().map(|f| f.name).collect()
}

impl Layout {
    fn of(names: &[&str]) -> Self {
        let all = sample_columns();
        Self {
            known: (0..all.len())
                .filter(|&i| names.contains(&all[i]))
                .collect(),
            extra: Vec::new(),
        }
    }

    /// `t,ax,ay,az`: readings and nothing else (`calflow sim`'s rail run).
    pub fn readings() -> Self {
        Self::of(&["t", "ax", "ay", "az"])
    }

    /// `t,ax,ay,az,temp`: readings and the temperature of each (`calflow sim thermal`).
    pub fn readings_with_temperature() -> Self {
        Self::of(&["t", "ax", "ay", "az", "temp"])
    }

    /// `t,ax,ay,az,ref_ax,ref_ay,ref_az`: a table run with its reference.
    pub fn table() -> Self {
        Self::of(&["t", "ax", "ay", "az", "ref_ax", "ref_ay", "ref_az"])
    }

    /// Every field of the record: a recorded or tapped stream.
    pub fn stream() -> Self {
        Self::of(&sample_columns())
    }

    pub fn has(&self, name: &str) -> bool {
        let all = sample_columns();
        self.known.iter().any(|&i| all[i] == name)
    }

    pub fn header(&self) -> String {
        let all = sample_columns();
        let known = self.known.iter().map(|&i| all[i]);
        let names: Vec<&str> = known.chain(self.extra.iter().map(String::as_str)).collect();
        names.join(",")
    }

    /// Appends one line: `sample`'s values in these columns, then `extra`'s.
    pub fn push_row(&self, line: &mut String, sample: &Sample, extra: &[String]) {
        let fields = sample.fields();
        for (n, &i) in self.known.iter().enumerate() {
            if n > 0 {
                line.push(',');
            }
            crate::io::fields::push_csv(line, &fields[i].value);
        }
        for value in extra {
            line.push(',');
            line.push_str(value);
        }
        line.push('\n');
    }
}

/// A sample file in memory: its layout, its samples (fields it has no column for keep their
/// defaults) and the text of its other columns, row by row (empty when it has none).
#[derive(Debug, Clone, PartialEq)]
pub struct SampleFile {
    pub layout: Layout,
    pub samples: Vec<Sample>,
    pub extra: Vec<Vec<String>>,
}

impl SampleFile {
    pub fn new(layout: Layout, samples: Vec<Sample>) -> Self {
        Self {
            layout,
            samples,
            extra: Vec::new(),
        }
    }

    pub fn readings(&self) -> Vec<Reading> {
        self.samples.iter().map(Sample::reading).collect()
    }
}

/// Where each field of a line goes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    Known(&'static str),
    Extra,
}

/// A line's fields to targets: from the header, or the layout's columns for a file without one
/// (fields past them ignored).
#[derive(Debug, Clone, PartialEq)]
struct Columns {
    targets: Vec<Target>,
    layout: Layout,
}

impl Columns {
    fn headerless(layout: &Layout) -> Self {
        let all = sample_columns();
        Self {
            targets: layout
                .known
                .iter()
                .map(|&i| Target::Known(all[i]))
                .collect(),
            layout: Layout {
                known: layout.known.clone(),
                extra: Vec::new(),
            },
        }
    }

    /// Reads a header line; `None` if the line is data (its first field is a number).
    fn from_header(line: &str) -> Option<Result<Self, String>> {
        let names: Vec<&str> = fields(line).collect();
        if names.is_empty() || names[0].parse::<f64>().is_ok() {
            return None;
        }
        let all = sample_columns();
        let mut targets = Vec::new();
        let mut extra = Vec::new();
        for name in &names {
            let lower = name.to_ascii_lowercase();
            let target = match all.iter().find(|known| **known == lower) {
                Some(known) => Target::Known(known),
                None => {
                    extra.push(name.to_string());
                    Target::Extra
                }
            };
            if target != Target::Extra && targets.contains(&target) {
                return Some(Err(format!("column `{lower}` appears twice")));
            }
            targets.push(target);
        }
        let layout = Layout {
            extra,
            ..Layout::of(&names_of(&targets))
        };
        for need in ["t", "ax", "ay", "az"] {
            if !layout.has(need) {
                return Some(Err(format!("header has no column `{need}`")));
            }
        }
        Some(Ok(Self { targets, layout }))
    }

    /// Parses one data line into a sample and the text of its other columns.
    fn parse(&self, line: &str) -> Result<(Sample, Vec<String>), String> {
        let values: Vec<&str> = fields(line).collect();
        if values.len() < self.targets.len() {
            return Err(format!(
                "expected at least {} fields, found {}",
                self.targets.len(),
                values.len()
            ));
        }
        let mut sample = Sample::default();
        let mut extra = Vec::new();
        for (i, (target, text)) in self.targets.iter().zip(&values).enumerate() {
            match target {
                Target::Known(name) => set(&mut sample, name, text)
                    .map_err(|m| format!("field {} `{}` {m}", i + 1, super::text::quoted(text)))?,
                Target::Extra => extra.push(text.to_string()),
            }
        }
        Ok((sample, extra))
    }
}

fn names_of(targets: &[Target]) -> Vec<&'static str> {
    let known = targets.iter().filter_map(|t| match t {
        Target::Known(name) => Some(*name),
        Target::Extra => None,
    });
    known.collect()
}

/// Sets the field `name` of `sample` from its text: time and readings must be finite, the
/// temperature and the reference may be `NaN` (unknown), the counters are integers.
fn set(sample: &mut Sample, name: &str, text: &str) -> Result<(), String> {
    let number = |unknown_allowed: bool| -> Result<f64, String> {
        let v: f64 = text.parse().map_err(|_| "is not a number".to_string())?;
        if v.is_nan() && unknown_allowed {
            Ok(v)
        } else if !v.is_finite() {
            Err("is not finite".into())
        } else if v.abs() > MAX_VALUE {
            Err(format!("is out of range (beyond ±{MAX_VALUE:e})"))
        } else {
            Ok(v)
        }
    };
    let integer = || -> Result<u64, String> {
        text.parse()
            .map_err(|_| "is not a whole number".to_string())
    };
    let small = || -> Result<u32, String> {
        integer()?
            .try_into()
            .map_err(|_| "is out of range (beyond 2^32)".to_string())
    };
    match name {
        "t" => sample.t = number(false)?,
        "ax" => sample.ax = number(false)?,
        "ay" => sample.ay = number(false)?,
        "az" => sample.az = number(false)?,
        "temp" => sample.temp = number(true)?,
        "seq" => sample.seq = integer()?,
        "flags" => sample.flags = small()?,
        "segment" => sample.segment = small()?,
        "ref_ax" => sample.ref_ax = number(true)?,
        "ref_ay" => sample.ref_ay = number(true)?,
        "ref_az" => sample.ref_az = number(true)?,
        other => return Err(format!("is in column `{other}`, which calflow cannot read")),
    }
    Ok(())
}

/// Hands every row of a sample file to `row` as it is read, without holding the file in
/// memory: its sample, by the columns of the header (or, without one, those of
/// `headerless`), the reading converted with `units` and time checked never to go backwards,
/// and the text of its other columns. An error `row` returns is reported at its line.
/// Returns the file's layout.
fn for_each_row(
    path: &Path,
    units: Units,
    headerless: &Layout,
    mut row: impl FnMut(&Layout, Sample, Vec<String>) -> Result<(), String>,
) -> Result<Layout, CsvError> {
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
    let mut any = false;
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
                None => columns.insert(Columns::headerless(headerless)),
            },
        };
        let (mut sample, extra) = cols.parse(text).map_err(|m| line_error(number, m))?;
        if sample.t < last_t {
            let t = sample.t;
            return Err(line_error(
                number,
                format!("time goes backwards ({t} after {last_t})"),
            ));
        }
        last_t = sample.t;
        let a = units.convert(sample.a());
        if let Some(v) = a.iter().find(|v| v.is_nan() || v.abs() > MAX_VALUE) {
            return Err(line_error(
                number,
                format!(
                    "acceleration {v:e} m/s^2 (after units) is out of range (beyond ±{MAX_VALUE:e})"
                ),
            ));
        }
        sample.set_a(a);
        row(&cols.layout, sample, extra).map_err(|m| line_error(number, m))?;
        any = true;
    }
    if !any {
        return Err(CsvError::File {
            path: path.into(),
            message: "no samples".into(),
        });
    }
    Ok(columns.map_or_else(Layout::readings, |c| c.layout))
}

/// Reads a sample file into memory as [`for_each_row`] reads it; `check` may refuse a sample.
fn read_with(
    path: &Path,
    units: Units,
    headerless: &Layout,
    mut check: impl FnMut(&Layout, &Sample) -> Result<(), String>,
) -> Result<SampleFile, CsvError> {
    let mut samples = Vec::new();
    let mut extras = Vec::new();
    let layout = for_each_row(path, units, headerless, |layout, sample, extra| {
        check(layout, &sample)?;
        samples.push(sample);
        if !extra.is_empty() {
            extras.push(extra);
        }
        Ok(())
    })?;
    Ok(SampleFile {
        layout,
        samples,
        extra: extras,
    })
}

/// Hands each sample of a sample file to `sample` as it is read, converted with `units`,
/// without holding the file in memory (a day of samples is gigabytes); an error `sample`
/// returns is reported at its line.
pub fn for_each_sample(
    path: &Path,
    units: Units,
    mut sample: impl FnMut(Sample) -> Result<(), String>,
) -> Result<(), CsvError> {
    for_each_row(path, units, &Layout::readings(), |_, s, _| sample(s)).map(|_| ())
}

/// Reads a sample file, converting each reading with `units`.
pub fn read(path: &Path, units: Units) -> Result<SampleFile, CsvError> {
    read_with(path, units, &Layout::readings(), |_, _| Ok(()))
}

/// Reads a sample file's readings, converted with `units`.
pub fn read_readings(path: &Path, units: Units) -> Result<Vec<Reading>, CsvError> {
    Ok(read(path, units)?.readings())
}

/// Reads a table run: every sample with its reference (`ref_ax,ref_ay,ref_az`; without a
/// header, the columns 5 to 7).
pub fn read_table(path: &Path) -> Result<Vec<Sample>, CsvError> {
    let file = read_with(
        path,
        Units::MetresPerSecond2,
        &Layout::table(),
        |layout, s| {
            if !layout.has("ref_ax") {
                Err(
                    "no reference columns ref_ax, ref_ay, ref_az: a table run needs the table's \
                 reference on every row (docs/table.md)"
                        .into(),
                )
            } else if !s.has_reference() {
                Err(
                    "no reference (ref_ax, ref_ay, ref_az unknown): the source of this recording \
                 did not know the table's reference (docs/table.md)"
                        .into(),
                )
            } else {
                Ok(())
            }
        },
    )?;
    Ok(file.samples)
}

/// Writes a sample file; it appears complete or not at all.
pub fn write(path: &Path, file: &SampleFile) -> Result<(), CsvError> {
    write_rows(path, &file.layout, &file.samples, &file.extra)
}

/// Writes `samples` in the columns of `layout`.
pub fn write_samples(path: &Path, layout: &Layout, samples: &[Sample]) -> Result<(), CsvError> {
    write_rows(path, layout, samples, &[])
}

/// Writes a table run: every sample with its reference.
pub fn write_table(path: &Path, samples: &[Sample]) -> Result<(), CsvError> {
    write_samples(path, &Layout::table(), samples)
}

fn write_rows(
    path: &Path,
    layout: &Layout,
    samples: &[Sample],
    extra: &[Vec<String>],
) -> Result<(), CsvError> {
    crate::io::atomic::write_with(path, |w| {
        writeln!(w, "{}", layout.header())?;
        let mut line = String::new();
        for (i, sample) in samples.iter().enumerate() {
            let extra = extra.get(i).map_or(&[][..], Vec::as_slice);
            layout.push_row(&mut line, sample, extra);
            w.write_all(line.as_bytes())?;
            line.clear();
        }
        Ok(())
    })
    .map_err(|source| CsvError::Write {
        path: path.into(),
        source,
    })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::records::flags;

    fn file_with(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.csv");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    /// Every field of the record survives a write and a read: the writer and the reader agree
    /// on every column.
    #[test]
    fn a_stream_round_trips_through_a_file() {
        let mut sample = Sample::with_reference(1.25, [0.5, -0.25, 9.75], [0.0, 0.1, 9.8]);
        sample.temp = 23.5;
        sample.seq = 7;
        sample.flags = flags::GAP | flags::MOTION;
        sample.segment = 3;
        let plain = Sample::new(1.5, [1.0, 2.0, 3.0]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.csv");
        write_samples(&path, &Layout::stream(), &[sample, plain]).unwrap();
        let back = read(&path, Units::default()).unwrap();
        assert_eq!(back.layout, Layout::stream());
        assert_eq!(back.samples[0], sample);
        assert!(back.samples[1].temp.is_nan() && !back.samples[1].has_reference());
        assert_eq!(back.samples[1].a(), plain.a());
    }

    /// After a header, columns are found by name in any order, and unknown ones are kept.
    #[test]
    fn columns_in_any_order_and_unknown_ones_kept() {
        let (_dir, path) = file_with("Label,AZ,seq,t,ax,ay\nfirst,9.8,4,0.5,0.1,0.2\n");
        let file = read(&path, Units::default()).unwrap();
        assert_eq!(file.layout.header(), "t,ax,ay,az,seq,Label");
        assert_eq!(file.samples[0].a(), [0.1, 0.2, 9.8]);
        assert_eq!((file.samples[0].t, file.samples[0].seq), (0.5, 4));
        assert_eq!(file.extra, vec![vec!["first".to_string()]]);
    }

    #[test]
    fn errors_name_the_file_the_line_and_the_field() {
        let cases = [
            ("t,ax,ay\n0,1,2\n", "s.csv:1: header has no column `az`"),
            ("t,ax,ay,az,ax\n", "s.csv:1: column `ax` appears twice"),
            (
                "t,ax,ay,az,seq\n0,1,2,3,4\n0.1,1,2,3,x\n",
                "s.csv:3: field 5 `x` is not a whole number",
            ),
            (
                "t,ax,ay,az\n0,1,NaN,3\n",
                "s.csv:2: field 3 `NaN` is not finite",
            ),
            ("# only a comment\n", "s.csv: no samples"),
        ];
        for (text, expected) in cases {
            let (_dir, path) = file_with(text);
            let e = read(&path, Units::default()).unwrap_err().to_string();
            assert!(e.ends_with(expected), "{e}");
        }
    }

    /// A table run needs a known reference on every row, and says which row lacks it.
    #[test]
    fn a_table_run_needs_the_reference_on_every_row() {
        let (_dir, path) = file_with("t,ax,ay,az\n0,0,0,9.8\n");
        let e = read_table(&path).unwrap_err().to_string();
        assert!(
            e.contains("s.csv:2: no reference columns ref_ax, ref_ay, ref_az"),
            "{e}"
        );
        let (_dir, path) = file_with(
            "t,ax,ay,az,ref_ax,ref_ay,ref_az\n0,0,0,9.8,0,0,9.81\n0.01,0,0,9.8,NaN,NaN,NaN\n",
        );
        let e = read_table(&path).unwrap_err().to_string();
        assert!(e.contains("s.csv:3: no reference"), "{e}");
        // Without a header, the reference is in columns 5 to 7.
        let (_dir, path) = file_with("0 0 0 9.8 0 0 9.81\n");
        assert_eq!(read_table(&path).unwrap()[0].reference(), [0.0, 0.0, 9.81]);
    }
}
