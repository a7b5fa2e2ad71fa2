//! Files and wire formats: CSV, calibration, network and noise files, serial lines and frames.

pub mod allan_file;
pub mod atomic;
pub mod calibration_file;
pub mod csv;
pub mod fields;
pub mod frame;
pub mod kalibr;
pub mod line;
pub mod paths;
pub mod references;
pub mod serial;
pub mod slot_file;
pub mod streamed;
pub mod text;
pub mod toml_error;

/// `text` kept to one line: a value quoted from a file may hold a newline or another control
/// character, which is shown escaped.
pub fn one_line(text: &str) -> String {
    text.chars()
        .map(|c| match c.is_control() {
            true => c.escape_default().to_string(),
            false => c.to_string(),
        })
        .collect()
}
