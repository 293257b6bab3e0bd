//! TOML files read as plain data, with errors in one line: `line L: what is wrong`.

/// Parse `text` as `T`; a failure says where in one line (toml's own message spans
/// several, with a drawing of the offending line).
pub fn from_str<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
    toml::from_str(text).map_err(|e: toml::de::Error| {
        let message = e.message().trim().replace('\n', " ");
        match e.span() {
            Some(span) => {
                let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
                format!("line {line}: {message}")
            }
            None => message,
        }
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

    #[test]
    fn errors_are_one_line_with_the_line_number() {
        let err = super::from_str::<Two>("a = 1\nb = 2\n").unwrap_err();
        assert!(!err.contains('\n') && err.starts_with("line 2: "), "{err}");
        let err = super::from_str::<Two>("a = 1\n").unwrap_err();
        assert!(!err.contains('\n') && err.contains("`b`"), "{err}");
        assert!(super::from_str::<Two>("a = 1\nb = \"x\"\n").is_ok());
    }
}
