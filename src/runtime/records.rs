//! The records that flow between stages. Each is `#[repr(C)]` with an explicit iceoryx2 type
//! name, so other languages can read them: `docs/records.md` gives each field with its ctypes
//! twin, and `examples/python/records.py` holds the twins themselves. Every record carries a
//! sequence number (per output port, starting at 0, +1 per record) so a reader can see a gap.

use iceoryx2::prelude::ZeroCopySend;

/// A record that can travel on a port.
pub trait Record: Copy + Default + core::fmt::Debug + ZeroCopySend + 'static {
    /// The iceoryx2 type name, also shown by `calflow list`.
    const TYPE_NAME: &'static str;
    fn seq(&self) -> u64;
    fn set_seq(&mut self, seq: u64);
    /// Time of the record, seconds.
    fn time(&self) -> f64;
    /// Column names for `calflow tap --format csv`.
    fn csv_header() -> &'static str;
    /// One CSV line of values, in the order of `csv_header`.
    fn csv_row(&self) -> String;
}

/// Bits of [`Sample::flags`].
pub mod flags {
    /// Samples were lost just before this one (a device reconnect, a restarted stage).
    pub const GAP: u32 = 1 << 0;
    /// The motion-segment detector saw this sample in motion (not at rest).
    pub const MOTION: u32 = 1 << 1;
    /// The values have been corrected by a calibration or a network.
    pub const CORRECTED: u32 = 1 << 2;
}

/// One accelerometer sample. 56 bytes.
///
/// | field   | type | ctypes     | meaning                                        |
/// |---------|------|------------|------------------------------------------------|
/// | seq     | u64  | c_uint64   | sequence number on this port                   |
/// | t       | f64  | c_double   | time, seconds (source clock)                   |
/// | ax..az  | f64  | c_double   | specific force, m/s^2 (raw or corrected)       |
/// | temp    | f64  | c_double   | temperature, °C; NaN when the source has none  |
/// | flags   | u32  | c_uint32   | [`flags`] bits                                 |
/// | segment | u32  | c_uint32   | index of the rest/motion segment (detector)    |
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

    pub fn a(&self) -> [f64; 3] {
        [self.ax, self.ay, self.az]
    }

    pub fn set_a(&mut self, a: [f64; 3]) {
        [self.ax, self.ay, self.az] = a;
    }
}

impl Record for Sample {
    const TYPE_NAME: &'static str = "calflow::Sample";
    fn seq(&self) -> u64 {
        self.seq
    }
    fn set_seq(&mut self, seq: u64) {
        self.seq = seq;
    }
    fn time(&self) -> f64 {
        self.t
    }
    fn csv_header() -> &'static str {
        "seq,t,ax,ay,az,temp,flags,segment"
    }
    fn csv_row(&self) -> String {
        format!(
            "{},{:.6},{:.9},{:.9},{:.9},{},{},{}",
            self.seq, self.t, self.ax, self.ay, self.az, self.temp, self.flags, self.segment
        )
    }
}

/// The estimator's current calibration, published after every update. 448 bytes.
///
/// | field        | type      | ctypes          | meaning                                   |
/// |--------------|-----------|-----------------|-------------------------------------------|
/// | seq          | u64       | c_uint64        | sequence number on this port              |
/// | t            | f64       | c_double        | time of the last equation's data, s       |
/// | equations    | u64       | c_uint64        | equations used so far                     |
/// | rejected     | u64       | c_uint64        | equations rejected so far                 |
/// | T            | [f64; 9]  | c_double * 9    | row-major `T`                             |
/// | S            | [f64; 9]  | c_double * 9    | row-major `S`                             |
/// | b            | [f64; 3]  | c_double * 3    | bias, m/s^2                               |
/// | std_T        | [f64; 9]  | c_double * 9    | standard deviation of each `T` entry      |
/// | std_S        | [f64; 9]  | c_double * 9    | standard deviation of each `S` entry      |
/// | std_b        | [f64; 3]  | c_double * 3    | standard deviation of each `b` entry      |
/// | g            | f64       | c_double        | gravity the calibration assumes, m/s^2    |
/// | unobservable | u32       | c_uint32        | bit i: parameter i still at its prior (T row-major 0..8, S 9..17, b 18..20) |
/// | model        | u32       | c_uint32        | 0 linear, 1 quadratic, 2 full             |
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
        }
    }

    pub fn model(&self) -> crate::calib::model::Model {
        crate::calib::model::Model {
            t: nalgebra::Matrix3::from_row_slice(&self.t_matrix),
            s: nalgebra::Matrix3::from_row_slice(&self.s_matrix),
            b: nalgebra::Vector3::from(self.b),
        }
    }
}

impl Record for CalibrationRecord {
    const TYPE_NAME: &'static str = "calflow::Calibration";
    fn seq(&self) -> u64 {
        self.seq
    }
    fn set_seq(&mut self, seq: u64) {
        self.seq = seq;
    }
    fn time(&self) -> f64 {
        self.t
    }
    fn csv_header() -> &'static str {
        "seq,t,equations,rejected,T00,T01,T02,T10,T11,T12,T20,T21,T22,S00,S11,S22,bx,by,bz"
    }
    fn csv_row(&self) -> String {
        let mut values: Vec<f64> = self.t_matrix.to_vec();
        values.extend([self.s_matrix[0], self.s_matrix[4], self.s_matrix[8]]);
        values.extend(self.b);
        let values: Vec<String> = values.iter().map(|v| format!("{v:.9}")).collect();
        format!(
            "{},{:.6},{},{},{}",
            self.seq,
            self.t,
            self.equations,
            self.rejected,
            values.join(",")
        )
    }
}
