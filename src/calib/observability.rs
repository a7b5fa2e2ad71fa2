//! What the data have not yet determined, and which motion would determine it, in words.

use nalgebra::Vector3;

use crate::calib::params::{Layout, ModelKind, Thermal};
use crate::calib::references::nearest_axis;

/// A parameter is poorly determined while the data have not at least halved its prior
/// standard deviation (a parameter the data pin down ends far below that).
pub const POORLY_DETERMINED: f64 = 0.5;

const AXES: [&str; 3] = ["x", "y", "z"];

/// Indices of parameters whose standard deviation is still above `POORLY_DETERMINED` of
/// their prior's.
pub fn poorly_determined(std: &[f64], prior_std: &[f64]) -> Vec<usize> {
    std.iter()
        .zip(prior_std)
        .enumerate()
        .filter(|(_, (s, p))| **s > POORLY_DETERMINED * **p)
        .map(|(i, _)| i)
        .collect()
}

/// The faces of `axis` no rest has had declared up yet, as `; no rest with -y up yet`.
/// `declared`: the faces declared so far, `None` when no rest can have one (no references
/// and faces not found from the data), where naming a face would only mislead.
fn missing_faces(axis: usize, declared: Option<&[Vector3<f64>]>) -> String {
    let Some(declared) = declared else {
        return String::new();
    };
    let mut missing = String::new();
    for sign in [1.0, -1.0] {
        let mut face = Vector3::zeros();
        face[axis] = sign;
        if !declared.iter().any(|up| nearest_axis(up) == Some(face)) {
            let sign = if sign > 0.0 { '+' } else { '-' };
            missing.push_str(&format!("; no rest with {sign}{} up yet", AXES[axis]));
        }
    }
    missing
}

/// One hint per group of poorly determined parameters; those that rests on other faces
/// would determine name the faces still missing among `declared` (see [`missing_faces`]).
pub fn hints(kind: ModelKind, poorly: &[usize], declared: Option<&[Vector3<f64>]>) -> Vec<String> {
    let mut poor: Vec<bool> = (0..kind.len()).map(|i| poorly.contains(&i)).collect();
    let mut hints = Vec::new();
    // Both of T_ij and T_ji open: a rotation of the output about the third axis, which
    // gravity magnitudes cannot see.
    for (i, j, about) in [(1, 2, 0), (0, 2, 1), (0, 1, 2)] {
        let (ij, ji) = (kind.t_index(i, j), kind.t_index(j, i));
        if poor[ij] && poor[ji] {
            poor[ij] = false;
            poor[ji] = false;
            hints.push(format!(
                "rotation about {} (T_{}{}, T_{}{}): rests of unknown orientation cannot see it; \
                 slide along {} or {}, or declare a face up",
                AXES[about], AXES[i], AXES[j], AXES[j], AXES[i], AXES[i], AXES[j]
            ));
        }
    }
    for (c, axis) in AXES.iter().enumerate() {
        let rows: Vec<&str> = (0..3)
            .filter(|&r| poor[kind.t_index(r, c)])
            .map(|r| AXES[r])
            .collect();
        if !rows.is_empty() {
            hints.push(format!(
                "response to sensor {axis} (T column {axis}, rows {}): no slide along {axis} \
                 yet, or rest with {axis} up or down",
                rows.join(",")
            ));
        }
    }
    for (r, axis) in AXES.iter().enumerate() {
        if poor[kind.b_index(r)] {
            hints.push(format!(
                "bias {axis}: rest on another face (with {axis} level, and with {axis} up and down){}",
                missing_faces(r, declared)
            ));
        }
    }
    for (c, axis) in AXES.iter().enumerate() {
        if (0..3).any(|r| kind.s_index(r, c).is_some_and(|i| poor[i])) {
            hints.push(format!(
                "second order in sensor {axis} (S column {axis}): rest with {axis} up and with \
                 {axis} down, and with {axis} level{}",
                missing_faces(c, declared)
            ));
        }
    }
    hints
}

/// Rest temperatures closer than this, °C, count as one temperature for the thermal hints.
pub const TEMPERATURE_STEP: f64 = 2.0;

/// The temperatures a calibration's rests came at: how many distinct ones (closer than
/// [`TEMPERATURE_STEP`] count as one), the lowest and the highest, °C.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coverage {
    pub levels: usize,
    pub low: f64,
    pub high: f64,
}

impl Coverage {
    /// What `temps` (NaN: unknown) cover; `None` if no temperature is known.
    pub fn of(temps: &[f64]) -> Option<Self> {
        let mut known: Vec<f64> = temps.iter().copied().filter(|t| t.is_finite()).collect();
        known.sort_by(f64::total_cmp);
        let (&low, &high) = known.first().zip(known.last())?;
        let levels = 1 + known
            .windows(2)
            .filter(|pair| pair[1] - pair[0] >= TEMPERATURE_STEP)
            .count();
        Some(Self { levels, low, high })
    }
}

/// `coverage` in words: `rests at 2 temperatures only, 24.9–25.1 °C`.
fn temperatures_seen(coverage: Option<Coverage>) -> String {
    let Some(Coverage { levels, low, high }) = coverage else {
        return "no rest has a temperature (the samples carry no `temp`)".to_string();
    };
    match levels {
        1 => format!("rests at one temperature only ({low:.1}–{high:.1} °C)"),
        n => format!("rests at {n} temperatures only, {low:.1}–{high:.1} °C"),
    }
}

/// One hint per group of poorly determined thermal terms, saying which temperatures the
/// rests covered: the cure is always more temperatures, with rests on several faces.
pub fn thermal_hints(layout: Layout, poorly: &[usize], coverage: Option<Coverage>) -> Vec<String> {
    if layout.thermal == Thermal::None {
        return Vec::new();
    }
    let names = layout.names();
    let poor = |index: &dyn Fn(usize) -> Option<usize>| -> Vec<String> {
        (0..3)
            .filter_map(index)
            .filter(|i| poorly.contains(i))
            .map(|i| names[i].clone())
            .collect()
    };
    let mut bias = poor(&|r| layout.bias_slope_index(r));
    bias.extend(poor(&|r| layout.bias_curvature_index(r)));
    let scale = poor(&|r| layout.scale_slope_index(r));
    let seen = temperatures_seen(coverage);
    let mut hints = Vec::new();
    if !bias.is_empty() {
        hints.push(format!(
            "bias against temperature ({}): {seen}; let it warm further (or cool), resting on \
             several faces as it does",
            bias.join(", ")
        ));
    }
    if !scale.is_empty() {
        hints.push(format!(
            "scale against temperature ({}): {seen}; rest with each axis up and down at \
             other temperatures",
            scale.join(", ")
        ));
    }
    hints
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thermal_hints_say_which_temperatures_were_seen() {
        let layout = Layout::new(ModelKind::Quadratic, Thermal::Linear);
        let poorly: Vec<usize> = (0..layout.len())
            .filter(|&i| layout.is_thermal(i))
            .collect();
        let hints = thermal_hints(layout, &poorly, Coverage::of(&[25.0, 25.2, f64::NAN, 31.0]));
        assert_eq!(hints.len(), 2, "{hints:?}");
        assert!(
            hints[0].starts_with(
                "bias against temperature (db_x, db_y, db_z): rests at 2 temperatures only, \
                 25.0–31.0 °C; let it warm further"
            ),
            "{hints:?}"
        );
        assert!(hints[1].starts_with("scale against temperature (dT_xx, dT_yy, dT_zz)"));
        let one = thermal_hints(layout, &poorly[3..4], Coverage::of(&[25.0]));
        assert_eq!(one.len(), 1, "{one:?}");
        assert!(
            one[0].contains("(db_x): rests at one temperature only"),
            "{one:?}"
        );
        let none = thermal_hints(layout, &poorly, Coverage::of(&[f64::NAN]));
        assert!(none[0].contains("no rest has a temperature"), "{none:?}");
        assert!(thermal_hints(layout, &[], Coverage::of(&[25.0])).is_empty());
        assert!(thermal_hints(ModelKind::Quadratic.into(), &[0], Coverage::of(&[25.0])).is_empty());
    }

    #[test]
    fn hints_name_the_missing_motion() {
        let kind = ModelKind::Quadratic;
        let poorly = vec![
            kind.t_index(0, 1),
            kind.b_index(2),
            kind.s_index(0, 0).unwrap(),
        ];
        let hints = hints(kind, &poorly, None);
        assert_eq!(hints.len(), 3, "{hints:?}");
        assert!(hints[0].contains("no slide along y"), "{hints:?}");
        assert!(
            hints[1].starts_with("bias z: rest on another face"),
            "{hints:?}"
        );
        assert!(hints[2].contains("sensor x"), "{hints:?}");
        assert!(super::hints(kind, &[], None).is_empty());
        let rotation = super::hints(kind, &[kind.t_index(0, 1), kind.t_index(1, 0)], None);
        assert_eq!(rotation.len(), 1, "{rotation:?}");
        assert!(rotation[0].starts_with("rotation about z"), "{rotation:?}");
    }

    #[test]
    fn hints_name_the_faces_still_missing() {
        let kind = ModelKind::Quadratic;
        let poorly = [kind.b_index(1), kind.s_index(0, 0).unwrap()];
        let declared = [
            Vector3::z(),
            Vector3::y(),
            -Vector3::x(),
            Vector3::new(0.1, 0.0, 0.99),
        ];
        let hints = hints(kind, &poorly, Some(&declared));
        assert_eq!(hints.len(), 2, "{hints:?}");
        assert!(hints[0].starts_with("bias y:"), "{hints:?}");
        assert!(hints[0].ends_with("; no rest with -y up yet"), "{hints:?}");
        assert!(hints[1].ends_with("; no rest with +x up yet"), "{hints:?}");
        // Every face of the axis seen: nothing to add.
        let all = [Vector3::x(), -Vector3::x(), Vector3::y(), -Vector3::y()];
        assert!(super::hints(kind, &poorly, Some(&all))
            .iter()
            .all(|h| !h.contains("no rest with")));
    }

    #[test]
    fn poorly_determined_compares_with_the_prior() {
        assert_eq!(
            poorly_determined(&[0.09, 0.01, 2.0], &[0.1, 0.1, 1.0]),
            vec![0, 2]
        );
    }
}
