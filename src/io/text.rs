//! Values quoted in error messages: on one line and of a readable length, whatever the input.

/// The longest quoted value, in characters; longer ones end in `…`.
pub const QUOTE_MAX: usize = 60;

/// `value` as quoted in an error: control characters escaped, cut to [`QUOTE_MAX`].
pub fn quoted(value: &str) -> String {
    let mut out = String::new();
    for (count, c) in value.chars().enumerate() {
        if count == QUOTE_MAX {
            out.push('…');
            break;
        }
        match c.is_control() {
            true => out.extend(c.escape_default()),
            false => out.push(c),
        }
    }
    out
}

/// The longest error line printed; a longer one keeps its start (file, line, key) and its end
/// (the last reason).
const ERROR_LINE_MAX: usize = 1000;

/// An error and its causes as the one line `main` prints: each reason once (a message that
/// already quotes its source, as `"{path}: cannot open: {source}"` does, is not followed by
/// the source again), control characters escaped, the length bounded.
pub fn error_line(error: &anyhow::Error) -> String {
    let mut line = error.to_string();
    for cause in error.chain().skip(1) {
        let reason = cause.to_string();
        if !line.contains(&reason) {
            line.push_str(": ");
            line.push_str(&reason);
        }
    }
    let line: String = line
        .chars()
        .map(|c| match c.is_control() {
            true => c.escape_default().to_string(),
            false => c.to_string(),
        })
        .collect();
    let count = line.chars().count();
    if count <= ERROR_LINE_MAX {
        return line;
    }
    let head: String = line.chars().take(ERROR_LINE_MAX * 2 / 3).collect();
    let tail: String = line.chars().skip(count - ERROR_LINE_MAX / 3).collect();
    format!("{head} … {tail}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_values_are_cut_and_newlines_escaped() {
        assert_eq!(quoted("a\nb"), "a\\nb");
        let long = "x".repeat(10_000);
        let q = quoted(&long);
        assert_eq!(q.chars().count(), QUOTE_MAX + 1);
        assert!(q.ends_with('…'));
    }

    #[test]
    fn each_reason_appears_once() {
        let source = std::io::Error::from_raw_os_error(libc::ENOENT);
        let e = crate::io::csv::CsvError::Open {
            path: "x.csv".into(),
            source,
        };
        assert_eq!(
            error_line(&anyhow::Error::new(e)),
            "x.csv: cannot open: No such file or directory (os error 2)"
        );
        let e = anyhow::Error::new(std::io::Error::from_raw_os_error(libc::ENOTTY))
            .context("/dev/ttyS0: not a serial port");
        assert_eq!(
            error_line(&e),
            "/dev/ttyS0: not a serial port: Inappropriate ioctl for device (os error 25)"
        );
        let long = anyhow::anyhow!("{}", "y".repeat(100_000));
        assert!(error_line(&long).chars().count() < ERROR_LINE_MAX + 10);
    }
}
