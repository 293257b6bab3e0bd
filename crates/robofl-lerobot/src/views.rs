//! Camera frames of episodes as RGB images, whatever the dataset stores: parquet images
//! are decoded from their bytes; video frames are looked up as lerobot does (the
//! episode's `from_timestamp` in its file plus the frame's `timestamp`, nearest frame
//! within `tolerance_s`) and decoded once each, a file at a time.

use std::collections::BTreeMap;

use image::RgbImage;

use crate::frames::EpisodeFrames;
use crate::meta::LeRobotDataset;
use crate::video::{decode_many, DecodeJob, VideoError, VideoStream};
use crate::LeRobotError;

/// lerobot's default `tolerance_s` (`LeRobotDataset(..., tolerance_s=1e-4)`).
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;

fn video_error(feature: &str, e: VideoError) -> LeRobotError {
    LeRobotError::Video { file: e.file, feature: feature.to_string(), message: e.message }
}

impl LeRobotDataset {
    /// Every frame of feature `key` in `frames` (as [`Self::read_episodes`] returned
    /// them), as recorded (RGB at the feature's size), passed through `map` — resizing
    /// there keeps only the resized frames in memory. `out[i][t]` is frame `t` of
    /// `frames[i]`.
    pub fn decode_view<T: Clone>(
        &self,
        frames: &[EpisodeFrames],
        key: &str,
        tolerance_s: f64,
        mut map: impl FnMut(RgbImage) -> T,
    ) -> Result<Vec<Vec<T>>, LeRobotError> {
        let feature = self.feature(key)?;
        let (height, width, _) = feature.image_hwc().ok_or_else(|| {
            LeRobotError::field(
                self.root.join("meta/info.json"),
                format!("features.{key}"),
                "is not an image",
            )
        })?;
        if feature.dtype == "image" {
            return frames
                .iter()
                .map(|f| {
                    let data_file = self.root.join(&self.episode_meta(f.episode)?.data_file);
                    let encoded = f
                        .images
                        .get(key)
                        .ok_or_else(|| LeRobotError::field(&data_file, key, "image column was not read"))?;
                    encoded
                        .iter()
                        .map(|bytes| {
                            let img = image::load_from_memory(bytes)
                                .map_err(|e| {
                                    LeRobotError::field(&data_file, key, format!("undecodable image: {e}"))
                                })?
                                .to_rgb8();
                            let (w, h) = (img.width() as usize, img.height() as usize);
                            if (h, w) != (height, width) {
                                return Err(LeRobotError::field(
                                    &data_file,
                                    key,
                                    format!("image is {h}×{w}, info.json says {height}×{width}"),
                                ));
                            }
                            Ok(map(img))
                        })
                        .collect()
                })
                .collect();
        }
        // Video: which frame of which file each requested frame is.
        let mut by_file: BTreeMap<&str, Vec<(usize, usize, f64, f64)>> = BTreeMap::new();
        for (slot, f) in frames.iter().enumerate() {
            let meta = self.episode_meta(f.episode)?;
            let segment = meta.videos.get(key).ok_or_else(|| {
                LeRobotError::field(
                    self.root.join("meta/episodes"),
                    format!("videos/{key}"),
                    format!("episode {} has no video location", f.episode),
                )
            })?;
            for (t, &ts) in f.timestamp.iter().enumerate() {
                by_file.entry(segment.file.as_str()).or_default().push((slot, t, segment.from_timestamp, ts));
            }
        }
        let mut out: Vec<Vec<Option<T>>> = frames.iter().map(|f| vec![None; f.timestamp.len()]).collect();
        // Every file's index first, so that bad timestamps are found before any decoding.
        let mut streams = Vec::with_capacity(by_file.len());
        let mut targets: Vec<BTreeMap<usize, Vec<(usize, usize)>>> = Vec::with_capacity(by_file.len());
        for (relative, requests) in by_file {
            let path = self.root.join(relative);
            let stream = VideoStream::open(&path).map_err(|e| video_error(key, e))?;
            if (stream.height, stream.width) != (height, width) {
                return Err(LeRobotError::Video {
                    file: path,
                    feature: key.into(),
                    message: format!(
                        "frames are {}×{}, info.json says {height}×{width}",
                        stream.height, stream.width
                    ),
                });
            }
            let mut wanted: BTreeMap<usize, Vec<(usize, usize)>> = BTreeMap::new();
            for (slot, t, from, ts) in requests {
                let query = from + ts;
                let frame = stream.lookup(query, tolerance_s).map_err(|nearest| LeRobotError::Video {
                    file: path.clone(),
                    feature: key.into(),
                    message: format!(
                        "episode {} frame {t}: no frame at t = {query:.6} s (from_timestamp {from} + timestamp \
                         {ts}); the nearest is at {nearest:.6} s, {:.6} s away, past tolerance_s = {tolerance_s} \
                         (the video has {} frames, {:.6}–{:.6} s)",
                        frames[slot].episode,
                        (nearest - query).abs(),
                        stream.frames(),
                        stream.timestamps[0],
                        stream.timestamps[stream.frames() - 1],
                    ),
                })?;
                wanted.entry(frame).or_default().push((slot, t));
            }
            streams.push(stream);
            targets.push(wanted);
        }
        let wanted: Vec<Vec<usize>> = targets.iter().map(|t| t.keys().copied().collect()).collect();
        let jobs: Vec<DecodeJob> =
            streams.iter().zip(&wanted).map(|(stream, wanted)| DecodeJob { stream, wanted }).collect();
        decode_many(&jobs, |job, p, img| {
            let value = map(img);
            for &(slot, t) in &targets[job][&p] {
                out[slot][t] = Some(value.clone());
            }
        })
        .map_err(|e| video_error(key, e))?;
        out.into_iter()
            .zip(frames)
            .map(|(episode, f)| {
                episode.into_iter().collect::<Option<Vec<T>>>().ok_or_else(|| LeRobotError::Video {
                    file: self.root.join("videos"),
                    feature: key.into(),
                    message: format!("episode {}: a frame was not decoded", f.episode),
                })
            })
            .collect()
    }

    /// The metadata of episode `index` (its `episode_index`).
    pub fn episode_meta(&self, index: usize) -> Result<&crate::meta::EpisodeMeta, LeRobotError> {
        self.episodes.binary_search_by_key(&index, |e| e.index).map(|i| &self.episodes[i]).map_err(|_| {
            LeRobotError::Invalid {
                file: self.root.join("meta"),
                message: format!("episode {index} is not in the dataset"),
            }
        })
    }
}
