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
}
