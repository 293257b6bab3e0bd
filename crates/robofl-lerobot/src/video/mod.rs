//! LeRobot's camera streams: MP4 files holding AV1 (lerobot's default, SVT-AV1 yuv420p)
//! or H.264, demuxed by `re_mp4`, and the frames lerobot's decoders would hand out.
//!
//! - AV1 is decoded in-process by `re_rav1d` (a Rust port of dav1d): no system library;
//! - H.264 is decoded by the `ffmpeg` program (OpenH264, the one self-contained H.264
//!   decoder crate, stops on the High-profile streams libx264 writes; see
//!   `docs/video.md`), found on `PATH` or at `$ROBOFL_FFMPEG`, fed the demuxed samples on
//!   stdin; it is needed only when a dataset holds H.264.
//!
//! Frames are addressed by their presentation index (display order); [`VideoStream::lookup`]
//! turns a timestamp into one as lerobot does (nearest frame, within `tolerance_s`).

mod av1;
pub mod color;
mod h264;

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use image::RgbImage;

/// What can be wrong with one video file.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct VideoError {
    pub file: PathBuf,
    pub message: String,
}

impl VideoError {
    fn new(file: &Path, message: impl Into<String>) -> Self {
        VideoError { file: file.to_path_buf(), message: message.into() }
    }
}

fn open_file(file: &Path) -> Result<File, VideoError> {
    File::open(file).map_err(|e| VideoError::new(file, format!("cannot open: {e}")))
}

/// The codecs robofl decodes, with what each needs from the container.
#[derive(Clone, Debug, PartialEq)]
pub enum Codec {
    Av1,
    /// `avcC` record: NAL length size and the parameter sets in Annex B form.
    H264 {
        length_size: usize,
        parameter_sets: Vec<u8>,
    },
}

impl Codec {
    pub fn name(&self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 { .. } => "h264",
        }
    }
}

/// One coded sample (a frame) of the video track, in decode order.
#[derive(Clone, Copy, Debug)]
struct Sample {
    offset: u64,
    size: usize,
    is_sync: bool,
    /// Index of this sample's frame in display order.
    presentation: usize,
}

/// An opened video file: its one video track, indexed.
#[derive(Debug)]
pub struct VideoStream {
    pub file: PathBuf,
    pub codec: Codec,
    /// MP4 codec string (`av01.0.00M.08`, `avc1.64000C`).
    pub codec_string: String,
    pub width: usize,
    pub height: usize,
    /// Presentation time of every frame, in seconds, ascending.
    pub timestamps: Vec<f64>,
    /// Decode order.
    samples: Vec<Sample>,
    /// presentation index → decode index.
    decode_index: Vec<usize>,
}

/// A reader that refuses to read more than a few times its file. re_mp4 0.5 seeks back
/// onto the header it has just read when a box claims fewer bytes than that header, and
/// then reads it again forever; reading an index costs at most about the file once (the
/// frames are skipped, not read), so a parse past the budget is that loop.
struct ReadBudget<R> {
    inner: R,
    left: u64,
}

impl<R> ReadBudget<R> {
    fn for_index_of(inner: R, file_size: u64) -> Self {
        ReadBudget { inner, left: file_size.saturating_mul(4).saturating_add(1 << 20) }
    }
}

impl<R: Read> Read for ReadBudget<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.left == 0 {
            return Err(std::io::Error::other(
                "the box index does not end (a box smaller than its own header)",
            ));
        }
        let cap = buf.len().min(usize::try_from(self.left).unwrap_or(usize::MAX));
        let n = self.inner.read(&mut buf[..cap])?;
        self.left -= n as u64;
        Ok(n)
    }
}

impl<R: Seek> Seek for ReadBudget<R> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(to)
    }
}

/// Frames larger than any camera: a header claiming more is damage.
const MAX_SIDE: usize = 16384;

impl VideoStream {
    /// Read the container's index (not the frames). Errors name the file and say what is
    /// wrong: not an MP4, no video track, a codec or pixel format robofl does not decode,
    /// samples past the end of the file.
    pub fn open(file: &Path) -> Result<Self, VideoError> {
        let handle = open_file(file)?;
        let size = handle.metadata().map_err(|e| VideoError::new(file, e.to_string()))?.len();
        // The demuxer is outside code parsing outside bytes: a panic in it is a damaged
        // file to us, not a crash.
        let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            re_mp4::Mp4::read(BufReader::new(ReadBudget::for_index_of(handle, size)), size)
        }));
        let mp4 = match parsed {
            Ok(Ok(mp4)) => mp4,
            Ok(Err(e)) => return Err(VideoError::new(file, format!("not a readable MP4 file: {e}"))),
            Err(_) => return Err(VideoError::new(file, "not a readable MP4 file (damaged index)")),
        };
        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| VideoError::new(file, "the MP4 file has no video track"))?;
        let codec_string = track.codec_string(&mp4).unwrap_or_else(|| "unknown".into());
        let stsd = &track.trak(&mp4).mdia.minf.stbl.stsd.contents;
        let codec = match stsd {
            re_mp4::StsdBoxContent::Av01(av01) => {
                check_av1_config(file, &av01.av1c.raw)?;
                Codec::Av1
            }
            re_mp4::StsdBoxContent::Avc1(avc1) => h264::codec_from_avcc(file, &avc1.avcc.raw)?,
            other => {
                let name = match other {
                    re_mp4::StsdBoxContent::Hev1(_) | re_mp4::StsdBoxContent::Hvc1(_) => "H.265/HEVC",
                    re_mp4::StsdBoxContent::Vp08(_) => "VP8",
                    re_mp4::StsdBoxContent::Vp09(_) => "VP9",
                    _ => "an unknown codec",
                };
                return Err(VideoError::new(
                    file,
                    format!(
                        "video codec {name} ({codec_string}) is not supported (robofl decodes AV1 and H.264)"
                    ),
                ));
            }
        };
        let (width, height) = (track.width as usize, track.height as usize);
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(VideoError::new(file, format!("implausible frame size {width}×{height}")));
        }
        if track.timescale == 0 {
            return Err(VideoError::new(file, "the video track's timescale is 0"));
        }
        if track.samples.is_empty() {
            return Err(VideoError::new(file, "the video track has no frames"));
        }
        let mut samples = Vec::with_capacity(track.samples.len());
        for s in &track.samples {
            let end = s.offset.checked_add(s.size);
            if end.is_none_or(|end| end > size) || s.size > u32::MAX as u64 {
                return Err(VideoError::new(
                    file,
                    format!("frame {} lies past the end of the file (truncated?)", s.id),
                ));
            }
            samples.push(Sample {
                offset: s.offset,
                size: s.size as usize,
                is_sync: s.is_sync,
                presentation: 0,
            });
        }
        let mut order: Vec<usize> = (0..samples.len()).collect();
        order.sort_by_key(|&i| (track.samples[i].composition_timestamp, i));
        let mut decode_index = vec![0; samples.len()];
        let mut timestamps = Vec::with_capacity(samples.len());
        for (p, &d) in order.iter().enumerate() {
            samples[d].presentation = p;
            decode_index[p] = d;
            timestamps.push(track.samples[d].composition_timestamp as f64 / track.timescale as f64);
        }
        if !samples[0].is_sync {
            return Err(VideoError::new(file, "the first frame is not a keyframe"));
        }
        Ok(VideoStream {
            file: file.to_path_buf(),
            codec,
            codec_string,
            width,
            height,
            timestamps,
            samples,
            decode_index,
        })
    }

    pub fn frames(&self) -> usize {
        self.timestamps.len()
    }

    /// The frame shown at `timestamp` seconds, as lerobot picks it: the nearest frame,
    /// which must lie within `tolerance_s`. `Err` carries the nearest frame's time.
    pub fn lookup(&self, timestamp: f64, tolerance_s: f64) -> Result<usize, f64> {
        let after = self.timestamps.partition_point(|&t| t < timestamp);
        let nearest = [after.checked_sub(1), (after < self.timestamps.len()).then_some(after)]
            .into_iter()
            .flatten()
            .min_by(|&a, &b| {
                (self.timestamps[a] - timestamp).abs().total_cmp(&(self.timestamps[b] - timestamp).abs())
            })
            .expect("a stream has frames");
        let distance = (self.timestamps[nearest] - timestamp).abs();
        if distance < tolerance_s {
            Ok(nearest)
        } else {
            Err(self.timestamps[nearest])
        }
    }

    /// Decode the frames at the presentation indices `wanted` (any order, repeats
    /// allowed) and hand each to `sink` once, as RGB at the stream's size. Decoding starts
    /// at the keyframe before each run of wanted frames, so a few frames of a long file
    /// cost a few GOPs, not the file.
    pub fn decode(&self, wanted: &[usize], mut sink: impl FnMut(usize, RgbImage)) -> Result<(), VideoError> {
        decode_many(&[DecodeJob { stream: self, wanted }], |_, p, img| sink(p, img))
    }

    /// The sorted, distinct frames of `wanted` and the decode runs covering them.
    fn plan(&self, wanted: &[usize]) -> Result<(Vec<usize>, Vec<Run>), VideoError> {
        let mut needed: Vec<usize> = wanted.to_vec();
        needed.sort_unstable();
        needed.dedup();
        if let Some(&p) = needed.last().filter(|&&p| p >= self.frames()) {
            return Err(VideoError::new(
                &self.file,
                format!("frame {p} requested, the video has {}", self.frames()),
            ));
        }
        let mut decode_order: Vec<usize> = needed.iter().map(|&p| self.decode_index[p]).collect();
        decode_order.sort_unstable();
        let runs = self
            .runs(&decode_order)
            .into_iter()
            .map(|range| Run { shown: range.clone().map(|d| self.samples[d].presentation).collect(), range })
            .collect();
        Ok((needed, runs))
    }

    /// Decode-order ranges to decode, each from a keyframe to the last wanted frame after
    /// it (runs close enough to share a keyframe are merged).
    fn runs(&self, decode_order: &[usize]) -> Vec<std::ops::Range<usize>> {
        let mut runs: Vec<std::ops::Range<usize>> = Vec::new();
        for &d in decode_order {
            let key = (0..=d).rev().find(|&k| self.samples[k].is_sync).unwrap_or(0);
            match runs.last_mut() {
                Some(last) if key <= last.end => last.end = last.end.max(d + 1),
                _ => runs.push(key..d + 1),
            }
        }
        runs
    }

    fn read_samples(&self, file: &mut File, run: std::ops::Range<usize>) -> Result<Vec<Vec<u8>>, VideoError> {
        run.map(|d| {
            let s = self.samples[d];
            let mut bytes = vec![0; s.size];
            file.seek(SeekFrom::Start(s.offset))
                .and_then(|_| file.read_exact(&mut bytes))
                .map_err(|e| VideoError::new(&self.file, format!("cannot read frame data: {e}")))?;
            Ok(bytes)
        })
        .collect()
    }
}

/// Frames wanted from one stream, for [`decode_many`].
pub struct DecodeJob<'a> {
    pub stream: &'a VideoStream,
    /// Presentation indices (any order, repeats allowed).
    pub wanted: &'a [usize],
}

/// A decode-order range from a keyframe, and the presentation index of each of its
/// samples.
struct Run {
    range: std::ops::Range<usize>,
    shown: Vec<usize>,
}

/// Bound on the coded bytes sent to one ffmpeg process (its input is held in memory).
const H264_BATCH_BYTES: usize = 64 << 20;

/// Decode the wanted frames of several streams; `sink(job, frame, image)` gets each
/// wanted frame once. AV1 is decoded in-process run by run; H.264 runs of all jobs with
/// one frame size go through one ffmpeg process (up to 64 MiB of coded input each),
/// since starting the program costs about as much as decoding a hundred frames — a
/// v2.1 dataset has one file per episode.
pub fn decode_many(
    jobs: &[DecodeJob],
    mut sink: impl FnMut(usize, usize, RgbImage),
) -> Result<(), VideoError> {
    let plans = jobs.iter().map(|job| job.stream.plan(job.wanted)).collect::<Result<Vec<_>, _>>()?;
    let (mut remaining, runs): (Vec<Vec<usize>>, Vec<Vec<Run>>) = plans.into_iter().unzip();
    let mut take = |j: usize, p: usize, rgb: RgbImage| {
        if let Ok(i) = remaining[j].binary_search(&p) {
            remaining[j].remove(i);
            sink(j, p, rgb);
        }
    };
    let mut h264_batch: Vec<h264::Part> = Vec::new();
    let mut batch_bytes = 0;
    for (j, (job, runs)) in jobs.iter().zip(&runs).enumerate() {
        let stream = job.stream;
        let mut file = open_file(&stream.file)?;
        for run in runs {
            let samples = stream.read_samples(&mut file, run.range.clone())?;
            match &stream.codec {
                Codec::Av1 => av1::decode(stream, samples, &run.shown, &mut |p, rgb| take(j, p, rgb))?,
                Codec::H264 { length_size, parameter_sets } => {
                    let same_size = h264_batch.first().is_none_or(|first| {
                        (first.stream.width, first.stream.height) == (stream.width, stream.height)
                    });
                    if !same_size || batch_bytes > H264_BATCH_BYTES {
                        h264::decode(&std::mem::take(&mut h264_batch), &mut take)?;
                        batch_bytes = 0;
                    }
                    batch_bytes += samples.iter().map(Vec::len).sum::<usize>();
                    h264_batch.push(h264::Part {
                        job: j,
                        stream,
                        length_size: *length_size,
                        parameter_sets,
                        samples,
                        shown: run.shown.clone(),
                    });
                }
            }
        }
    }
    if !h264_batch.is_empty() {
        h264::decode(&h264_batch, &mut take)?;
    }
    for (job, left) in jobs.iter().zip(&remaining) {
        if let Some(&p) = left.first() {
            return Err(VideoError::new(
                &job.stream.file,
                format!(
                    "frame {p} (t = {:.6} s) could not be decoded: the stream is damaged",
                    job.stream.timestamps[p]
                ),
            ));
        }
    }
    Ok(())
}

/// `av1C`: 8-bit 4:2:0 (or monochrome) only; the error names what the stream holds.
fn check_av1_config(file: &Path, av1c: &[u8]) -> Result<(), VideoError> {
    let Some(&flags) = av1c.get(2) else {
        return Err(VideoError::new(file, "the av1C record is truncated"));
    };
    let high_bitdepth = flags & 0x40 != 0;
    let twelve_bit = flags & 0x20 != 0;
    let monochrome = flags & 0x10 != 0;
    let (sub_x, sub_y) = (flags & 0x08 != 0, flags & 0x04 != 0);
    let depth = if twelve_bit {
        12
    } else if high_bitdepth {
        10
    } else {
        8
    };
    let layout = match (monochrome, sub_x, sub_y) {
        (true, _, _) => "gray",
        (false, true, true) => "yuv420p",
        (false, true, false) => "yuv422p",
        _ => "yuv444p",
    };
    if depth != 8 || !(layout == "yuv420p" || layout == "gray") {
        let suffix = if depth == 8 { String::new() } else { format!("{depth}le") };
        return Err(VideoError::new(
            file,
            format!("pixel format {layout}{suffix} is not supported (robofl decodes 8-bit yuv420p, lerobot's default)"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn av1_configs_other_than_8_bit_420_are_named_and_refused() {
        let f = Path::new("v.mp4");
        assert!(check_av1_config(f, &[0x81, 0x00, 0x0c, 0x00]).is_ok()); // 8-bit 4:2:0
        let e444 = check_av1_config(f, &[0x81, 0x20, 0x00, 0x00]).unwrap_err().to_string();
        assert!(e444.contains("yuv444p") && e444.contains("v.mp4"), "{e444}");
        let e10 = check_av1_config(f, &[0x81, 0x00, 0x4c, 0x00]).unwrap_err().to_string();
        assert!(e10.contains("yuv420p10le"), "{e10}");
        assert!(check_av1_config(f, &[0x81]).is_err());
    }
}
