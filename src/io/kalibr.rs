//! The accelerometer half of a Kalibr `imu.yaml`: the noise density, the bias random walk
//! and the rate they were measured at, each the larger of the three axes' figures, as Kalibr
//! takes one figure for all axes (docs/noise.md).

use crate::io::allan_file::AllanFile;

/// The largest relative standard deviation of `K` the file is written with: beyond it the
/// random walk is not known well enough for a filter to rely on.
pub const MAX_WALK_ERROR: f64 = 0.5;

/// The yaml text, or why the figures do not give one (in one line).
pub fn imu_yaml(allan: &AllanFile) -> Result<String, String> {
    let mut density: f64 = 0.0;
    let mut walk: f64 = 0.0;
    for (name, axis) in allan.axes.iter() {
        let n = axis
            .noise_density
            .ok_or_else(|| format!("no white noise seen on axis {name}"))?;
        let k = axis.random_walk.ok_or_else(|| {
            format!(
                "no random walk seen on axis {name} (the deviation never rises): {}",
                allan.walk_progress()
            )
        })?;
        if k.std > MAX_WALK_ERROR * k.value {
            return Err(format!(
                "the random walk on axis {name} is known only to ±{:.0} %: {}",
                100.0 * k.std / k.value,
                allan.walk_progress()
            ));
        }
        density = density.max(n.value);
        walk = walk.max(k.value);
    }
    Ok(format!(
        "# accelerometer noise from `calflow allan` over {:.0} s; add the gyroscope's figures \
         and rostopic for Kalibr\n\
         accelerometer_noise_density: {density:.6e}  # m/s^2/sqrt(Hz), the largest axis\n\
         accelerometer_random_walk: {walk:.6e}  # m/s^3/sqrt(Hz), the largest axis\n\
         update_rate: {:.3}  # Hz\n",
        allan.duration, allan.rate
    ))
}
