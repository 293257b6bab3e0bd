//! Parsers for flags whose meaningful range is narrower than their type's: clap refuses
//! a bad value before any work starts, naming the flag and the range.

/// A count of at least 1 (steps, episodes, batch sizes, rounds, ranks, experts).
pub fn at_least_one(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A count from 1 to `max`.
fn between_one_and(s: &str, max: usize) -> Result<usize, String> {
    match at_least_one(s)? {
        n if n > max => Err(format!("must be at most {max}")),
        n => Ok(n),
    }
}

/// Episodes per task, recorded or evaluated ([`robofl_run::limits::MAX_EPISODES_PER_TASK`]).
pub fn episodes(s: &str) -> Result<usize, String> {
    between_one_and(s, robofl_run::limits::MAX_EPISODES_PER_TASK)
}

/// Samples per training batch ([`robofl_run::limits::MAX_BATCH_SIZE`]).
pub fn batch_size(s: &str) -> Result<usize, String> {
    between_one_and(s, robofl_run::limits::MAX_BATCH_SIZE)
}

/// Experts of one routed module ([`robofl_run::limits::MAX_EXPERTS`]).
pub fn experts(s: &str) -> Result<usize, String> {
    between_one_and(s, robofl_run::limits::MAX_EXPERTS)
}

/// A finite number greater than 0 (learning rates).
pub fn positive_f64(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e: std::num::ParseFloatError| e.to_string())?;
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err("must be finite and greater than 0".into())
    }
}

/// A finite number greater than 0 (LoRA α).
pub fn positive_f32(s: &str) -> Result<f32, String> {
    positive_f64(s).map(|v| v as f32).and_then(|v| if v > 0.0 { Ok(v) } else { Err("too small".into()) })
}

/// A finite number of at least 0 (action noise).
pub fn non_negative_f32(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e: std::num::ParseFloatError| e.to_string())?;
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err("must be finite and at least 0".into())
    }
}

/// A probability in `[0, 1)` (dropout).
pub fn dropout(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|e: std::num::ParseFloatError| e.to_string())?;
    if (0.0..1.0).contains(&v) {
        Ok(v)
    } else {
        Err("must be in [0, 1)".into())
    }
}

/// A video frame tolerance in seconds: 0 < t < 1.
pub fn tolerance_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(t) if t.is_finite() && t > 0.0 && t < 1.0 => Ok(t),
        _ => Err(format!("'{text}' is not a tolerance in seconds (0 < t < 1)")),
    }
}

/// `--methods a,b`: method names, comma-separated (empty items skipped), each named in
/// the error if it is not one.
pub fn methods(spec: &str) -> anyhow::Result<Vec<robofl_federation::method::Method>> {
    use anyhow::Context;
    spec.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().with_context(|| "--methods".to_string()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_parser_refuses_what_makes_no_sense() {
        assert_eq!(at_least_one("3"), Ok(3));
        assert!(at_least_one("0").is_err() && at_least_one("-1").is_err() && at_least_one("x").is_err());
        assert_eq!(episodes("10000"), Ok(10_000));
        assert_eq!(episodes("10001"), Err("must be at most 10000".into()));
        assert!(
            batch_size("0").is_err() && batch_size("4097").is_err() && batch_size("1000000000000").is_err()
        );
        assert_eq!(batch_size("4096"), Ok(4096));
        assert!(experts("257").is_err() && experts("0").is_err());
        assert_eq!(experts("256"), Ok(256));
        for bad in ["0", "-1e-3", "nan", "inf", "-inf", "lr"] {
            assert!(positive_f64(bad).is_err(), "{bad}");
            assert!(positive_f32(bad).is_err(), "{bad}");
        }
        assert!(positive_f32("1e-60").is_err(), "underflows to 0 as f32");
        assert_eq!(positive_f64("1e-4"), Ok(1e-4));
        assert!(non_negative_f32("-0.1").is_err() && non_negative_f32("nan").is_err());
        assert_eq!(non_negative_f32("0"), Ok(0.0));
        assert!(dropout("1").is_err() && dropout("-0.01").is_err() && dropout("nan").is_err());
        assert_eq!(dropout("0.05"), Ok(0.05));
    }
}
