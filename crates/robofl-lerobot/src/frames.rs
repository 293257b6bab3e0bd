//! An episode's raw frames: the parquet rows of its data file(s), columns as recorded.

use std::collections::BTreeMap;
use std::path::Path;

use crate::meta::LeRobotDataset;
use crate::table::{cell, read_rows, Value};
use crate::LeRobotError;

/// The frames of one episode, columns as read (before any normalization).
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFrames {
    pub episode: usize,
    pub frame_index: Vec<usize>,
    pub task_index: Vec<usize>,
    /// Seconds from the episode's start.
    pub timestamp: Vec<f64>,
    /// Frame index over the whole dataset.
    pub index: Vec<usize>,
    /// Numeric features by key, one vector per frame.
    pub vectors: BTreeMap<String, Vec<Vec<f32>>>,
    /// Image features stored in parquet, by key: one encoded image (PNG/JPEG bytes) per
    /// frame. Video features are not here: [`LeRobotDataset::decode_view`] decodes both.
    pub images: BTreeMap<String, Vec<Vec<u8>>>,
}

impl LeRobotDataset {
    /// Read the frames of every episode in `episodes` (indices into [`Self::episodes`]),
    /// with the numeric features `vectors` and the encoded bytes of the parquet image
    /// features among `images` (video features are checked here and decoded by
    /// [`Self::decode_view`]). Each data file is read once.
    pub fn read_episodes(
        &self,
        episodes: &[usize],
        vectors: &[&str],
        images: &[&str],
    ) -> Result<Vec<EpisodeFrames>, LeRobotError> {
        let info_file = self.root.join("meta/info.json");
        for key in images {
            let f = self.feature(key)?;
            if !f.is_image() {
                return Err(LeRobotError::field(
                    &info_file,
                    format!("features.{key}"),
                    format!("is '{}', not an image", f.dtype),
                ));
            }
        }
        for key in vectors {
            let f = self.feature(key)?;
            if !matches!(f.dtype.as_str(), "float32" | "float64" | "int64" | "int32" | "bool") {
                return Err(LeRobotError::field(
                    &info_file,
                    format!("features.{key}"),
                    format!("is '{}', not numeric", f.dtype),
                ));
            }
        }
        let mut by_file: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for &e in episodes {
            by_file.entry(self.episodes[e].data_file.as_str()).or_default().push(e);
        }
        let images: Vec<&str> =
            images.iter().copied().filter(|k| self.info.features[*k].dtype == "image").collect();
        let images = images.as_slice();
        let mut columns: Vec<&str> = vec!["episode_index", "frame_index", "task_index", "timestamp", "index"];
        columns.extend(vectors);
        columns.extend(images);
        let mut out: BTreeMap<usize, EpisodeFrames> = BTreeMap::new();
        for (relative, members) in by_file {
            let file = self.root.join(relative);
            let (present, rows) = read_rows(&file, Some(&columns))?;
            if let Some(missing) = columns.iter().find(|c| !present.iter().any(|p| p == *c)) {
                return Err(LeRobotError::field(&file, *missing, "column is missing"));
            }
            for &e in &members {
                let meta = &self.episodes[e];
                let mut frames = EpisodeFrames {
                    episode: meta.index,
                    frame_index: Vec::new(),
                    task_index: Vec::new(),
                    timestamp: Vec::new(),
                    index: Vec::new(),
                    vectors: vectors.iter().map(|k| (k.to_string(), Vec::new())).collect(),
                    images: images.iter().map(|k| (k.to_string(), Vec::new())).collect(),
                };
                for r in rows
                    .iter()
                    .filter(|r| r.get("episode_index").and_then(Value::as_i64) == Some(meta.index as i64))
                {
                    let int = |c: &str| -> Result<usize, LeRobotError> {
                        cell(&file, r, c)?
                            .as_i64()
                            .map(|v| v as usize)
                            .ok_or_else(|| LeRobotError::field(&file, c, "not an integer"))
                    };
                    frames.frame_index.push(int("frame_index")?);
                    frames.task_index.push(int("task_index")?);
                    frames.index.push(int("index")?);
                    frames.timestamp.push(
                        cell(&file, r, "timestamp")?
                            .as_f64()
                            .ok_or_else(|| LeRobotError::field(&file, "timestamp", "not a number"))?,
                    );
                    for key in vectors {
                        let expected = self.info.features[*key].numel();
                        let v = cell(&file, r, key)?
                            .as_f32_vec()
                            .ok_or_else(|| LeRobotError::field(&file, *key, "not a numeric vector"))?;
                        if v.len() != expected {
                            return Err(LeRobotError::field(
                                &file,
                                *key,
                                format!(
                                    "episode {} frame {}: {} values, info.json says shape {:?}",
                                    meta.index,
                                    frames.frame_index.len() - 1,
                                    v.len(),
                                    self.info.features[*key].shape
                                ),
                            ));
                        }
                        frames.vectors.get_mut(*key).expect("initialised").push(v);
                    }
                    for key in images {
                        let bytes = self.image_bytes(&file, r, key)?;
                        frames.images.get_mut(*key).expect("initialised").push(bytes);
                    }
                }
                if frames.frame_index.len() != meta.length {
                    return Err(LeRobotError::field(
                        &file,
                        "episode_index",
                        format!(
                            "episode {} has {} frames here, its metadata says {}",
                            meta.index,
                            frames.frame_index.len(),
                            meta.length
                        ),
                    ));
                }
                if let Some(task) = frames.task_index.iter().find(|&&t| t >= self.tasks.len()) {
                    return Err(LeRobotError::field(
                        &file,
                        "task_index",
                        format!("task {task} is not in the task table"),
                    ));
                }
                out.insert(e, frames);
            }
        }
        Ok(episodes.iter().map(|e| out.remove(e).expect("every episode was read")).collect())
    }

    /// Encoded bytes of an image cell: `{bytes, path}` (bytes embedded, or a file relative
    /// to the dataset root).
    fn image_bytes(
        &self,
        file: &Path,
        row: &BTreeMap<String, Value>,
        key: &str,
    ) -> Result<Vec<u8>, LeRobotError> {
        match cell(file, row, key)? {
            Value::Struct(s) => match (s.get("bytes"), s.get("path")) {
                (Some(Value::Bytes(b)), _) if !b.is_empty() => Ok(b.clone()),
                (_, Some(Value::Str(p))) => {
                    let path = self.root.join(p);
                    std::fs::read(&path).map_err(|source| LeRobotError::Io { file: path, source })
                }
                _ => Err(LeRobotError::field(file, key, "image cell has neither bytes nor a path")),
            },
            Value::Bytes(b) => Ok(b.clone()),
            _ => Err(LeRobotError::field(file, key, "not an image cell ({bytes, path})")),
        }
    }
}
