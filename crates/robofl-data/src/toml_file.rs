//! TOML files read as plain data, with errors in one line: `line L (section.key): what is
//! wrong`.

/// Parse `text` as `T`; a failure says where in one line (toml's own message spans
/// several, with a drawing of the offending line).
pub fn from_str<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
    toml::from_str(text).map_err(|e: toml::de::Error| {
        let message = e.message().trim().replace('\n', " ");
        match e.span() {
            Some(span) => {
                let before = &text[..span.start.min(text.len())];
                let line = before.matches('\n').count() + 1;
                match key_at(text, line) {
                    Some(key) => format!("line {line} ({key}): {message}"),
                    None => format!("line {line}: {message}"),
                }
            }
            None => message,
        }
    })
}

/// `section.key` (or `key` at the top level) of a `key = value` line, 1-based.
fn key_at(text: &str, line: usize) -> Option<String> {
    let lines: Vec<&str> = text.lines().collect();
    let (key, _) = lines.get(line.checked_sub(1)?)?.split_once('=')?;
    let key = key.trim();
    if key.is_empty() || key.starts_with('[') || key.starts_with('#') {
        return None;
    }
    let section = lines[..line - 1].iter().rev().map(|l| l.trim()).find(|l| l.starts_with('['));
    Some(match section {
        Some(header) => format!("{}.{key}", header.trim_matches(|c| c == '[' || c == ']').trim()),
        None => key.to_string(),
    })
}

#[cfg(test)]
mod tests {
    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Two {
        a: usize,
        b: String,
    }

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Nested {
        inner: Two,
    }

    #[test]
    fn errors_are_one_line_with_the_line_number() {
        let err = super::from_str::<Two>("a = 1\nb = 2\n").unwrap_err();
        assert!(!err.contains('\n') && err.starts_with("line 2 (b): "), "{err}");
        let err = super::from_str::<Nested>("[inner]\na = -1\nb = \"x\"\n").unwrap_err();
        assert!(err.starts_with("line 2 (inner.a): "), "{err}");
        let err = super::from_str::<Two>("a = 1\n").unwrap_err();
        assert!(!err.contains('\n') && err.contains("`b`"), "{err}");
        assert!(super::from_str::<Two>("a = 1\nb = \"x\"\n").is_ok());
    }
}
