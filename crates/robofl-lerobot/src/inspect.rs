//! What `robofl dataset info` and `robofl dataset frames` show: a dataset's summary, and
//! an episode's camera frames written as PNG exactly as the reader hands them to the
//! sampler (before resizing), with a JSON index.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::frames::EpisodeFrames;
use crate::meta::{LeRobotDataset, Version};
use crate::video::VideoStream;
use crate::LeRobotError;

#[derive(Debug, Serialize)]
pub struct DatasetSummary {
    pub root: String,
    pub codebase_version: String,
    pub robot_type: Option<String>,
    pub fps: f64,
    pub episodes: usize,
    pub frames: usize,
    pub tasks: Vec<TaskSummary>,
    pub features: Vec<FeatureSummary>,
}

#[derive(Debug, Serialize)]
pub struct TaskSummary {
    pub index: usize,
    pub task: String,
    pub episodes: usize,
}

#[derive(Debug, Serialize)]
pub struct FeatureSummary {
    pub key: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Video features: codec and pixel format as `info.json` records them, and the codec
    /// string of the first episode's file as its container says.
    pub codec: Option<String>,
    pub pix_fmt: Option<String>,
    pub stream: Option<String>,
}

impl LeRobotDataset {
    /// The dataset at a glance. Opens the first episode's file of every video feature
    /// (its index only), so a missing or foreign video shows here.
    pub fn summary(&self) -> Result<DatasetSummary, LeRobotError> {
        let mut features = Vec::new();
        for (key, f) in &self.info.features {
            let field = |name: &str| {
                f.info.as_ref().and_then(|i| i.get(name)).and_then(|v| v.as_str()).map(str::to_string)
            };
            let stream = match (f.dtype.as_str(), self.episodes.first().and_then(|e| e.videos.get(key))) {
                ("video", Some(segment)) => {
                    let stream = VideoStream::open(&self.root.join(&segment.file)).map_err(|e| {
                        LeRobotError::Video { file: e.file, feature: key.clone(), message: e.message }
                    })?;
                    Some(format!(
                        "{}, {} frames of {}×{}",
                        stream.codec_string,
                        stream.frames(),
                        stream.height,
                        stream.width
                    ))
                }
                _ => None,
            };
            features.push(FeatureSummary {
                key: key.clone(),
                dtype: f.dtype.clone(),
                shape: f.shape.clone(),
                codec: field("video.codec"),
                pix_fmt: field("video.pix_fmt"),
                stream,
            });
        }
        let tasks = self
            .tasks
            .iter()
            .enumerate()
            .map(|(index, task)| TaskSummary {
                index,
                task: task.clone(),
                episodes: self.episodes.iter().filter(|e| e.tasks.contains(task)).count(),
            })
            .collect();
        Ok(DatasetSummary {
            root: self.root.display().to_string(),
            codebase_version: match self.version {
                Version::V30 => "v3.0".into(),
                Version::V21 => "v2.1".into(),
            },
            robot_type: self.info.robot_type.clone(),
            fps: self.info.fps,
            episodes: self.episodes.len(),
            frames: self.episodes.iter().map(|e| e.length).sum(),
            tasks,
            features,
        })
    }

    /// Write frames `frames` (default: all) of episode `episode` of the camera features
    /// `features` (default: all) as `out/<feature>/frame_<index>.png` plus `out/index.json`.
    /// Everything is decoded before anything is written; the folder appears whole (built
    /// beside `out`, then renamed) or not at all, and an existing non-empty `out` is
    /// refused.
    pub fn export_frames(
        &self,
        episode: usize,
        frames: Option<Range<usize>>,
        features: &[String],
        tolerance_s: f64,
        out: &Path,
    ) -> Result<Vec<ExportedFrame>, LeRobotError> {
        let position =
            self.episodes.binary_search_by_key(&episode, |e| e.index).map_err(|_| LeRobotError::Invalid {
                file: self.root.join("meta"),
                message: format!(
                    "--episode {episode}: no such episode (the dataset has {} episodes, indices {}..={})",
                    self.episodes.len(),
                    self.episodes[0].index,
                    self.episodes[self.episodes.len() - 1].index
                ),
            })?;
        let length = self.episodes[position].length;
        let range = frames.unwrap_or(0..length);
        if range.start >= range.end || range.end > length {
            return Err(LeRobotError::Invalid {
                file: self.root.join("meta"),
                message: format!(
                    "--frames {}..{}: episode {episode} has frames 0..{length}",
                    range.start, range.end
                ),
            });
        }
        let cameras: Vec<String> = if features.is_empty() {
            self.info.features.iter().filter(|(_, f)| f.is_image()).map(|(k, _)| k.clone()).collect()
        } else {
            for key in features {
                if !self.feature(key)?.is_image() {
                    return Err(LeRobotError::field(
                        self.root.join("meta/info.json"),
                        format!("features.{key}"),
                        "is not an image or video feature",
                    ));
                }
            }
            features.to_vec()
        };
        if cameras.is_empty() {
            return Err(LeRobotError::Invalid {
                file: self.root.join("meta/info.json"),
                message: "the dataset has no image or video features".into(),
            });
        }
        check_output(out)?;
        let keys: Vec<&str> = cameras.iter().map(String::as_str).collect();
        let all = self.read_episodes(&[position], &[], &keys)?.remove(0);
        let selected = select_frames(&all, range.clone());
        let mut decoded = BTreeMap::new();
        for key in &cameras {
            let images =
                self.decode_view(std::slice::from_ref(&selected), key, tolerance_s, |img| img)?.remove(0);
            decoded.insert(key.clone(), images);
        }
        // Encode everything before the first byte goes to disk.
        let mut files: Vec<(PathBuf, Vec<u8>)> = Vec::new();
        let mut index = Vec::new();
        for (key, images) in &decoded {
            for (i, img) in images.iter().enumerate() {
                let frame = selected.frame_index[i];
                let relative = PathBuf::from(key).join(format!("frame_{frame:06}.png"));
                let mut png = Vec::new();
                img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).map_err(|e| {
                    LeRobotError::Invalid { file: out.join(&relative), message: format!("PNG encoding: {e}") }
                })?;
                files.push((relative.clone(), png));
                index.push(ExportedFrame {
                    episode,
                    frame,
                    timestamp: selected.timestamp[i],
                    feature: key.clone(),
                    file: relative.display().to_string(),
                    height: img.height() as usize,
                    width: img.width() as usize,
                });
            }
        }
        let json = serde_json::to_vec_pretty(&index).expect("plain data");
        files.push((PathBuf::from("index.json"), json));
        write_folder(out, &files)?;
        Ok(index)
    }
}

/// One written frame, as `index.json` lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExportedFrame {
    pub episode: usize,
    /// The frame's `frame_index` within its episode.
    pub frame: usize,
    /// Seconds from the episode's start (the `timestamp` column).
    pub timestamp: f64,
    pub feature: String,
    /// Relative to the output folder.
    pub file: String,
    pub height: usize,
    pub width: usize,
}

fn select_frames(all: &EpisodeFrames, range: Range<usize>) -> EpisodeFrames {
    EpisodeFrames {
        episode: all.episode,
        frame_index: all.frame_index[range.clone()].to_vec(),
        task_index: all.task_index[range.clone()].to_vec(),
        timestamp: all.timestamp[range.clone()].to_vec(),
        index: all.index[range.clone()].to_vec(),
        vectors: all.vectors.iter().map(|(k, v)| (k.clone(), v[range.clone()].to_vec())).collect(),
        images: all.images.iter().map(|(k, v)| (k.clone(), v[range.clone()].to_vec())).collect(),
    }
}

fn check_output(out: &Path) -> Result<(), LeRobotError> {
    match std::fs::read_dir(out).map(|mut entries| entries.next().is_some()) {
        Ok(true) => Err(LeRobotError::Invalid {
            file: out.into(),
            message: "exists and is not empty; refusing to write frames into it".into(),
        }),
        Ok(false) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(LeRobotError::Io { file: out.into(), source: e }),
    }
}

/// The folder `out` holding `files`, or nothing: built in a sibling, then renamed.
fn write_folder(out: &Path, files: &[(PathBuf, Vec<u8>)]) -> Result<(), LeRobotError> {
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = out
        .file_name()
        .ok_or_else(|| LeRobotError::Invalid { file: out.into(), message: "is not a folder name".into() })?;
    let mut staging = name.to_owned();
    staging.push(format!(".tmp-{}", std::process::id()));
    let staging = parent.join(staging);
    let io = |file: &Path, source| LeRobotError::Io { file: file.into(), source };
    let result = (|| {
        std::fs::create_dir_all(&staging).map_err(|e| io(&staging, e))?;
        for (relative, bytes) in files {
            let file = staging.join(relative);
            if let Some(dir) = file.parent() {
                std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
            }
            std::fs::write(&file, bytes).map_err(|e| io(&file, e))?;
        }
        // An empty folder of that name may stand in the way; rename replaces it.
        std::fs::rename(&staging, out).map_err(|e| io(out, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    result
}
