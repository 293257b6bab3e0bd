//! A policy's input/output contract: which observation keys carry which view slot and
//! the state, the real state and action widths, and how states and actions are
//! normalized. Training from a dataset writes it next to the checkpoint
//! (`policy_io.json`); `robofl serve` announces it and applies it to every request.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::suite::{ACTION_DIM, STATE_DIM};

/// The contract file beside a checkpoint trained on a dataset.
pub const POLICY_IO_FILE: &str = "policy_io.json";

#[derive(Debug, thiserror::Error)]
pub enum PolicyIoError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: not a policy I/O contract: {message}")]
    Format { file: PathBuf, message: String },
}

/// Per-dimension normalization (LeRobot's conventions).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalization {
    /// `(x − mean) / (std + ε)`.
    #[default]
    MeanStd,
    /// `2 (x − min) / (max − min + ε) − 1`, into `[−1, 1]`.
    MinMax,
    /// Values as recorded.
    Identity,
}

/// LeRobot's ε in both normalizations.
pub const NORM_EPS: f32 = 1e-8;

/// Statistics of one feature, per dimension.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl FeatureStats {
    /// Statistics of `rows` (population std, as LeRobot computes it).
    pub fn of(rows: &[Vec<f32>]) -> Self {
        let d = rows.first().map_or(0, Vec::len);
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0f64; d];
        let (mut min, mut max) = (vec![f32::INFINITY; d], vec![f32::NEG_INFINITY; d]);
        for r in rows {
            for i in 0..d {
                mean[i] += r[i] as f64 / n;
                min[i] = min[i].min(r[i]);
                max[i] = max[i].max(r[i]);
            }
        }
        let mut var = vec![0f64; d];
        for r in rows {
            for i in 0..d {
                var[i] += (r[i] as f64 - mean[i]).powi(2) / n;
            }
        }
        FeatureStats {
            mean: mean.iter().map(|&v| v as f32).collect(),
            std: var.iter().map(|v| v.sqrt() as f32).collect(),
            min,
            max,
        }
    }

    pub fn dims(&self) -> usize {
        self.mean.len()
    }
}

impl Normalization {
    pub fn normalize(self, x: &[f32], s: &FeatureStats) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| match self {
                Normalization::MeanStd => (v - s.mean[i]) / (s.std[i] + NORM_EPS),
                Normalization::MinMax => 2.0 * (v - s.min[i]) / (s.max[i] - s.min[i] + NORM_EPS) - 1.0,
                Normalization::Identity => v,
            })
            .collect()
    }

    pub fn unnormalize(self, x: &[f32], s: &FeatureStats) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| match self {
                Normalization::MeanStd => v * (s.std[i] + NORM_EPS) + s.mean[i],
                Normalization::MinMax => (v + 1.0) / 2.0 * (s.max[i] - s.min[i] + NORM_EPS) + s.min[i],
                Normalization::Identity => v,
            })
            .collect()
    }
}

/// Absolute actions, or actions relative to the current state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    #[default]
    Absolute,
    /// `a[i] − s[i]` for the leading `delta_dims` dimensions (openpi's `DeltaActions`).
    Delta,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyIo {
    /// Where the policy's data came from (`builtin`, or the dataset path).
    pub source: String,
    /// Observation key of each view slot (`None`: masked slot).
    pub image_keys: Vec<Option<String>>,
    /// Square side of every image the model sees.
    pub image_size: usize,
    pub state_key: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub prompt_key: String,
    pub normalization: Normalization,
    /// Statistics the state is normalized with (empty for `Identity`).
    pub state_stats: FeatureStats,
    /// Statistics of the actions the model predicts (after the delta transform).
    pub action_stats: FeatureStats,
    pub action_mode: ActionMode,
    /// Leading action dimensions that are relative to the state under `Delta`.
    pub delta_dims: usize,
}

impl PolicyIo {
    /// The built-in suite's contract: raw state and actions, views by camera name.
    pub fn builtin(image_size: usize, views: &[Option<crate::suite::View>]) -> Self {
        let key = |v: &crate::suite::View| match v {
            crate::suite::View::Top => "observation/images/top".to_string(),
            crate::suite::View::Wrist => "observation/images/wrist".to_string(),
        };
        PolicyIo {
            source: "builtin".into(),
            image_keys: views.iter().map(|v| v.as_ref().map(key)).collect(),
            image_size,
            state_key: "observation/state".into(),
            state_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            prompt_key: "prompt".into(),
            normalization: Normalization::Identity,
            state_stats: FeatureStats::default(),
            action_stats: FeatureStats::default(),
            action_mode: ActionMode::Absolute,
            delta_dims: 0,
        }
    }

    pub fn normalize_state(&self, state: &[f32]) -> Vec<f32> {
        self.normalization.normalize(state, &self.state_stats)
    }

    /// From what the model predicts (normalized, maybe relative) to what the robot runs.
    pub fn action_to_robot(&self, predicted: &[f32], raw_state: &[f32]) -> Vec<f32> {
        let mut a = self.normalization.unnormalize(predicted, &self.action_stats);
        if self.action_mode == ActionMode::Delta {
            for i in 0..self.delta_dims.min(a.len()).min(raw_state.len()) {
                a[i] += raw_state[i];
            }
        }
        a
    }

    /// From a recorded action to the model's training target.
    pub fn action_to_model(&self, action: &[f32], raw_state: &[f32]) -> Vec<f32> {
        let relative = self.relative(action, raw_state);
        self.normalization.normalize(&relative, &self.action_stats)
    }

    /// The delta transform alone (identity under `Absolute`).
    pub fn relative(&self, action: &[f32], raw_state: &[f32]) -> Vec<f32> {
        let mut a = action.to_vec();
        if self.action_mode == ActionMode::Delta {
            for i in 0..self.delta_dims.min(a.len()).min(raw_state.len()) {
                a[i] -= raw_state[i];
            }
        }
        a
    }
}

impl PolicyIo {
    /// Write `dir/policy_io.json`.
    pub fn save(&self, dir: &Path) -> Result<(), PolicyIoError> {
        let file = dir.join(POLICY_IO_FILE);
        let text = serde_json::to_string_pretty(self).expect("a policy contract serializes");
        crate::atomic_file::write_atomically(&file, text.as_bytes())
            .map_err(|source| PolicyIoError::Io { file, source })
    }

    /// `dir/policy_io.json`, or `None` where there is none (a built-in-suite checkpoint).
    pub fn load(dir: &Path) -> Result<Option<Self>, PolicyIoError> {
        let file = dir.join(POLICY_IO_FILE);
        match std::fs::read_to_string(&file) {
            Ok(text) => serde_json::from_str(&text)
                .map(Some)
                .map_err(|e| PolicyIoError::Format { file, message: e.to_string() }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(PolicyIoError::Io { file, source }),
        }
    }
}

/// `policy_io.json` beside a checkpoint trained on a dataset; nothing for the built-in
/// suite, whose contract is the default.
pub fn save_policy_io(dir: &Path, io: Option<&PolicyIo>) -> Result<(), PolicyIoError> {
    io.map_or(Ok(()), |io| io.save(dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalizations_invert_and_match_hand_values() {
        let s = FeatureStats {
            mean: vec![1.0, -2.0],
            std: vec![2.0, 0.5],
            min: vec![0.0, -4.0],
            max: vec![4.0, 0.0],
        };
        let x = [3.0f32, -1.0];
        let m = Normalization::MeanStd.normalize(&x, &s);
        assert!((m[0] - 1.0).abs() < 1e-6 && (m[1] - 2.0).abs() < 1e-6, "{m:?}");
        let mm = Normalization::MinMax.normalize(&x, &s);
        assert!((mm[0] - 0.5).abs() < 1e-6 && (mm[1] - 0.5).abs() < 1e-6, "{mm:?}");
        for n in [Normalization::MeanStd, Normalization::MinMax, Normalization::Identity] {
            let back = n.unnormalize(&n.normalize(&x, &s), &s);
            assert!(back.iter().zip(&x).all(|(a, b)| (a - b).abs() < 1e-5), "{n:?}: {back:?}");
        }
    }

    #[test]
    fn stats_are_population_moments() {
        let s = FeatureStats::of(&[vec![1.0, 0.0], vec![3.0, 0.0]]);
        assert_eq!(s.mean, vec![2.0, 0.0]);
        assert_eq!(s.std, vec![1.0, 0.0]);
        assert_eq!((s.min[0], s.max[0]), (1.0, 3.0));
    }

    #[test]
    fn delta_actions_round_trip_through_the_robot_frame() {
        let mut io = PolicyIo::builtin(8, &[]);
        io.action_mode = ActionMode::Delta;
        io.delta_dims = 2;
        io.normalization = Normalization::MeanStd;
        io.action_stats =
            FeatureStats { mean: vec![0.5; 3], std: vec![2.0; 3], min: vec![0.0; 3], max: vec![1.0; 3] };
        let (state, action) = ([1.0f32, 2.0, 3.0], [1.5f32, 1.0, 0.25]);
        assert_eq!(io.relative(&action, &state), vec![0.5, -1.0, 0.25]);
        let back = io.action_to_robot(&io.action_to_model(&action, &state), &state);
        assert!(back.iter().zip(&action).all(|(a, b)| (a - b).abs() < 1e-6), "{back:?}");
    }
}
