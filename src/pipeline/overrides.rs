//! `--set STAGE.KEY=VALUE`: the value is read as TOML (`3`, `0.5`, `true`, `"text"`,
//! `[1, 2]`), and anything that is not valid TOML is taken as a plain string, so
//! `--set source.path=data/run.csv` needs no quotes.

use std::str::FromStr;

use super::{Keys, Origin};

/// One `--set` from the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// The text as given, for error messages.
    pub text: String,
    pub stage: String,
    /// The key, possibly dotted into a table (`inputs.samples`).
    pub key: Vec<String>,
    pub value: toml::Value,
}

impl FromStr for Override {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let (lhs, rhs) = text
            .split_once('=')
            .ok_or_else(|| format!("--set {text}: expected STAGE.KEY=VALUE"))?;
        let mut path = lhs.trim().split('.').map(str::to_string);
        let stage = path.next().unwrap_or_default();
        let key: Vec<String> = path.collect();
        if stage.is_empty() || key.is_empty() || key.iter().any(String::is_empty) {
            return Err(format!("--set {text}: expected STAGE.KEY=VALUE"));
        }
        let rhs = rhs.trim();
        let value = match toml::from_str::<toml::Table>(&format!("v = {rhs}")) {
            Ok(mut t) => t.remove("v"),
            Err(_) => None,
        };
        if value.is_none() && too_large(rhs) {
            return Err(format!(
                "--set {text}: `{}` is too large for an integer (64 bits: at most {}); quote it (\"...\") for a string",
                crate::io::text::quoted(rhs),
                i64::MAX
            ));
        }
        let value = value.unwrap_or_else(|| toml::Value::String(rhs.to_string()));
        Ok(Override {
            text: text.to_string(),
            stage,
            key,
            value,
        })
    }
}

/// Whether `text` is an integer, in TOML's spelling, that 64 bits cannot hold (rather than a
/// plain string such as a file name).
fn too_large(text: &str) -> bool {
    let digits = text.strip_prefix(['+', '-']).unwrap_or(text);
    !digits.is_empty()
        && !digits.starts_with('0')
        && digits.chars().all(|c| c.is_ascii_digit() || c == '_')
        && !digits.starts_with('_')
        && text.replace('_', "").parse::<i64>().is_err()
}

/// Applies an override to a stage's keys.
pub(super) fn apply(keys: &mut Keys, o: &Override) -> Result<(), String> {
    let origin = Origin::Set(o.text.clone());
    let (first, rest) = o.key.split_first().expect("key is never empty");
    if rest.is_empty() {
        keys.insert(first.clone(), (o.value.clone(), origin));
        return Ok(());
    }
    let entry = keys
        .entry(first.clone())
        .or_insert_with(|| (toml::Value::Table(toml::Table::new()), origin.clone()));
    entry.1 = origin;
    let mut table = match &mut entry.0 {
        toml::Value::Table(t) => t,
        _ => return Err(format!("`{first}` is not a table")),
    };
    let (last, middle) = rest.split_last().expect("rest is not empty");
    for part in middle {
        table = match table
            .entry(part.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        {
            toml::Value::Table(t) => t,
            _ => return Err(format!("`{part}` is not a table")),
        };
    }
    table.insert(last.clone(), o.value.clone());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_toml_or_plain_strings() {
        let o: Override = "source.seed=7".parse().unwrap();
        assert_eq!(
            (o.stage.as_str(), o.key.clone()),
            ("source", vec!["seed".to_string()])
        );
        assert_eq!(o.value, toml::Value::Integer(7));
        let o: Override = "source.path=data/run.csv".parse().unwrap();
        assert_eq!(o.value, toml::Value::String("data/run.csv".into()));
        let o: Override = "correct.inputs.calibration=rls".parse().unwrap();
        assert_eq!(o.key, vec!["inputs".to_string(), "calibration".to_string()]);
        assert!("source=3".parse::<Override>().is_err());
        assert!("source.seed".parse::<Override>().is_err());
        let err = "source.seed=99999999999999999999"
            .parse::<Override>()
            .unwrap_err();
        assert!(err.contains("is too large for an integer"), "{err}");
        let o: Override = "source.path=0099999999999999999999".parse().unwrap();
        assert!(o.value.is_str());
    }
}
