//! One-line messages for TOML errors: `FILE:LINE: message (key)`.

use std::path::Path;

/// The 1-based line of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

/// Formats a toml deserialisation error as a single line naming the file and line.
pub fn one_line(path: &Path, text: &str, error: &toml::de::Error) -> String {
    let message = error.message().trim().replace('\n', " ");
    match error.span() {
        Some(span) => format!(
            "{}:{}: {message}",
            path.display(),
            line_of(text, span.start)
        ),
        None => format!("{}: {message}", path.display()),
    }
}
