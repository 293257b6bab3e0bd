//! A LeRobot dataset's metadata: features, tasks, episodes and statistics. Its frames are
//! read by [`crate::frames`].
//!
//! | | v3.0 | v2.1 |
//! |---|---|---|
//! | frames | `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`, many episodes per file | `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`, one per episode |
//! | episodes | `meta/episodes/chunk-*/file-*.parquet` (`episode_index`, `tasks`, `length`, `data/chunk_index`, `data/file_index`) | `meta/episodes.jsonl` (`episode_index`, `tasks`, `length`) |
//! | tasks | `meta/tasks.parquet` (task string as the pandas index, `task_index`) | `meta/tasks.jsonl` (`task_index`, `task`) |
//! | stats | `meta/stats.json` | `meta/stats.json` if present, else `meta/episodes_stats.jsonl` aggregated |

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use robofl_data::io::FeatureStats;
use serde::Deserialize;

use crate::stats::{aggregate_stats, flatten_numbers, stats_from_json};
use crate::table::{cell, read_rows, Value};
use crate::LeRobotError;

/// Dtypes robofl reads; anything else in `info.json` is refused by name.
pub const KNOWN_DTYPES: &str = "float32, float64, int64, int32, bool, string, image, video";

#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Option<serde_json::Value>,
    /// Video features: lerobot's `video.codec`, `video.pix_fmt`, `video.fps`, … as recorded.
    #[serde(default)]
    pub info: Option<serde_json::Value>,
}

/// More values per frame than any camera or robot records: a shape past it is damage.
pub const MAX_FEATURE_VALUES: usize = 1 << 28;

impl Feature {
    /// Values per frame: the product of the shape (checked when the dataset is opened).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_image(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }

    /// (height, width, channels) of an image feature, from its shape and axis names.
    pub fn image_hwc(&self) -> Option<(usize, usize, usize)> {
        if self.shape.len() != 3 {
            return None;
        }
        let names: Vec<String> = match &self.names {
            Some(serde_json::Value::Array(a)) => {
                a.iter().filter_map(|v| v.as_str().map(str::to_string)).collect()
            }
            _ => Vec::new(),
        };
        let channels_first = names.first().is_some_and(|n| n.starts_with('c'))
            || (names.is_empty() && self.shape[0] <= 4 && self.shape[2] > 4);
        let s = &self.shape;
        Some(if channels_first { (s[1], s[2], s[0]) } else { (s[0], s[1], s[2]) })
    }
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct DatasetInfo {
    pub codebase_version: String,
    pub fps: f64,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    pub chunks_size: usize,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub features: BTreeMap<String, Feature>,
}

/// Dataset layout generation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    V21,
    V30,
}

#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeMeta {
    pub index: usize,
    pub tasks: Vec<String>,
    pub length: usize,
    /// Data file holding the episode's frames, relative to the dataset root.
    pub data_file: String,
    /// Per video feature, where the episode's frames are (empty without video features).
    pub videos: BTreeMap<String, VideoSegment>,
}

/// Where one episode's frames of one camera lie: a file and the time its first frame is
/// shown in it (v3.0 packs episodes one after another; v2.1 files hold one episode, 0).
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSegment {
    /// Relative to the dataset root.
    pub file: String,
    pub from_timestamp: f64,
}

pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    pub version: Version,
    /// task_index → task string (the instruction).
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeMeta>,
    pub stats: BTreeMap<String, FeatureStats>,
}

fn read_json<T: serde::de::DeserializeOwned>(file: &Path) -> Result<T, LeRobotError> {
    let text =
        std::fs::read_to_string(file).map_err(|source| LeRobotError::Io { file: file.into(), source })?;
    serde_json::from_str(&text).map_err(|e| LeRobotError::Json { file: file.into(), message: e.to_string() })
}

fn read_jsonl(file: &Path) -> Result<Vec<serde_json::Value>, LeRobotError> {
    let text =
        std::fs::read_to_string(file).map_err(|source| LeRobotError::Io { file: file.into(), source })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| LeRobotError::Json {
                file: file.into(),
                message: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

/// Fill `{name:0Nd}` / `{name}` placeholders of a LeRobot path template (`field` of
/// `info.json`) with numbers and strings. A string that would leave the dataset
/// (a separator-free path component is all a feature key may be) is refused.
pub fn format_path(
    template: &str,
    values: &[(&str, u64)],
    strings: &[(&str, &str)],
    file: &Path,
    field: &str,
) -> Result<String, LeRobotError> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').ok_or_else(|| {
            LeRobotError::field(file, field, format!("unterminated placeholder in '{template}'"))
        })? + open;
        let spec = &rest[open + 1..close];
        let (name, format) = spec.split_once(':').unwrap_or((spec, ""));
        if let Some((_, text)) = strings.iter().find(|(n, _)| *n == name) {
            if text.contains(['/', '\\']) || *text == ".." || text.is_empty() {
                return Err(LeRobotError::field(file, field, format!("'{text}' cannot name a folder")));
            }
            out.push_str(text);
        } else {
            let value = values.iter().find(|(n, _)| *n == name).map(|(_, v)| *v).ok_or_else(|| {
                LeRobotError::field(file, field, format!("unknown placeholder '{{{name}}}' in '{template}'"))
            })?;
            let width: usize = format.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
            out.push_str(&format!("{value:0width$}"));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

impl LeRobotDataset {
    /// Read the metadata of the dataset at `root` (frames are read per episode).
    pub fn open(root: &Path) -> Result<Self, LeRobotError> {
        let info_file = root.join("meta/info.json");
        let info: DatasetInfo = read_json(&info_file)?;
        let version = match info.codebase_version.as_str() {
            "v3.0" => Version::V30,
            "v2.1" => Version::V21,
            other => return Err(LeRobotError::Version { file: info_file, found: other.to_string() }),
        };
        for (key, f) in &info.features {
            let known = ["float32", "float64", "int64", "int32", "bool", "string", "image", "video"];
            if !known.contains(&f.dtype.as_str()) {
                return Err(LeRobotError::UnknownDtype {
                    file: info_file.clone(),
                    feature: key.clone(),
                    dtype: f.dtype.clone(),
                    known: KNOWN_DTYPES,
                });
            }
            let values = f.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
            if values.is_none_or(|n| n > MAX_FEATURE_VALUES) {
                return Err(LeRobotError::field(
                    &info_file,
                    format!("features.{key}.shape"),
                    format!("{:?} holds more than {MAX_FEATURE_VALUES} values per frame", f.shape),
                ));
            }
            if f.is_image() && f.image_hwc().is_none() {
                return Err(LeRobotError::field(
                    &info_file,
                    format!("features.{key}.shape"),
                    format!("an image needs 3 axes, found {:?}", f.shape),
                ));
            }
        }
        if info.chunks_size == 0 {
            return Err(LeRobotError::field(&info_file, "chunks_size", "must be at least 1"));
        }
        let video_keys: Vec<&str> =
            info.features.iter().filter(|(_, f)| f.dtype == "video").map(|(k, _)| k.as_str()).collect();
        if !video_keys.is_empty() && info.video_path.is_none() {
            return Err(LeRobotError::field(
                &info_file,
                "video_path",
                format!("missing, but features {} are stored as video", video_keys.join(", ")),
            ));
        }
        let (tasks, episodes) = match version {
            Version::V30 => {
                (Self::tasks_v30(root)?, Self::episodes_v30(root, &info, &info_file, &video_keys)?)
            }
            Version::V21 => {
                (Self::tasks_v21(root)?, Self::episodes_v21(root, &info, &info_file, &video_keys)?)
            }
        };
        let stats_file = root.join("meta/stats.json");
        let stats = if stats_file.exists() {
            stats_from_json(&stats_file, &read_json(&stats_file)?)?
        } else if version == Version::V21 {
            let file = root.join("meta/episodes_stats.jsonl");
            let mut per_episode = Vec::new();
            for line in read_jsonl(&file)? {
                let s = line.get("stats").ok_or_else(|| LeRobotError::field(&file, "stats", "missing"))?;
                let stats = stats_from_json(&file, s)?;
                let count = s
                    .as_object()
                    .and_then(|o| o.values().find_map(|v| v.get("count")))
                    .and_then(flatten_numbers)
                    .and_then(|c| c.first().copied())
                    .unwrap_or(1.0) as f64;
                per_episode.push((count, stats));
            }
            aggregate_stats(&per_episode)
        } else {
            return Err(LeRobotError::Io {
                file: stats_file,
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "normalization statistics are missing",
                ),
            });
        };
        Ok(LeRobotDataset { root: root.to_path_buf(), info, version, tasks, episodes, stats })
    }

    fn tasks_v30(root: &Path) -> Result<Vec<String>, LeRobotError> {
        let file = root.join("meta/tasks.parquet");
        let (columns, rows) = read_rows(&file, None)?;
        // pandas writes the task string as the index column; newer writers may name it.
        let text_column = ["task", "__index_level_0__"]
            .into_iter()
            .find(|c| columns.iter().any(|x| x == c))
            .ok_or_else(|| LeRobotError::field(&file, "task", "no task string column"))?;
        Self::task_table(
            &file,
            rows.iter().map(|r| (r.get("task_index").cloned(), r.get(text_column).cloned())),
        )
    }

    fn tasks_v21(root: &Path) -> Result<Vec<String>, LeRobotError> {
        let file = root.join("meta/tasks.jsonl");
        let lines = read_jsonl(&file)?;
        let rows = lines.iter().map(|l| {
            (
                l.get("task_index").and_then(|v| v.as_i64()).map(Value::Int),
                l.get("task").and_then(|v| v.as_str()).map(|s| Value::Str(s.into())),
            )
        });
        Self::task_table(&file, rows)
    }

    fn task_table(
        file: &Path,
        rows: impl Iterator<Item = (Option<Value>, Option<Value>)>,
    ) -> Result<Vec<String>, LeRobotError> {
        let mut by_index = BTreeMap::new();
        for (index, text) in rows {
            let index = index
                .and_then(|v| v.as_i64())
                .ok_or_else(|| LeRobotError::field(file, "task_index", "missing or not an integer"))?;
            let text = text
                .and_then(|v| v.as_str().map(str::to_string))
                .ok_or_else(|| LeRobotError::field(file, "task", "missing or not a string"))?;
            by_index.insert(index as usize, text);
        }
        if by_index.keys().copied().ne(0..by_index.len()) {
            return Err(LeRobotError::field(file, "task_index", "indices are not 0..n"));
        }
        Ok(by_index.into_values().collect())
    }

    fn episodes_v30(
        root: &Path,
        info: &DatasetInfo,
        info_file: &Path,
        video_keys: &[&str],
    ) -> Result<Vec<EpisodeMeta>, LeRobotError> {
        let dir = root.join("meta/episodes");
        let mut files = Vec::new();
        let chunks =
            std::fs::read_dir(&dir).map_err(|source| LeRobotError::Io { file: dir.clone(), source })?;
        for chunk in chunks.flatten() {
            for f in std::fs::read_dir(chunk.path()).into_iter().flatten().flatten() {
                if f.path().extension().is_some_and(|e| e == "parquet") {
                    files.push(f.path());
                }
            }
        }
        files.sort();
        let mut wanted: Vec<String> =
            ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index"]
                .map(String::from)
                .to_vec();
        for key in video_keys {
            for column in ["chunk_index", "file_index", "from_timestamp"] {
                wanted.push(format!("videos/{key}/{column}"));
            }
        }
        let wanted: Vec<&str> = wanted.iter().map(String::as_str).collect();
        let mut out = Vec::new();
        for file in files {
            let (present, rows) = read_rows(&file, Some(&wanted))?;
            if let Some(missing) = wanted.iter().find(|c| !present.iter().any(|p| p == *c)) {
                return Err(LeRobotError::field(&file, *missing, "column is missing"));
            }
            for r in &rows {
                let int = |c: &str| -> Result<usize, LeRobotError> {
                    cell(&file, r, c)?
                        .as_i64()
                        .map(|v| v as usize)
                        .ok_or_else(|| LeRobotError::field(&file, c, "not an integer"))
                };
                let tasks = cell(&file, r, "tasks")?
                    .as_str_vec()
                    .ok_or_else(|| LeRobotError::field(&file, "tasks", "not a list of strings"))?;
                let (chunk, data_file) = (int("data/chunk_index")?, int("data/file_index")?);
                let mut videos = BTreeMap::new();
                for key in video_keys {
                    let column = |c: &str| format!("videos/{key}/{c}");
                    let from = cell(&file, r, &column("from_timestamp"))?
                        .as_f64()
                        .filter(|t| t.is_finite() && *t >= 0.0)
                        .ok_or_else(|| {
                            LeRobotError::field(&file, column("from_timestamp"), "not a non-negative number")
                        })?;
                    let template = info.video_path.as_deref().expect("checked when opening");
                    let path = format_path(
                        template,
                        &[
                            ("chunk_index", int(&column("chunk_index"))? as u64),
                            ("file_index", int(&column("file_index"))? as u64),
                        ],
                        &[("video_key", key)],
                        info_file,
                        "video_path",
                    )?;
                    videos.insert(key.to_string(), VideoSegment { file: path, from_timestamp: from });
                }
                out.push(EpisodeMeta {
                    index: int("episode_index")?,
                    tasks,
                    length: int("length")?,
                    data_file: format!("data/chunk-{chunk:03}/file-{data_file:03}.parquet"),
                    videos,
                });
            }
        }
        Self::check_episodes(&dir, out)
    }

    fn episodes_v21(
        root: &Path,
        info: &DatasetInfo,
        info_file: &Path,
        video_keys: &[&str],
    ) -> Result<Vec<EpisodeMeta>, LeRobotError> {
        let file = root.join("meta/episodes.jsonl");
        let mut out = Vec::new();
        for l in read_jsonl(&file)? {
            let index = l
                .get("episode_index")
                .and_then(|v| v.as_u64())
                .ok_or_else(|| LeRobotError::field(&file, "episode_index", "missing or not an integer"))?;
            let length = l
                .get("length")
                .and_then(|v| v.as_u64())
                .ok_or_else(|| LeRobotError::field(&file, "length", "missing or not an integer"))?;
            let tasks = l
                .get("tasks")
                .and_then(|v| v.as_array())
                .and_then(|a| a.iter().map(|t| t.as_str().map(str::to_string)).collect::<Option<Vec<_>>>())
                .ok_or_else(|| LeRobotError::field(&file, "tasks", "missing or not a list of strings"))?;
            let chunk = index / info.chunks_size as u64;
            let numbers = [("episode_chunk", chunk), ("episode_index", index)];
            let data_file = format_path(&info.data_path, &numbers, &[], info_file, "data_path")?;
            let mut videos = BTreeMap::new();
            for key in video_keys {
                let template = info.video_path.as_deref().expect("checked when opening");
                let file = format_path(template, &numbers, &[("video_key", key)], info_file, "video_path")?;
                videos.insert(key.to_string(), VideoSegment { file, from_timestamp: 0.0 });
            }
            out.push(EpisodeMeta {
                index: index as usize,
                tasks,
                length: length as usize,
                data_file,
                videos,
            });
        }
        Self::check_episodes(&file, out)
    }

    fn check_episodes(file: &Path, mut episodes: Vec<EpisodeMeta>) -> Result<Vec<EpisodeMeta>, LeRobotError> {
        episodes.sort_by_key(|e| e.index);
        if episodes.is_empty() {
            return Err(LeRobotError::Invalid {
                file: file.into(),
                message: "the dataset has no episodes".into(),
            });
        }
        if let Some(w) = episodes.windows(2).find(|w| w[0].index == w[1].index) {
            return Err(LeRobotError::field(
                file,
                "episode_index",
                format!("episode {} appears twice", w[0].index),
            ));
        }
        Ok(episodes)
    }

    pub fn feature(&self, key: &str) -> Result<&Feature, LeRobotError> {
        self.info.features.get(key).ok_or_else(|| {
            LeRobotError::field(
                self.root.join("meta/info.json"),
                format!("features.{key}"),
                format!(
                    "no such feature (the dataset has: {})",
                    self.info.features.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_fill_zero_padded_placeholders() {
        let f = Path::new("info.json");
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            format_path(t, &[("episode_chunk", 1), ("episode_index", 1042)], &[], f, "data_path").unwrap(),
            "data/chunk-001/episode_001042.parquet"
        );
        let err = format_path("x/{nope}.parquet", &[], &[], f, "data_path").unwrap_err().to_string();
        assert!(err.contains("nope") && err.contains("info.json") && err.contains("data_path"), "{err}");
        let v = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
        let cam = [("video_key", "observation.images.top")];
        assert_eq!(
            format_path(v, &[("chunk_index", 0), ("file_index", 7)], &cam, f, "video_path").unwrap(),
            "videos/observation.images.top/chunk-000/file-007.mp4"
        );
        let escape = format_path(
            v,
            &[("chunk_index", 0), ("file_index", 0)],
            &[("video_key", "../x")],
            f,
            "video_path",
        );
        assert!(escape.unwrap_err().to_string().contains("video_path"));
    }
}
