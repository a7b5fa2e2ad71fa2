//! The records that flow between stages. Each is `#[repr(C)]` with an explicit iceoryx2 type
//! name, so other languages can read them: `docs/records.md` gives each field with its ctypes
//! twin, and `examples/python/records.py` holds the twins themselves. Every record carries a
//! sequence number (per output port, starting at 0, +1 per record) so a reader can see a gap.

use iceoryx2::prelude::ZeroCopySend;

use crate::calib::params::Thermal;

/// A record that can travel on a port.
pub trait Record: Copy + Default + core::fmt::Debug + ZeroCopySend + 'static {
    /// The iceoryx2 type name, also shown by `calflow list`.
    const TYPE_NAME: &'static str;
    /// How the runtime carries this type; streams of bookkeeping need nothing more.
    const DELIVERY: Delivery = Delivery::BOOKKEEPING;
    fn seq(&self) -> u64;
    fn set_seq(&mut self, seq: u64);
    /// Time of the record, seconds.
    fn time(&self) -> f64;
    /// The record's fields by name, as `calflow tap` prints them in CSV and JSON.
    fn fields(&self) -> Vec<Field>;
}

/// How the runtime carries a record type, declared with the type so that every process that
/// opens its services agrees (see `runtime::port`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Delivery {
    /// Batches the lossless edge keeps for a reader that subscribes later. A publisher only
    /// delivers to live subscribers, so without a history whatever is sent while a reader is
    /// dead is lost.
    pub history: usize,
    /// Records a writer keeps for readers that restart and ask for a replay.
    pub replay: usize,
    /// When the public copy is sent.
    pub public: PublicCopy,
}

/// When an output sends the public copy of a batch, which costs a loan and a copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PublicCopy {
    /// Always, so that its history hands a tap that joins later the latest record at once
    /// (the estimate, say).
    Always,
    /// Only while someone taps: a high-rate stream skips the copy otherwise.
    WhileTapped,
}

impl Delivery {
    /// Neither history nor replay (statistics, statuses, acknowledgements).
    pub const BOOKKEEPING: Self = Self {
        history: 0,
        replay: 0,
        public: PublicCopy::Always,
    };

    /// A low-rate stream, one record per segment or per update: it keeps its last
    /// [`Qos::LOSSLESS_BUFFER`] batches (minutes of a session) for a restarted reader, which
    /// skips what it had already used.
    ///
    /// [`Qos::LOSSLESS_BUFFER`]: crate::runtime::port::Qos::LOSSLESS_BUFFER
    pub const HISTORY: Self = Self {
        history: crate::runtime::port::Qos::LOSSLESS_BUFFER,
        ..Self::BOOKKEEPING
    };

    /// A stream whose writer keeps its last `records` for a replay.
    pub const fn replayed(records: usize) -> Self {
        Self {
            replay: records,
            ..Self::BOOKKEEPING
        }
    }

    /// A sample stream at up to kHz. A history would be stale and large, so its writer keeps
    /// 4 MiB of `R` for a replay instead (52,428 samples, 52 s at 1 kHz): what a reader can
    /// have missed since its last checkpoint (see `runtime::checkpoint`), unless it was down
    /// for longer, or a dead reader's full buffer of the largest batches (65,536) held more.
    /// The public copy only while tapped.
    pub const fn samples<R>() -> Self {
        Self {
            replay: (4 << 20) / std::mem::size_of::<R>(),
            public: PublicCopy::WhileTapped,
            ..Self::BOOKKEEPING
        }
    }
}

/// One named value of a record, for printing.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    pub name: &'static str,
    pub value: Value,
}

/// A printed value: integers and words as they are, floats with a fixed number of decimals
/// (or `NaN` when unknown).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Integer(u64),
    Fixed(f64, usize),
    /// Floats in scientific notation with this many decimals: regressors span many decades.
    Scientific(f64, usize),
    Word(&'static str),
    /// A list of words (the unobservable parameters); CSV joins them with spaces.
    Names(Vec<String>),
    /// A list of floats in scientific notation with this many decimals (a curve); CSV joins
    /// them with spaces, JSON makes an array.
    Numbers(Vec<f64>, usize),
}

/// `name = value` pairs, for the records' `fields`.
pub fn field(name: &'static str, value: Value) -> Field {
    Field { name, value }
}

/// The names of the 21 parameters in the order of the calibration record's `unobservable` bits:
/// `T` row-major, `S` row-major, `b`.
pub const PARAMETER_NAMES: [&str; 21] = [
    "T_xx", "T_xy", "T_xz", "T_yx", "T_yy", "T_yz", "T_zx", "T_zy", "T_zz", "S_xx", "S_xy", "S_xz",
    "S_yx", "S_yy", "S_yz", "S_zx", "S_zy", "S_zz", "b_x", "b_y", "b_z",
];

/// The standard deviations' names, in the same order.
const STD_NAMES: [&str; 21] = [
    "std_T_xx", "std_T_xy", "std_T_xz", "std_T_yx", "std_T_yy", "std_T_yz", "std_T_zx", "std_T_zy",
    "std_T_zz", "std_S_xx", "std_S_xy", "std_S_xz", "std_S_yx", "std_S_yy", "std_S_yz", "std_S_zx",
    "std_S_zy", "std_S_zz", "std_b_x", "std_b_y", "std_b_z",
];

/// The thermal terms' names in the order of the calibration record's `thermal_unobservable`
/// bits, as `calib::params::Layout::names` gives them.
pub const THERMAL_NAMES: [&str; 9] = [
    "dT_xx", "dT_yy", "dT_zz", "db_x", "db_y", "db_z", "d2b_x", "d2b_y", "d2b_z",
];

const THERMAL_STD_NAMES: [&str; 9] = [
    "std_dT_xx",
    "std_dT_yy",
    "std_dT_zz",
    "std_db_x",
    "std_db_y",
    "std_db_z",
    "std_d2b_x",
    "std_d2b_y",
    "std_d2b_z",
];

/// The `seq` accessors of [`Record`], for a record whose field is named `seq`.
macro_rules! seq_accessors {
    () => {
        fn seq(&self) -> u64 {
            self.seq
        }
        fn set_seq(&mut self, seq: u64) {
            self.seq = seq;
        }
    };
}
pub(crate) use seq_accessors;

/// Bits of [`Sample::flags`].
pub mod flags {
    /// Samples were lost just before this one (a device reconnect, a restarted stage).
    pub const GAP: u32 = 1 << 0;
    /// The motion-segment detector saw this sample in motion (not at rest).
    pub const MOTION: u32 = 1 << 1;
    /// The values have been corrected by a calibration or a network.
    pub const CORRECTED: u32 = 1 << 2;
    /// Corrected by a thermal calibration at a temperature outside the range its data
    /// covered: the correction is extrapolated.
    pub const OUTSIDE_TEMPERATURE_RANGE: u32 = 1 << 3;
}

/// One accelerometer sample. 80 bytes.
///
/// | field   | type | ctypes     | meaning                                        |
/// |---------|------|------------|------------------------------------------------|
/// | seq     | u64  | c_uint64   | sequence number on this port                   |
/// | t       | f64  | c_double   | time, seconds (source clock)                   |
/// | ax..az  | f64  | c_double   | specific force, m/s^2 (raw or corrected)       |
/// | temp    | f64  | c_double   | temperature, °C; NaN when the source has none  |
/// | flags   | u32  | c_uint32   | [`flags`] bits                                 |
/// | segment | u32  | c_uint32   | index of the rest/motion segment (detector)    |
/// | ref_ax..ref_az | f64 | c_double | the reference specific force, m/s^2, when the source knows it (a table); NaN otherwise |
///
/// It is also the in-memory row of a sample CSV (`crate::io::csv`), whose columns are these
/// fields.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("calflow::Sample")]
pub struct Sample {
    pub seq: u64,
    pub t: f64,
    pub ax: f64,
    pub ay: f64,
    pub az: f64,
    pub temp: f64,
    pub flags: u32,
    pub segment: u32,
    pub ref_ax: f64,
    pub ref_ay: f64,
    pub ref_az: f64,
}

impl Default for Sample {
    fn default() -> Self {
        Self {
            seq: 0,
            t: 0.0,
            ax: 0.0,
            ay: 0.0,
            az: 0.0,
            temp: f64::NAN,
            flags: 0,
            segment: 0,
            ref_ax: f64::NAN,
            ref_ay: f64::NAN,
            ref_az: f64::NAN,
        }
    }
}

impl Sample {
    pub fn new(t: f64, a: [f64; 3]) -> Self {
        Self {
            t,
            ax: a[0],
            ay: a[1],
            az: a[2],
            ..Self::default()
        }
    }

    /// A reading with the reference the source knew (a table run).
    pub fn with_reference(t: f64, a: [f64; 3], reference: [f64; 3]) -> Self {
        let mut sample = Self::new(t, a);
        sample.set_reference(reference);
        sample
    }

    #[inline]
    pub fn a(&self) -> [f64; 3] {
        [self.ax, self.ay, self.az]
    }

    #[inline]
    pub fn set_a(&mut self, a: [f64; 3]) {
        [self.ax, self.ay, self.az] = a;
    }

    /// The reference specific force; NaN where the source did not know it.
    pub fn reference(&self) -> [f64; 3] {
        [self.ref_ax, self.ref_ay, self.ref_az]
    }

    pub fn has_reference(&self) -> bool {
        self.reference().iter().all(|v| v.is_finite())
    }

    pub fn set_reference(&mut self, reference: [f64; 3]) {
        [self.ref_ax, self.ref_ay, self.ref_az] = reference;
    }

    /// The reading the calibration maths takes.
    pub fn reading(&self) -> crate::calib::model::Reading {
        crate::calib::model::Reading::with_temp(self.t, self.a(), self.temp)
    }

    /// Whether samples were lost just before this one.
    pub fn gap(&self) -> bool {
        self.flags & flags::GAP != 0
    }

    /// The one GAP rule: the first sample after a hole in a stream (records lost upstream, a
    /// restarted stage) carries the flag.
    #[inline]
    pub fn flag_gap(samples: &mut [Sample], gap: bool) {
        if let (true, Some(first)) = (gap, samples.first_mut()) {
            first.flags |= flags::GAP;
        }
    }
}

impl From<&crate::calib::model::Reading> for Sample {
    fn from(r: &crate::calib::model::Reading) -> Self {
        Self {
            temp: r.temp,
            ..Self::new(r.t, r.a.into())
        }
    }
}

impl Record for Sample {
    const TYPE_NAME: &'static str = "calflow::Sample";
    const DELIVERY: Delivery = Delivery::samples::<Self>();
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t
    }
    /// The columns of the sample CSV layout, `t,ax,ay,az` first.
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer};
        vec![
            field("t", Fixed(self.t, 6)),
            field("ax", Fixed(self.ax, 9)),
            field("ay", Fixed(self.ay, 9)),
            field("az", Fixed(self.az, 9)),
            field("temp", Fixed(self.temp, 3)),
            field("seq", Integer(self.seq)),
            field("flags", Integer(self.flags.into())),
            field("segment", Integer(self.segment.into())),
            field("ref_ax", Fixed(self.ref_ax, 9)),
            field("ref_ay", Fixed(self.ref_ay, 9)),
            field("ref_az", Fixed(self.ref_az, 9)),
        ]
    }
}

/// The estimator's current calibration, published after every update and whenever a
/// reference or a motion arrives. 664 bytes; docs/records.md has every field's offset and
/// meaning (and the Python twin, python/calflow/records.py, the same layout).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("calflow::Calibration")]
pub struct CalibrationRecord {
    pub seq: u64,
    pub t: f64,
    pub equations: u64,
    pub rejected: u64,
    pub t_matrix: [f64; 9],
    pub s_matrix: [f64; 9],
    pub b: [f64; 3],
    pub std_t: [f64; 9],
    pub std_s: [f64; 9],
    pub std_b: [f64; 3],
    pub g: f64,
    pub unobservable: u32,
    pub model: u32,
    pub references: u64,
    pub motions: u64,
    /// Slides whose residual is an outlier among the slides' (`calib::outliers`).
    pub suspects: u64,
    /// The most suspect of them, by its reference (from 1; 0: none), with its motion's
    /// times, its reference and its residual (m) and modified z-score.
    pub suspect_reference: u64,
    pub suspect_t0: f64,
    pub suspect_t1: f64,
    pub suspect_direction: [f64; 3],
    pub suspect_distance: f64,
    pub suspect_residual: f64,
    pub suspect_score: f64,
    /// The thermal terms (docs/thermal.md): 0 none, 1 linear, 2 quadratic.
    pub thermal: u32,
    /// Bit i: thermal term i still poorly determined (0..2 `dT_xx..zz`, 3..5 `db_x..z`,
    /// 6..8 `d2b_x..z`).
    pub thermal_unobservable: u32,
    /// The distinct temperatures the rests came at (closer than
    /// `observability::TEMPERATURE_STEP` count as one); 0: no rest had a temperature.
    pub temp_levels: u32,
    pub reserved: u32,
    /// The temperature `T`, `S` and `b` hold at, °C (0 without thermal terms).
    pub t_ref: f64,
    /// The lowest and highest rest temperature, °C (NaN: no rest had one).
    pub temp_range: [f64; 2],
    /// Slope of each scale factor (diagonal of `T`), 1/°C.
    pub thermal_scale: [f64; 3],
    /// Slope of the bias, m/s^2/°C.
    pub thermal_bias: [f64; 3],
    /// Curvature of the bias, m/s^2/°C² (zero unless quadratic).
    pub thermal_bias2: [f64; 3],
    pub std_thermal_scale: [f64; 3],
    pub std_thermal_bias: [f64; 3],
    pub std_thermal_bias2: [f64; 3],
}

impl Default for CalibrationRecord {
    fn default() -> Self {
        let identity = crate::calib::model::Model::identity();
        Self::from_model(&identity, crate::calib::model::STANDARD_GRAVITY)
    }
}

impl CalibrationRecord {
    pub fn from_model(model: &crate::calib::model::Model, g: f64) -> Self {
        let row_major = |m: &nalgebra::Matrix3<f64>| {
            let mut out = [0.0; 9];
            for r in 0..3 {
                for c in 0..3 {
                    out[3 * r + c] = m[(r, c)];
                }
            }
            out
        };
        Self {
            seq: 0,
            t: 0.0,
            equations: 0,
            rejected: 0,
            t_matrix: row_major(&model.t),
            s_matrix: row_major(&model.s),
            b: [model.b.x, model.b.y, model.b.z],
            std_t: [0.0; 9],
            std_s: [0.0; 9],
            std_b: [0.0; 3],
            g,
            unobservable: 0,
            model: 0,
            references: 0,
            motions: 0,
            suspects: 0,
            suspect_reference: 0,
            suspect_t0: 0.0,
            suspect_t1: 0.0,
            suspect_direction: [0.0; 3],
            suspect_distance: 0.0,
            suspect_residual: 0.0,
            suspect_score: 0.0,
            thermal: 0,
            thermal_unobservable: 0,
            temp_levels: 0,
            reserved: 0,
            t_ref: 0.0,
            temp_range: [f64::NAN; 2],
            thermal_scale: [0.0; 3],
            thermal_bias: [0.0; 3],
            thermal_bias2: [0.0; 3],
            std_thermal_scale: [0.0; 3],
            std_thermal_bias: [0.0; 3],
            std_thermal_bias2: [0.0; 3],
        }
        .with_drift(model.thermal)
    }

    /// The record with `drift`'s terms (thermal linear, or quadratic when it has a
    /// curvature), or none.
    fn with_drift(mut self, drift: Option<crate::calib::model::Drift>) -> Self {
        let Some(drift) = drift else {
            return self;
        };
        self.thermal = Thermal::of(&drift) as u32;
        self.t_ref = drift.t_ref;
        self.thermal_scale = drift.scale.into();
        self.thermal_bias = drift.bias.into();
        self.thermal_bias2 = drift.bias2.into();
        self
    }

    /// The terms of a `thermal` code, if it is one this calflow knows.
    pub fn thermal_of_code(code: u32) -> Option<Thermal> {
        [Thermal::None, Thermal::Linear, Thermal::Quadratic]
            .into_iter()
            .find(|k| *k as u32 == code)
    }

    /// The `thermal` code's terms (none for a code this calflow does not know: `correct`
    /// refuses such a record).
    pub fn thermal_kind(&self) -> Thermal {
        Self::thermal_of_code(self.thermal).unwrap_or_default()
    }

    /// The rests' temperature range, if any rest had a temperature.
    pub fn temperature_range(&self) -> Option<[f64; 2]> {
        self.temp_range
            .iter()
            .all(|t| t.is_finite())
            .then_some(self.temp_range)
    }

    /// Motions still without a reference: references go to motions in order, so these are
    /// the motions past the last reference.
    pub fn motions_without_reference(&self) -> u64 {
        self.motions.saturating_sub(self.references)
    }

    /// The `model` code's name, as the calibration file writes it.
    pub fn model_name(&self) -> &'static str {
        match self.model {
            0 => "linear",
            1 => "quadratic",
            2 => "full",
            _ => "unknown",
        }
    }

    /// The parameters whose `unobservable` bit is set.
    pub fn unobservable_names(&self) -> Vec<&'static str> {
        (0..PARAMETER_NAMES.len())
            .filter(|i| self.unobservable & (1 << i) != 0)
            .map(|i| PARAMETER_NAMES[i])
            .collect()
    }

    /// The model kind the estimate was fitted with (`model`).
    pub fn model_kind(&self) -> crate::calib::params::ModelKind {
        use crate::calib::params::ModelKind;
        [ModelKind::Linear, ModelKind::Quadratic, ModelKind::Full]
            .into_iter()
            .find(|k| *k as u32 == self.model)
            .unwrap_or_default()
    }

    /// What would determine the parameters still undetermined, in words
    /// (`calib::observability::hints` of the `unobservable` bits).
    pub fn hints(&self) -> Vec<String> {
        let kind = self.model_kind();
        let set = |bit: usize| self.unobservable & (1 << bit) != 0;
        let mut poorly = Vec::new();
        for row in 0..3 {
            for col in 0..3 {
                if set(3 * row + col) {
                    poorly.push(kind.t_index(row, col));
                }
                if let Some(i) = kind.s_index(row, col).filter(|_| set(9 + 3 * row + col)) {
                    poorly.push(i);
                }
            }
            if set(18 + row) {
                poorly.push(kind.b_index(row));
            }
        }
        let mut hints = crate::calib::observability::hints(kind, &poorly, None);
        let layout = crate::calib::params::Layout::new(kind, self.thermal_kind());
        poorly.extend(
            (0..THERMAL_NAMES.len())
                .filter(|k| self.thermal_unobservable & (1 << k) != 0)
                .filter_map(|k| layout.thermal_term_index(k)),
        );
        hints.extend(crate::calib::observability::thermal_hints(
            layout,
            &poorly,
            self.coverage(),
        ));
        hints
    }

    /// The temperatures the rests covered, as the thermal hints word them.
    pub fn coverage(&self) -> Option<crate::calib::observability::Coverage> {
        let [low, high] = self.temperature_range()?;
        Some(crate::calib::observability::Coverage {
            levels: self.temp_levels as usize,
            low,
            high,
        })
    }

    pub fn model(&self) -> crate::calib::model::Model {
        let drift = (self.thermal_kind() != Thermal::None).then(|| crate::calib::model::Drift {
            t_ref: self.t_ref,
            scale: self.thermal_scale.into(),
            bias: self.thermal_bias.into(),
            bias2: self.thermal_bias2.into(),
        });
        crate::calib::model::Model {
            t: nalgebra::Matrix3::from_row_slice(&self.t_matrix),
            s: nalgebra::Matrix3::from_row_slice(&self.s_matrix),
            b: nalgebra::Vector3::from(self.b),
            thermal: drift,
        }
    }
}

impl Record for CalibrationRecord {
    const TYPE_NAME: &'static str = "calflow::Calibration";
    const DELIVERY: Delivery = Delivery::HISTORY;
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t
    }
    /// The calibration with its σ, gravity, model and unobservable set.
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer, Names, Word};
        let mut out = vec![
            field("seq", Integer(self.seq)),
            field("t", Fixed(self.t, 6)),
            field("equations", Integer(self.equations)),
            field("rejected", Integer(self.rejected)),
            field("references", Integer(self.references)),
            field("motions", Integer(self.motions)),
            field("model", Word(self.model_name())),
            field("g", Fixed(self.g, 6)),
        ];
        let values = self.t_matrix.iter().chain(&self.s_matrix).chain(&self.b);
        let stds = self.std_t.iter().chain(&self.std_s).chain(&self.std_b);
        out.extend(
            PARAMETER_NAMES
                .iter()
                .zip(values)
                .map(|(n, v)| field(n, Value::Scientific(*v, 9))),
        );
        out.extend(
            STD_NAMES
                .iter()
                .zip(stds)
                .map(|(n, v)| field(n, Value::Scientific(*v, 3))),
        );
        let unobservable = self.unobservable_names().into_iter().map(String::from);
        out.push(field("unobservable", Names(unobservable.collect())));
        out.push(field("thermal", Word(self.thermal_kind().name())));
        out.push(field("t_ref", Fixed(self.t_ref, 3)));
        out.push(field("temp_low", Fixed(self.temp_range[0], 3)));
        out.push(field("temp_high", Fixed(self.temp_range[1], 3)));
        let thermal = self
            .thermal_scale
            .iter()
            .chain(&self.thermal_bias)
            .chain(&self.thermal_bias2);
        out.extend(
            THERMAL_NAMES
                .iter()
                .zip(thermal)
                .map(|(n, v)| field(n, Value::Scientific(*v, 6))),
        );
        let stds = self
            .std_thermal_scale
            .iter()
            .chain(&self.std_thermal_bias)
            .chain(&self.std_thermal_bias2);
        out.extend(
            THERMAL_STD_NAMES
                .iter()
                .zip(stds)
                .map(|(n, v)| field(n, Value::Scientific(*v, 3))),
        );
        out
    }
}

/// A rest as the detector summarised it. 88 bytes; part of [`SegmentRecord`] and
/// [`RegressorRecord`].
///
/// | field | type     | ctypes       | meaning                          |
/// |-------|----------|--------------|----------------------------------|
/// | t0    | f64      | c_double     | first sample of the rest, s      |
/// | t1    | f64      | c_double     | last sample of the rest, s       |
/// | n     | u64      | c_uint64     | samples in it                    |
/// | mean  | [f64; 3] | c_double * 3 | mean reading, m/s^2              |
/// | std   | [f64; 3] | c_double * 3 | standard deviation per axis      |
/// | temp  | f64      | c_double     | mean temperature, °C; NaN if unknown |
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("calflow::Rest")]
pub struct RestFields {
    pub t0: f64,
    pub t1: f64,
    pub n: u64,
    pub mean: [f64; 3],
    pub std: [f64; 3],
    pub temp: f64,
}

impl From<&crate::calib::detector::RestSummary> for RestFields {
    fn from(r: &crate::calib::detector::RestSummary) -> Self {
        Self {
            t0: r.t0,
            t1: r.t1,
            n: r.n as u64,
            mean: r.mean.into(),
            std: r.std.into(),
            temp: r.temp,
        }
    }
}

impl From<&RestFields> for crate::calib::detector::RestSummary {
    fn from(r: &RestFields) -> Self {
        Self {
            t0: r.t0,
            t1: r.t1,
            n: r.n as usize,
            mean: r.mean.into(),
            std: r.std.into(),
            temp: r.temp,
        }
    }
}

/// Values of [`SegmentRecord::kind`] and [`RegressorRecord::kind`].
pub mod segment_kind {
    pub const REST: u32 = 0;
    pub const MOTION: u32 = 1;
    /// A motion whose samples were not all integrated: it keeps its place in the order the
    /// references pair with, and gives no equation.
    pub const INCOMPLETE_MOTION: u32 = 2;

    pub fn name(kind: u32) -> &'static str {
        match kind {
            REST => "rest",
            MOTION => "motion",
            _ => "incomplete motion",
        }
    }
}

/// A rest or a motion, published by the detector as soon as it has ended. 120 bytes.
///
/// | field     | type       | ctypes    | meaning                                              |
/// |-----------|------------|-----------|------------------------------------------------------|
/// | seq       | u64        | c_uint64  | sequence number on this port                         |
/// | after_seq | u64        | c_uint64  | seq (on the detector's `samples` port) of the sample that ended it |
/// | kind      | u32        | c_uint32  | 0 rest, 1 motion                                     |
/// | index     | u32        | c_uint32  | count of segments of this kind before it             |
/// | t0, t1    | f64        | c_double  | start and end, s                                     |
/// | rest      | RestFields | struct    | the rest (zero for a motion)                         |
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("calflow::Segment")]
pub struct SegmentRecord {
    pub seq: u64,
    pub after_seq: u64,
    pub kind: u32,
    pub index: u32,
    pub t0: f64,
    pub t1: f64,
    pub rest: RestFields,
}

impl SegmentRecord {
    pub fn from_segment(
        segment: &crate::calib::detector::Segment,
        index: u32,
        after_seq: u64,
    ) -> Self {
        use crate::calib::detector::Segment;
        match segment {
            Segment::Rest(rest) => Self {
                after_seq,
                kind: segment_kind::REST,
                index,
                t0: rest.t0,
                t1: rest.t1,
                rest: rest.into(),
                ..Self::default()
            },
            Segment::Motion { t0, t1 } => Self {
                after_seq,
                kind: segment_kind::MOTION,
                index,
                t0: *t0,
                t1: *t1,
                ..Self::default()
            },
        }
    }

    pub fn segment(&self) -> crate::calib::detector::Segment {
        use crate::calib::detector::Segment;
        match self.kind {
            segment_kind::REST => Segment::Rest((&self.rest).into()),
            _ => Segment::Motion {
                t0: self.t0,
                t1: self.t1,
            },
        }
    }
}

impl Record for SegmentRecord {
    const TYPE_NAME: &'static str = "calflow::Segment";
    /// Thousands: a whole session.
    const DELIVERY: Delivery = Delivery::replayed(4096);
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t1
    }
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer, Word};
        let r = &self.rest;
        vec![
            field("seq", Integer(self.seq)),
            field("kind", Word(segment_kind::name(self.kind))),
            field("index", Integer(self.index.into())),
            field("t0", Fixed(self.t0, 4)),
            field("t1", Fixed(self.t1, 4)),
            field("after_seq", Integer(self.after_seq)),
            field("n", Integer(r.n)),
            field("mean_x", Fixed(r.mean[0], 6)),
            field("mean_y", Fixed(r.mean[1], 6)),
            field("mean_z", Fixed(r.mean[2], 6)),
            field("std_x", Fixed(r.std[0], 6)),
            field("std_y", Fixed(r.std[1], 6)),
            field("std_z", Fixed(r.std[2], 6)),
        ]
    }
}

/// What the integrator hands the estimator: a rest (for its static equations) or a motion's
/// regressors (docs/method.md §2). 488 bytes.
///
/// | field        | type       | ctypes       | meaning                                        |
/// |--------------|------------|--------------|------------------------------------------------|
/// | seq          | u64        | c_uint64     | sequence number on this port                   |
/// | kind         | u32        | c_uint32     | 0 rest, 1 motion                               |
/// | index        | u32        | c_uint32     | count of records of this kind before it        |
/// | t0, t1       | f64        | c_double     | the motion's (or rest's) span, s               |
/// | samples      | u64        | c_uint64     | samples integrated                             |
/// | p, p2        | [f64; 3]   | c_double * 3 | position regressors P, P2                      |
/// | v, v2        | [f64; 3]   | c_double * 3 | velocity regressors V, V2                      |
/// | rest_reading | [f64; 3]   | c_double * 3 | E_r, the reading at rest the motion is measured from |
/// | sigma_p      | [f64; 3]   | c_double * 3 | noise standard deviation of P                  |
/// | sigma_v      | [f64; 3]   | c_double * 3 | noise standard deviation of V                  |
/// | before       | RestFields | struct       | the rest before (a rest record: the rest)      |
/// | after        | RestFields | struct       | the rest after (zero for a rest record)        |
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("calflow::Regressors")]
pub struct RegressorRecord {
    pub seq: u64,
    pub kind: u32,
    pub index: u32,
    pub t0: f64,
    pub t1: f64,
    pub samples: u64,
    pub p: [f64; 3],
    pub p2: [f64; 3],
    pub v: [f64; 3],
    pub v2: [f64; 3],
    pub rest_reading: [f64; 3],
    pub sigma_p: [f64; 3],
    pub sigma_v: [f64; 3],
    pub before: RestFields,
    pub after: RestFields,
}

impl RegressorRecord {
    pub fn rest(rest: &crate::calib::detector::RestSummary, index: u32) -> Self {
        Self {
            kind: segment_kind::REST,
            index,
            t0: rest.t0,
            t1: rest.t1,
            samples: rest.n as u64,
            before: rest.into(),
            ..Self::default()
        }
    }

    pub fn motion(m: &crate::calib::integrate::MotionRegressors, index: u32) -> Self {
        Self {
            kind: if m.complete {
                segment_kind::MOTION
            } else {
                segment_kind::INCOMPLETE_MOTION
            },
            index,
            t0: m.t0,
            t1: m.t1,
            samples: m.samples as u64,
            p: m.p.into(),
            p2: m.p2.into(),
            v: m.v.into(),
            v2: m.v2.into(),
            rest_reading: m.rest_reading.into(),
            sigma_p: m.sigma_p.into(),
            sigma_v: m.sigma_v.into(),
            before: (&m.rest_before).into(),
            after: (&m.rest_after).into(),
            ..Self::default()
        }
    }

    pub fn regressors(&self) -> crate::calib::integrate::MotionRegressors {
        crate::calib::integrate::MotionRegressors {
            t0: self.t0,
            t1: self.t1,
            samples: self.samples as usize,
            p: self.p.into(),
            p2: self.p2.into(),
            v: self.v.into(),
            v2: self.v2.into(),
            rest_before: (&self.before).into(),
            rest_after: (&self.after).into(),
            rest_reading: self.rest_reading.into(),
            sigma_p: self.sigma_p.into(),
            sigma_v: self.sigma_v.into(),
            complete: self.kind == segment_kind::MOTION,
        }
    }
}

impl Record for RegressorRecord {
    const TYPE_NAME: &'static str = "calflow::Regressors";
    const DELIVERY: Delivery = Delivery::HISTORY;
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t1
    }
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer, Scientific, Word};
        vec![
            field("seq", Integer(self.seq)),
            field("kind", Word(segment_kind::name(self.kind))),
            field("index", Integer(self.index.into())),
            field("t0", Fixed(self.t0, 4)),
            field("t1", Fixed(self.t1, 4)),
            field("samples", Integer(self.samples)),
            field("px", Scientific(self.p[0], 6)),
            field("py", Scientific(self.p[1], 6)),
            field("pz", Scientific(self.p[2], 6)),
            field("vx", Scientific(self.v[0], 6)),
            field("vy", Scientific(self.v[1], 6)),
            field("vz", Scientific(self.v[2], 6)),
        ]
    }
}

/// Values of [`ReferenceRecord::kind`].
pub mod reference_kind {
    pub const SLIDE: u32 = 0;
    pub const POSE: u32 = 1;
    pub const IGNORE: u32 = 2;
}

/// A reference given live with `calflow mark`. 64 bytes.
///
/// | field     | type     | ctypes       | meaning                                   |
/// |-----------|----------|--------------|-------------------------------------------|
/// | seq       | u64      | c_uint64     | sequence number (per `calflow mark` process; not checked) |
/// | t         | f64      | c_double     | wall-clock time it was given, s (Unix)     |
/// | kind      | u32      | c_uint32     | 0 slide, 1 pose, 2 ignore                 |
/// | reserved  | u32      | c_uint32     | zero                                      |
/// | direction | [f64; 3] | c_double * 3 | slide: unit direction; pose: the face up  |
/// | distance  | f64      | c_double     | slide: metres, signed                     |
/// | id        | u64      | c_uint64     | the mark's id: a mark sent again with the same id is taken once; 0: no id, always taken |
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("calflow::Reference")]
pub struct ReferenceRecord {
    pub seq: u64,
    pub t: f64,
    pub kind: u32,
    pub reserved: u32,
    pub direction: [f64; 3],
    pub distance: f64,
    pub id: u64,
}

impl ReferenceRecord {
    pub fn from_reference(r: &crate::io::references::Reference, t: f64, id: u64) -> Self {
        use crate::io::references::Reference;
        let (kind, direction, distance) = match r {
            Reference::Slide {
                direction,
                distance,
            } => (reference_kind::SLIDE, (*direction).into(), *distance),
            Reference::Pose { up } => (reference_kind::POSE, (*up).into(), 0.0),
            Reference::Ignore => (reference_kind::IGNORE, [0.0; 3], 0.0),
        };
        Self {
            t,
            kind,
            direction,
            distance,
            id,
            ..Self::default()
        }
    }

    pub fn reference(&self) -> Option<crate::io::references::Reference> {
        use crate::io::references::Reference;
        match self.kind {
            reference_kind::SLIDE => Some(Reference::Slide {
                direction: self.direction.into(),
                distance: self.distance,
            }),
            reference_kind::POSE => Some(Reference::Pose {
                up: self.direction.into(),
            }),
            reference_kind::IGNORE => Some(Reference::Ignore),
            _ => None,
        }
    }
}

impl Record for ReferenceRecord {
    const TYPE_NAME: &'static str = "calflow::Reference";
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t
    }
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer};
        vec![
            field("seq", Integer(self.seq)),
            field("t", Fixed(self.t, 3)),
            field("kind", Integer(self.kind.into())),
            field("ux", Fixed(self.direction[0], 6)),
            field("uy", Fixed(self.direction[1], 6)),
            field("uz", Fixed(self.direction[2], 6)),
            field("distance", Fixed(self.distance, 6)),
            field("id", Integer(self.id)),
        ]
    }
}

/// The estimator's answer to a `calflow mark`: which reference the mark became and, once the
/// detector has seen it, the motion it belongs to. 56 bytes.
///
/// | field     | type | ctypes   | meaning                                                   |
/// |-----------|------|----------|-----------------------------------------------------------|
/// | seq       | u64  | c_uint64 | sequence number on this port                              |
/// | id        | u64  | c_uint64 | the mark's id                                             |
/// | reference | u64  | c_uint64 | its number among the run's references, from 1; it belongs to the motion of the same number |
/// | motions   | u64  | c_uint64 | motions the detector had reported when it was taken       |
/// | t0, t1    | f64  | c_double | that motion's span, s (source clock); NaN until it is seen |
/// | repeated  | u32  | c_uint32 | 1: the id had been taken already (a retry), nothing changed |
/// | reserved  | u32  | c_uint32 | zero                                                      |
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("calflow::MarkAck")]
pub struct MarkAck {
    pub seq: u64,
    pub id: u64,
    pub reference: u64,
    pub motions: u64,
    pub t0: f64,
    pub t1: f64,
    pub repeated: u32,
    pub reserved: u32,
}

impl Default for MarkAck {
    fn default() -> Self {
        Self {
            seq: 0,
            id: 0,
            reference: 0,
            motions: 0,
            t0: f64::NAN,
            t1: f64::NAN,
            repeated: 0,
            reserved: 0,
        }
    }
}

impl Record for MarkAck {
    const TYPE_NAME: &'static str = "calflow::MarkAck";
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t1
    }
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer};
        vec![
            field("seq", Integer(self.seq)),
            field("id", Integer(self.id)),
            field("reference", Integer(self.reference)),
            field("motions", Integer(self.motions)),
            field("t0", Fixed(self.t0, 3)),
            field("t1", Fixed(self.t1, 3)),
            field("repeated", Integer(self.repeated.into())),
        ]
    }
}

/// Points of the Allan deviation a [`NoiseRecord`] carries: 8 per decade of τ reach past
/// 86400 s (the stage's longest `max_tau`) at 100 kHz.
pub const CURVE_POINTS: usize = 96;

/// The Allan deviation of an `allan` stage's static recording so far and its noise figures,
/// sent each time its file is rewritten (docs/noise.md). NaN where a figure is not seen yet.
/// 4032 bytes.
///
/// | field       | type     | ctypes       | meaning                                        |
/// |-------------|----------|--------------|------------------------------------------------|
/// | seq         | u64      | c_uint64     | sequence number on this port                   |
/// | t           | f64      | c_double     | recording time the figures cover, s            |
/// | samples     | u64      | c_uint64     | samples in them                                |
/// | rate        | f64      | c_double     | sample rate, Hz                                |
/// | n, std_n    | [f64; 3] | c_double * 3 | white-noise density per axis and its σ, m/s²/√Hz |
/// | b           | [f64; 3] | c_double * 3 | bias instability per axis, m/s²                |
/// | tau_b       | [f64; 3] | c_double * 3 | the averaging time where it is read, s         |
/// | k, std_k    | [f64; 3] | c_double * 3 | random walk per axis and its σ, m/s³/√Hz       |
/// | walk_needed | f64      | c_double     | recording time K needs to be within 10 % on every axis, s; determined once `t` reaches it |
/// | points      | u32      | c_uint32     | points of the deviation below (the first [`CURVE_POINTS`]) |
/// | reserved    | u32      | c_uint32     | zero                                           |
/// | tau         | [f64; 96] | c_double * 96 | averaging time of each point, s              |
/// | adev        | [[f64; 3]; 96] | c_double * 288 | the Allan deviation at each point per axis (x, y, z), m/s² |
/// | error       | [f64; 96] | c_double * 96 | relative standard deviation of each point's `adev` |
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("calflow::Noise")]
pub struct NoiseRecord {
    pub seq: u64,
    pub t: f64,
    pub samples: u64,
    pub rate: f64,
    pub n: [f64; 3],
    pub std_n: [f64; 3],
    pub b: [f64; 3],
    pub tau_b: [f64; 3],
    pub k: [f64; 3],
    pub std_k: [f64; 3],
    pub walk_needed: f64,
    pub points: u32,
    pub reserved: u32,
    pub tau: [f64; CURVE_POINTS],
    pub adev: [[f64; 3]; CURVE_POINTS],
    pub error: [f64; CURVE_POINTS],
}

impl Default for NoiseRecord {
    fn default() -> Self {
        Self {
            seq: 0,
            t: 0.0,
            samples: 0,
            rate: f64::NAN,
            n: [f64::NAN; 3],
            std_n: [f64::NAN; 3],
            b: [f64::NAN; 3],
            tau_b: [f64::NAN; 3],
            k: [f64::NAN; 3],
            std_k: [f64::NAN; 3],
            walk_needed: f64::NAN,
            points: 0,
            reserved: 0,
            tau: [f64::NAN; CURVE_POINTS],
            adev: [[f64::NAN; 3]; CURVE_POINTS],
            error: [f64::NAN; CURVE_POINTS],
        }
    }
}

impl NoiseRecord {
    /// Whether the random walk is within 10 % on every axis.
    pub fn walk_determined(&self) -> bool {
        self.walk_needed <= self.t
    }
}

impl Record for NoiseRecord {
    const TYPE_NAME: &'static str = "calflow::Noise";
    // One record a minute of recording: a tap that joins later gets the latest at once.
    const DELIVERY: Delivery = Delivery::HISTORY;
    seq_accessors!();
    fn time(&self) -> f64 {
        self.t
    }
    fn fields(&self) -> Vec<Field> {
        use Value::{Fixed, Integer, Numbers, Scientific};
        let axes = |out: &mut Vec<Field>, names: [&'static str; 3], values: &[f64; 3]| {
            out.extend(
                names
                    .iter()
                    .zip(values)
                    .map(|(n, v)| field(n, Scientific(*v, 4))),
            );
        };
        let mut out = vec![
            field("seq", Integer(self.seq)),
            field("t", Fixed(self.t, 3)),
            field("samples", Integer(self.samples)),
            field("rate", Fixed(self.rate, 3)),
        ];
        axes(&mut out, ["n_x", "n_y", "n_z"], &self.n);
        axes(&mut out, ["std_n_x", "std_n_y", "std_n_z"], &self.std_n);
        axes(&mut out, ["b_x", "b_y", "b_z"], &self.b);
        axes(&mut out, ["tau_b_x", "tau_b_y", "tau_b_z"], &self.tau_b);
        axes(&mut out, ["k_x", "k_y", "k_z"], &self.k);
        axes(&mut out, ["std_k_x", "std_k_y", "std_k_z"], &self.std_k);
        out.push(field("walk_needed", Fixed(self.walk_needed, 1)));
        let points = (self.points as usize).min(CURVE_POINTS);
        out.push(field("tau", Numbers(self.tau[..points].to_vec(), 4)));
        for (axis, name) in ["adev_x", "adev_y", "adev_z"].into_iter().enumerate() {
            let adev = self.adev[..points].iter().map(|a| a[axis]).collect();
            out.push(field(name, Numbers(adev, 4)));
        }
        out.push(field("error", Numbers(self.error[..points].to_vec(), 3)));
        out
    }
}
