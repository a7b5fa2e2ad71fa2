//! A record's [`Field`]s as text: one CSV line, or one JSON object. `calflow tap` prints every
//! stream this way, and sample CSV files are written with the same values.

use std::fmt::Write as _;

use crate::runtime::records::{Field, Value};

/// The CSV header of records with these fields.
pub fn csv_header(fields: &[Field]) -> String {
    let names: Vec<&str> = fields.iter().map(|f| f.name).collect();
    names.join(",")
}

/// The fields' values as one CSV line.
pub fn csv_row(fields: &[Field]) -> String {
    let mut line = String::new();
    for (i, f) in fields.iter().enumerate() {
        if i > 0 {
            line.push(',');
        }
        push_csv(&mut line, &f.value);
    }
    line
}

/// Appends `value` as a CSV field (unknown floats as `NaN`, which the readers take as unknown).
pub fn push_csv(line: &mut String, value: &Value) {
    let _ = match value {
        Value::Integer(v) => write!(line, "{v}"),
        Value::Fixed(v, decimals) => write!(line, "{v:.decimals$}"),
        Value::Scientific(v, decimals) => write!(line, "{v:.decimals$e}"),
        Value::Word(w) => write!(line, "{w}"),
        Value::Names(names) => write!(line, "{}", names.join(" ")),
        Value::Numbers(values, decimals) => {
            let numbers = values.iter().map(|v| format!("{v:.decimals$e}"));
            write!(line, "{}", numbers.collect::<Vec<_>>().join(" "))
        }
    };
}

/// The fields as one JSON object, in their order; an unknown float is `null`.
pub fn json_object(fields: &[Field]) -> String {
    let mut object = String::from("{");
    for (i, f) in fields.iter().enumerate() {
        if i > 0 {
            object.push(',');
        }
        let _ = write!(object, "{}:", json_string(f.name));
        match &f.value {
            Value::Fixed(v, _) | Value::Scientific(v, _) if !v.is_finite() => {
                object.push_str("null")
            }
            Value::Word(w) => object.push_str(&json_string(w)),
            Value::Names(names) => {
                let names: Vec<String> = names.iter().map(|n| json_string(n)).collect();
                let _ = write!(object, "[{}]", names.join(","));
            }
            Value::Numbers(values, decimals) => {
                let values: Vec<String> = values
                    .iter()
                    .map(|v| match v.is_finite() {
                        true => format!("{v:.decimals$e}"),
                        false => "null".into(),
                    })
                    .collect();
                let _ = write!(object, "[{}]", values.join(","));
            }
            number => push_csv(&mut object, number),
        }
    }
    object.push('}');
    object
}

fn json_string(text: &str) -> String {
    serde_json::Value::from(text).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::records::{CalibrationRecord, Record, Sample};

    /// Both formats hold the same fields in the same order, and the JSON is valid.
    #[test]
    fn csv_and_json_agree() {
        let mut record = CalibrationRecord {
            unobservable: 1 << 1 | 1 << 20,
            model: 2,
            ..CalibrationRecord::default()
        };
        record.std_b = [1e-4, 2e-4, 3e-4];
        let fields = record.fields();
        let header = csv_header(&fields);
        let row = csv_row(&fields);
        assert_eq!(header.split(',').count(), row.split(',').count());
        let json: serde_json::Value = serde_json::from_str(&json_object(&fields)).unwrap();
        let object = json.as_object().unwrap();
        assert_eq!(object.len(), header.split(',').count());
        assert_eq!(json["model"], "full");
        assert_eq!(json["unobservable"], serde_json::json!(["T_xy", "b_z"]));
        assert_eq!(json["std_b_z"].as_f64(), Some(3e-4));
        assert_eq!(
            json["g"].as_f64(),
            Some(crate::calib::model::STANDARD_GRAVITY)
        );
        assert!(row.contains(",T_xy b_z,none,"), "{row}");
        assert_eq!(json["thermal"], "none");
        // No rest had a temperature: the range is unknown, null rather than NaN.
        assert_eq!(json["temp_low"], serde_json::Value::Null);

        let sample = Sample::new(1.5, [0.1, 0.2, 9.8]);
        let json: serde_json::Value = serde_json::from_str(&json_object(&sample.fields())).unwrap();
        assert_eq!(json["temp"], serde_json::Value::Null);
        assert_eq!(json["az"].as_f64(), Some(9.8));
        assert!(csv_header(&sample.fields()).starts_with("t,ax,ay,az,"));
    }
}
