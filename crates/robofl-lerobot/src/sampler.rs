//! From a LeRobot dataset to what the model trains on: each episode becomes a
//! [`Demonstration`] with recorded frames (images decoded and resized to the model's view
//! size in view-slot order, states normalized, actions made relative and normalized as
//! configured); the frame sampler ([`robofl_data::FrameSpec`]) then cuts history, action
//! chunks and padding masks from it exactly as for the built-in suite.

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use image::RgbImage;
use robofl_data::frames::{EpisodeFrames, RecordedFrames};
use robofl_data::io::{ActionMode, FeatureStats, Normalization, PolicyIo};
use robofl_data::{Demonstration, FrameSpec};
use serde::{Deserialize, Serialize};

use crate::meta::LeRobotDataset;
use crate::LeRobotError;

/// The `[dataset]` section of a config, or `--dataset` flags.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetConfig {
    /// Dataset root (the folder holding `meta/` and `data/`).
    pub path: String,
    /// Image feature for each of the model's view slots, `masked` for an empty slot;
    /// empty: the dataset's image features in `info.json` order.
    pub views: Vec<String>,
    /// State feature.
    pub state: String,
    /// Action feature.
    pub action: String,
    pub normalization: Normalization,
    pub actions: ActionMode,
    /// Leading action dimensions made relative to the state under `actions = "delta"`
    /// (0: as many as both widths allow).
    pub delta_dims: usize,
    /// Video frames: how far (seconds) the nearest frame may lie from the requested
    /// timestamp (lerobot's `tolerance_s`).
    pub tolerance_s: f64,
    /// Bound on the decoded, resized frames held for training (MiB); loading more is
    /// refused before anything is decoded.
    pub frame_memory_mib: usize,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            path: String::new(),
            views: Vec::new(),
            state: "observation.state".into(),
            action: "action".into(),
            normalization: Normalization::MeanStd,
            actions: ActionMode::Absolute,
            delta_dims: 0,
            tolerance_s: crate::views::DEFAULT_TOLERANCE_S,
            frame_memory_mib: 8192,
        }
    }
}

impl DatasetConfig {
    /// Values that make no sense whatever the dataset; the message names the key.
    pub fn check(&self) -> Result<(), String> {
        if !(self.tolerance_s.is_finite() && self.tolerance_s > 0.0 && self.tolerance_s < 1.0) {
            return Err(format!(
                "tolerance_s: {} is not a tolerance in seconds (0 < tolerance_s < 1)",
                self.tolerance_s
            ));
        }
        Ok(())
    }
}

/// Demonstrations of the selected tasks, the dataset's task table and the contract a
/// policy trained on them serves under.
pub struct LoadedDataset {
    pub demonstrations: Vec<Demonstration>,
    /// task_index → task string; [`Demonstration::task`] indexes it.
    pub tasks: Vec<String>,
    pub io: PolicyIo,
}

/// An openpi-style observation key for a LeRobot feature (`observation.images.top` →
/// `observation/images/top`).
pub fn observation_key(feature: &str) -> String {
    feature.replace('.', "/")
}

/// Fit a recorded frame into `size × size` (aspect kept, black padding: openpi's
/// `resize_with_pad`).
pub fn fit_view(img: &RgbImage, size: usize) -> Vec<u8> {
    resize_with_pad(img, size).into_raw()
}

fn resize_with_pad(img: &RgbImage, size: usize) -> RgbImage {
    let (w, h) = (img.width(), img.height());
    if w as usize == size && h as usize == size {
        return img.clone();
    }
    let scale = size as f64 / w.max(h) as f64;
    let (nw, nh) = (((w as f64 * scale).round() as u32).max(1), ((h as f64 * scale).round() as u32).max(1));
    let resized = image::imageops::resize(img, nw, nh, FilterType::Triangle);
    let mut out = RgbImage::new(size as u32, size as u32);
    let (x0, y0) = ((size as u32 - nw) / 2, (size as u32 - nh) / 2);
    image::imageops::overlay(&mut out, &resized, x0 as i64, y0 as i64);
    out
}

/// Load the episodes whose task is in `tasks` (all if `None`) for a model laid out as
/// `spec`.
pub fn load_demonstrations(
    config: &DatasetConfig,
    spec: &FrameSpec,
    tasks: Option<&[String]>,
) -> Result<LoadedDataset, LeRobotError> {
    let root = PathBuf::from(&config.path);
    let dataset = LeRobotDataset::open(&root)?;
    load_from(&dataset, config, spec, tasks)
}

pub fn load_from(
    dataset: &LeRobotDataset,
    config: &DatasetConfig,
    spec: &FrameSpec,
    tasks: Option<&[String]>,
) -> Result<LoadedDataset, LeRobotError> {
    let info_file = dataset.root.join("meta/info.json");
    config.check().map_err(|message| LeRobotError::Config { message })?;
    let views = view_slots(dataset, config, spec, &info_file)?;
    let state_feature = dataset.feature(&config.state)?;
    let action_feature = dataset.feature(&config.action)?;
    let state_dim = state_feature.numel();
    let action_dim = action_feature.numel();
    let delta_dims = match config.actions {
        ActionMode::Absolute => 0,
        ActionMode::Delta if config.delta_dims == 0 => action_dim.min(state_dim),
        ActionMode::Delta if config.delta_dims > action_dim.min(state_dim) => {
            return Err(LeRobotError::field(
                &info_file,
                "delta_dims",
                format!(
                    "{} exceeds the action ({action_dim}) or state ({state_dim}) width",
                    config.delta_dims
                ),
            ))
        }
        ActionMode::Delta => config.delta_dims,
    };
    // Which episodes: those of the selected tasks.
    let selected: Vec<usize> = match tasks {
        None => (0..dataset.episodes.len()).collect(),
        Some(names) => {
            for name in names {
                if !dataset.tasks.iter().any(|t| t == name) {
                    return Err(LeRobotError::Invalid {
                        file: dataset.root.join("meta"),
                        message: format!("task '{name}' is not in the dataset's task table"),
                    });
                }
            }
            (0..dataset.episodes.len())
                .filter(|&e| dataset.episodes[e].tasks.iter().any(|t| names.contains(t)))
                .collect()
        }
    };
    let stats = |key: &str| -> Result<FeatureStats, LeRobotError> {
        dataset.stats.get(key).cloned().ok_or_else(|| {
            LeRobotError::field(dataset.root.join("meta/stats.json"), key, "no statistics for this feature")
        })
    };
    let identity = config.normalization == Normalization::Identity;
    let state_stats = if identity { FeatureStats::default() } else { stats(&config.state)? };
    let mut io = PolicyIo {
        source: config.path.clone(),
        image_keys: views.iter().map(|v| v.as_ref().map(|k| observation_key(k))).collect(),
        image_size: spec.image_size,
        state_key: observation_key(&config.state),
        state_dim,
        action_dim,
        prompt_key: "prompt".into(),
        normalization: config.normalization,
        state_stats,
        action_stats: FeatureStats::default(),
        action_mode: config.actions,
        delta_dims,
    };
    if !identity {
        io.action_stats = match config.actions {
            ActionMode::Absolute => stats(&config.action)?,
            // The dataset's statistics describe absolute actions: measure the relative
            // ones over every episode (not just this silo's, so that every client and the
            // server normalize alike).
            ActionMode::Delta => {
                let all: Vec<usize> = (0..dataset.episodes.len()).collect();
                let frames = dataset.read_episodes(&all, &[&config.state, &config.action], &[])?;
                let relative: Vec<Vec<f32>> = frames
                    .iter()
                    .flat_map(|f| {
                        f.vectors[&config.action]
                            .iter()
                            .zip(&f.vectors[&config.state])
                            .map(|(a, s)| io.relative(a, s))
                    })
                    .collect();
                FeatureStats::of(&relative)
            }
        };
    }
    let image_keys: Vec<&str> = views.iter().flatten().map(String::as_str).collect();
    let frame_count: usize = selected.iter().map(|&e| dataset.episodes[e].length).sum();
    let frame_bytes =
        (frame_count as u128) * (image_keys.len() as u128) * (spec.image_size as u128).pow(2) * 3;
    if frame_bytes > (config.frame_memory_mib as u128) << 20 {
        // A setting, not the dataset, is at fault: named as the setting.
        return Err(LeRobotError::Config {
            message: format!(
                "frame_memory_mib = {}: {frame_count} frames × {} views of {} at {size}×{size} need {} MiB \
                 of decoded frames (select fewer tasks or raise the bound)",
                config.frame_memory_mib,
                image_keys.len(),
                dataset.root.display(),
                frame_bytes >> 20,
                size = spec.image_size,
            ),
        });
    }
    let frames = dataset.read_episodes(&selected, &[&config.state, &config.action], &image_keys)?;
    // Each view decoded once for the whole run, resized as it is decoded.
    let mut decoded_views: Vec<Option<Vec<Vec<Vec<u8>>>>> = Vec::with_capacity(views.len());
    for key in &views {
        decoded_views.push(match key {
            None => None,
            Some(k) => Some(
                dataset.decode_view(&frames, k, config.tolerance_s, |img| fit_view(&img, spec.image_size))?,
            ),
        });
    }
    let mut demonstrations = Vec::with_capacity(frames.len());
    for (i, (f, &e)) in frames.iter().zip(&selected).enumerate() {
        let meta = &dataset.episodes[e];
        let states = &f.vectors[&config.state];
        let actions: Vec<Vec<f32>> =
            f.vectors[&config.action].iter().zip(states).map(|(a, s)| io.action_to_model(a, s)).collect();
        let slot_images: Vec<Option<Vec<Vec<u8>>>> = decoded_views
            .iter_mut()
            .map(|view| view.as_mut().map(|episodes| std::mem::take(&mut episodes[i])))
            .collect();
        let task = f.task_index.first().copied().unwrap_or(0);
        demonstrations.push(Demonstration {
            task,
            seed: meta.index as u64,
            instruction: dataset.tasks[task].clone(),
            frames: EpisodeFrames::Recorded(RecordedFrames {
                views: slot_images,
                states: states.iter().map(|s| io.normalize_state(s)).collect(),
            }),
            actions,
            // LeRobot keeps what was recorded; success is not part of the format.
            succeeded: true,
        });
    }
    Ok(LoadedDataset { demonstrations, tasks: dataset.tasks.clone(), io })
}

/// The image feature of every model view slot.
fn view_slots(
    dataset: &LeRobotDataset,
    config: &DatasetConfig,
    spec: &FrameSpec,
    info_file: &Path,
) -> Result<Vec<Option<String>>, LeRobotError> {
    let slots = spec.views.len();
    let named: Vec<Option<String>> = if config.views.is_empty() {
        let mut images: Vec<String> =
            dataset.info.features.iter().filter(|(_, f)| f.is_image()).map(|(k, _)| k.clone()).collect();
        images.truncate(slots);
        (0..slots).map(|i| images.get(i).cloned()).collect()
    } else {
        if config.views.len() != slots {
            return Err(LeRobotError::field(
                info_file,
                "views",
                format!("{} views configured, the model has {slots} view slots", config.views.len()),
            ));
        }
        config.views.iter().map(|v| (v != "masked").then(|| v.clone())).collect()
    };
    // A slot the model masks stays masked whatever the dataset holds.
    Ok(named.into_iter().zip(&spec.views).map(|(n, v)| v.and(n)).collect())
}
