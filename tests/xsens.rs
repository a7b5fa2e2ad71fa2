//! The real recording of imu_tk (tests/data/xsens_acc.mat, see tests/data/README.md): a
//! hand-turned Xsens MTi in a few dozen unknown orientations.

use std::path::Path;

use calflow::calib::calibrator::{calibrate_recording, CalibratorConfig, OfflineConfig};
use calflow::calib::model::Model;
use calflow::calib::params::ModelKind;
use calflow::io::csv::{read_readings, Units};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/xsens_acc.mat");
/// Local gravity used by imu_tk for this recording.
const GRAVITY: f64 = 9.81744;
/// The nominal conversion applied before calibrating: counts → m/s^2.
const ZERO: f64 = 32768.0;
const COUNTS_PER_MPS2: f64 = 415.0;

/// Per-axis sensitivity (counts per m/s^2) and zero (counts) of the raw sensor implied by a
/// model over nominally converted readings. Both are invariant under a rotation of the
/// model's output (`R·T`, `R·b`), which gravity-magnitude equations cannot see.
fn raw_scale_and_offset(model: &Model) -> ([f64; 3], [f64; 3]) {
    let scale = [0, 1, 2].map(|j| COUNTS_PER_MPS2 / model.t.column(j).norm());
    let zero = model.t.try_inverse().expect("invertible T") * -model.b;
    (scale, [0, 1, 2].map(|j| ZERO + COUNTS_PER_MPS2 * zero[j]))
}

#[test]
fn calibrates_the_xsens_recording() {
    let units = Units::Counts {
        scale: [COUNTS_PER_MPS2; 3],
        offset: [ZERO; 3],
    };
    let readings = read_readings(Path::new(DATA), units).expect("xsens data");
    let config = OfflineConfig {
        calibrator: CalibratorConfig {
            model: ModelKind::Linear,
            gravity: GRAVITY,
            references: false,
            ..CalibratorConfig::default()
        },
        ..OfflineConfig::default()
    };
    let calibrator = calibrate_recording(&readings, &[], &config).expect("calibrates");
    println!("{}", calibrator.summary());

    // The detector: the 50 s initial rest and a few dozen hand-placed rests, each of them
    // still (std near the initial rest's 0.008 m/s^2, i.e. 3 counts; a rest polluted by
    // motion would show tens of counts).
    let rests = calibrator.rests();
    assert!(rests[0].t1 - rests[0].t0 > 45.0, "{:?}", rests[0]);
    assert!((30..=60).contains(&rests.len()), "{} rests", rests.len());
    for rest in rests {
        assert!(rest.std.max() < 0.015, "{rest:?}");
    }

    // The estimator. Datasheet nominals are given to three digits ("about"), so the
    // tolerance is the rounding of such figures, not our precision: scales within 0.5 %
    // (about 2 counts per m/s^2), offsets within 10 counts (0.024 m/s^2, 1/400 g). We reach
    // scales 414.4, 412.0, 414.5 and offsets 33123.9, 33275.2, 32364.4.
    let (scale, offset) = raw_scale_and_offset(&calibrator.model());
    println!("scale {scale:?} counts/(m/s^2), offset {offset:?} counts");
    let nominal_scale = [415.0, 413.0, 415.0];
    let nominal_offset = [33123.0, 33276.0, 32360.0];
    for axis in 0..3 {
        let relative = (scale[axis] - nominal_scale[axis]).abs() / nominal_scale[axis];
        assert!(
            relative < 0.005,
            "axis {axis}: scale {} vs {}",
            scale[axis],
            nominal_scale[axis]
        );
        let off = (offset[axis] - nominal_offset[axis]).abs();
        assert!(
            off < 10.0,
            "axis {axis}: offset {} vs {}",
            offset[axis],
            nominal_offset[axis]
        );
    }

    // Gravity-magnitude residual of the rests: about 1 m/s^2 with the nominal conversion
    // (offsets 355-500 counts off), about 1e-3 after (we reach 0.00105: the rest means are
    // good to 3e-4, the rest is what a linear model of a hand-placed sensor leaves).
    let before = calibrator.gravity_residual_rms(&Model::identity());
    let after = calibrator.gravity_residual_rms(&calibrator.model());
    assert!(before > 0.5, "{before}");
    assert!(after < 0.002, "{after}");

    // Gravity magnitudes cannot see a rotation of the output: exactly the three rotations
    // are reported as undetermined, nothing else.
    let status = calibrator.status();
    let mut open = status.unobservable.clone();
    open.sort();
    assert_eq!(
        open,
        ["T_xy", "T_xz", "T_yx", "T_yz", "T_zx", "T_zy"],
        "{:?}",
        status.hints
    );
}
