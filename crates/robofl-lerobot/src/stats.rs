//! Normalization statistics: `meta/stats.json`, or v2.1's per-episode
//! `meta/episodes_stats.jsonl` pooled into dataset statistics.

use std::collections::BTreeMap;
use std::path::Path;

use robofl_data::io::FeatureStats;

use crate::LeRobotError;

pub(crate) fn stats_from_json(
    file: &Path,
    value: &serde_json::Value,
) -> Result<BTreeMap<String, FeatureStats>, LeRobotError> {
    let obj = value
        .as_object()
        .ok_or_else(|| LeRobotError::Json { file: file.into(), message: "stats must be an object".into() })?;
    let mut out = BTreeMap::new();
    for (key, s) in obj {
        let get = |name: &str| -> Result<Vec<f32>, LeRobotError> {
            let v =
                s.get(name).ok_or_else(|| LeRobotError::field(file, format!("{key}.{name}"), "missing"))?;
            flatten_numbers(v)
                .ok_or_else(|| LeRobotError::field(file, format!("{key}.{name}"), "not numeric"))
        };
        if s.get("mean").is_none() {
            continue;
        }
        out.insert(
            key.clone(),
            FeatureStats { mean: get("mean")?, std: get("std")?, min: get("min")?, max: get("max")? },
        );
    }
    Ok(out)
}

pub(crate) fn flatten_numbers(v: &serde_json::Value) -> Option<Vec<f32>> {
    match v {
        serde_json::Value::Number(n) => Some(vec![n.as_f64()? as f32]),
        serde_json::Value::Array(a) => {
            let mut out = Vec::new();
            for x in a {
                out.extend(flatten_numbers(x)?);
            }
            Some(out)
        }
        _ => None,
    }
}

/// Pool per-episode statistics (counts as weights; the variance of the union).
pub(crate) fn aggregate_stats(
    episodes: &[(f64, BTreeMap<String, FeatureStats>)],
) -> BTreeMap<String, FeatureStats> {
    let mut out = BTreeMap::new();
    let Some((_, first)) = episodes.first() else { return out };
    for key in first.keys() {
        let parts: Vec<(f64, &FeatureStats)> =
            episodes.iter().filter_map(|(n, m)| m.get(key).map(|s| (*n, s))).collect();
        let d = parts[0].1.dims();
        let total: f64 = parts.iter().map(|(n, _)| n).sum();
        let mut mean = vec![0f64; d];
        for (n, s) in &parts {
            for (acc, m) in mean.iter_mut().zip(&s.mean) {
                *acc += n * *m as f64 / total;
            }
        }
        let mut var = vec![0f64; d];
        for (n, s) in &parts {
            for i in 0..d.min(s.dims()) {
                let (m, sd) = (s.mean[i] as f64, s.std[i] as f64);
                var[i] += n * (sd * sd + (m - mean[i]).powi(2)) / total;
            }
        }
        let fold = |pick: fn(&FeatureStats) -> &Vec<f32>, f: fn(f32, f32) -> f32| -> Vec<f32> {
            (0..d).map(|i| parts.iter().map(|(_, s)| pick(s)[i]).reduce(f).unwrap_or(0.0)).collect()
        };
        out.insert(
            key.clone(),
            FeatureStats {
                mean: mean.iter().map(|&v| v as f32).collect(),
                std: var.iter().map(|v| v.sqrt() as f32).collect(),
                min: fold(|s| &s.min, f32::min),
                max: fold(|s| &s.max, f32::max),
            },
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooled_stats_equal_stats_of_the_union() {
        let a = vec![vec![1.0f32], vec![3.0]];
        let b = vec![vec![10.0f32], vec![20.0], vec![30.0]];
        let union: Vec<Vec<f32>> = a.iter().chain(&b).cloned().collect();
        let per = |rows: &Vec<Vec<f32>>| {
            (rows.len() as f64, [("x".to_string(), FeatureStats::of(rows))].into_iter().collect())
        };
        let pooled = aggregate_stats(&[per(&a), per(&b)]);
        let want = FeatureStats::of(&union);
        assert!((pooled["x"].mean[0] - want.mean[0]).abs() < 1e-5);
        assert!((pooled["x"].std[0] - want.std[0]).abs() < 1e-4);
        assert_eq!((pooled["x"].min[0], pooled["x"].max[0]), (1.0, 30.0));
    }
}
