//! H.264 samples through the `ffmpeg` program: the run's samples go in on stdin as an
//! Annex B stream, RGB frames come out on stdout in display order. FFmpeg converts to RGB
//! itself (swscale, honouring the stream's colour description), which is what lerobot's
//! decoders do.

use std::ffi::OsString;
use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};

use image::RgbImage;

use super::{Codec, VideoError, VideoStream};

/// The program run for H.264: `$ROBOFL_FFMPEG`, else `ffmpeg` on `PATH`.
pub fn ffmpeg_program() -> OsString {
    std::env::var_os("ROBOFL_FFMPEG").unwrap_or_else(|| "ffmpeg".into())
}

/// The `avcC` record: profile (8-bit 4:2:0 ones only), NAL length size, SPS/PPS.
pub(super) fn codec_from_avcc(file: &Path, avcc: &[u8]) -> Result<Codec, VideoError> {
    let bad = || VideoError::new(file, "the avcC record (H.264 parameter sets) is damaged");
    if avcc.len() < 7 {
        return Err(bad());
    }
    let profile = avcc[1];
    let unsupported = match profile {
        66 | 77 | 88 | 100 => None,
        110 => Some("High 10 (yuv420p10le)"),
        122 => Some("High 4:2:2 (yuv422p)"),
        244 | 44 => Some("High 4:4:4 (yuv444p)"),
        _ => Some("unknown"),
    };
    if let Some(name) = unsupported {
        return Err(VideoError::new(
            file,
            format!(
                "H.264 profile {profile} {name} is not supported (robofl decodes 8-bit yuv420p: \
                 Baseline, Main and High profiles)"
            ),
        ));
    }
    let length_size = (avcc[4] & 0x03) as usize + 1;
    if length_size == 3 {
        return Err(bad());
    }
    let mut at = 5;
    let mut parameter_sets = Vec::new();
    for count_mask in [0x1f, 0xff] {
        let count = (*avcc.get(at).ok_or_else(bad)? & count_mask) as usize;
        at += 1;
        for _ in 0..count {
            let len =
                u16::from_be_bytes([*avcc.get(at).ok_or_else(bad)?, *avcc.get(at + 1).ok_or_else(bad)?]);
            at += 2;
            let nal = avcc.get(at..at + len as usize).ok_or_else(bad)?;
            parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
            parameter_sets.extend_from_slice(nal);
            at += len as usize;
        }
    }
    Ok(Codec::H264 { length_size, parameter_sets })
}

/// MP4 samples (length-prefixed NAL units) → Annex B (start codes).
fn annex_b(file: &Path, length_size: usize, sample: &[u8], out: &mut Vec<u8>) -> Result<(), VideoError> {
    let mut at = 0;
    while at < sample.len() {
        let prefix = sample
            .get(at..at + length_size)
            .ok_or_else(|| VideoError::new(file, "an H.264 frame is cut inside a NAL length"))?;
        let len = prefix.iter().fold(0usize, |n, &b| (n << 8) | b as usize);
        at += length_size;
        let nal = sample
            .get(at..at + len)
            .ok_or_else(|| VideoError::new(file, "an H.264 NAL unit runs past its frame (damaged stream)"))?;
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(nal);
        at += len;
    }
    Ok(())
}

/// One decode run of one stream, in an ffmpeg batch.
pub(super) struct Part<'a> {
    pub job: usize,
    pub stream: &'a VideoStream,
    /// The stream's `avcC`: NAL length size and Annex B parameter sets.
    pub length_size: usize,
    pub parameter_sets: &'a [u8],
    /// Decode order, from a keyframe (IDR).
    pub samples: Vec<Vec<u8>>,
    /// Presentation index of each sample.
    pub shown: Vec<usize>,
}

/// Decode `parts` (all of one frame size) in one ffmpeg process: each part's parameter
/// sets and samples, one after another, as one Annex B stream. Every part starts at an
/// IDR frame, at which the decoder outputs what it holds, so the frames come out part by
/// part, each part's in display order. A batch that fails is decoded part by part, so
/// that the error names the damaged file. `take` must ignore a frame it was given before.
pub(super) fn decode(
    parts: &[Part],
    take: &mut impl FnMut(usize, usize, RgbImage),
) -> Result<(), VideoError> {
    let Some(first) = parts.first() else { return Ok(()) };
    let mut input = Vec::new();
    for part in parts {
        input.extend_from_slice(part.parameter_sets);
        for s in &part.samples {
            annex_b(&part.stream.file, part.length_size, s, &mut input)?;
        }
    }
    let expected: Vec<(usize, usize)> = parts
        .iter()
        .flat_map(|part| {
            let mut order = part.shown.clone();
            order.sort_unstable();
            order.into_iter().map(move |p| (part.job, p))
        })
        .collect();
    // Frames go out as they come: after a failure the parts are decoded again one by one,
    // and `take` ignores frames it already has.
    let outcome = run_ffmpeg(first.stream, &input, expected.len(), |k, rgb| {
        let (job, p) = expected[k];
        take(job, p, rgb);
    });
    match outcome {
        Ok(()) => Ok(()),
        Err(e) if parts.len() == 1 => Err(e),
        Err(_) => {
            for part in parts {
                decode(std::slice::from_ref(part), take)?;
            }
            Ok(())
        }
    }
}

/// Run ffmpeg on an Annex B stream of frames of `stream`'s size; `take(k, frame)` for
/// the k-th frame out. It must put out exactly `frames` frames.
fn run_ffmpeg(
    stream: &VideoStream,
    input: &[u8],
    frames: usize,
    mut take: impl FnMut(usize, RgbImage),
) -> Result<(), VideoError> {
    let file = &stream.file;
    let program = ffmpeg_program();
    let mut child = Command::new(&program)
        // Damage is an error, not a concealed frame: lerobot's data is trained on as is.
        .args(["-hide_banner", "-nostats", "-loglevel", "error", "-xerror", "-err_detect", "explode"])
        .args(["-f", "h264", "-i", "pipe:0"])
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-fps_mode", "passthrough", "pipe:1"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            VideoError::new(
                file,
                format!(
                    "H.264 video needs the ffmpeg program, which could not be started ({}: {e}); install \
                     FFmpeg (Debian/Ubuntu: apt-get install ffmpeg) or set ROBOFL_FFMPEG to its path",
                    program.to_string_lossy()
                ),
            )
        })?;
    let (mut stdin, mut stdout, mut stderr) = (
        child.stdin.take().expect("piped"),
        child.stdout.take().expect("piped"),
        child.stderr.take().expect("piped"),
    );
    let frame_bytes = stream.width * stream.height * 3;
    let (count, message) = std::thread::scope(|scope| {
        // Feeding and draining at once: FFmpeg blocks on a full pipe either way.
        scope.spawn(move || {
            // A write error means FFmpeg stopped early; its exit status tells why.
            let _ = stdin.write_all(input);
        });
        let errors = scope.spawn(move || {
            let mut text = String::new();
            let _ = stderr.read_to_string(&mut text);
            text
        });
        let mut count = 0usize;
        let outcome = loop {
            let mut buffer = vec![0u8; frame_bytes];
            match read_frame(&mut stdout, &mut buffer) {
                Ok(false) => break Ok(()),
                Ok(true) => {
                    if count < frames {
                        let rgb = RgbImage::from_raw(stream.width as u32, stream.height as u32, buffer)
                            .expect("buffer holds one frame");
                        take(count, rgb);
                    }
                    count += 1;
                }
                Err(e) => break Err(e),
            }
        };
        (outcome.map(|()| count), errors.join().unwrap_or_default())
    });
    let status = child.wait().map_err(|e| VideoError::new(file, format!("ffmpeg: {e}")))?;
    let first_line = message.lines().find(|l| !l.trim().is_empty()).unwrap_or("").trim().to_string();
    match count {
        Ok(n) if status.success() && n == frames => Ok(()),
        Ok(n) if status.success() => Err(VideoError::new(
            file,
            format!("H.264 stream is damaged: ffmpeg decoded {n} of {frames} frames {first_line}"),
        )),
        Ok(_) => Err(VideoError::new(
            file,
            format!("H.264 stream is damaged: ffmpeg failed ({status}): {first_line}"),
        )),
        Err(e) => Err(VideoError::new(file, format!("H.264 decoding by ffmpeg failed: {e} {first_line}"))),
    }
}

/// One whole frame, `Ok(false)` at a clean end; a partial frame is an error.
fn read_frame(from: &mut impl Read, buffer: &mut [u8]) -> std::io::Result<bool> {
    let mut filled = 0;
    while filled < buffer.len() {
        match from.read(&mut buffer[filled..]) {
            Ok(0) if filled == 0 => return Ok(false),
            Ok(0) => {
                return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "a frame was cut short"))
            }
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avcc_records_give_annex_b_parameter_sets_and_refuse_deep_profiles() {
        let f = Path::new("v.mp4");
        // version 1, High (100), compat 0, level 12, 4-byte lengths, 1 SPS [0x67 0xAA], 1 PPS [0x68].
        let avcc = [1, 100, 0, 12, 0xff, 0xe1, 0, 2, 0x67, 0xaa, 1, 0, 1, 0x68];
        let Codec::H264 { length_size, parameter_sets } = codec_from_avcc(f, &avcc).unwrap() else {
            panic!("H.264")
        };
        assert_eq!(length_size, 4);
        assert_eq!(parameter_sets, [0, 0, 0, 1, 0x67, 0xaa, 0, 0, 0, 1, 0x68]);
        let mut high444 = avcc;
        high444[1] = 244;
        let e = codec_from_avcc(f, &high444).unwrap_err().to_string();
        assert!(e.contains("yuv444p") && e.contains("v.mp4"), "{e}");
        assert!(codec_from_avcc(f, &avcc[..9]).is_err());
    }

    #[test]
    fn length_prefixed_nal_units_become_start_coded_and_overruns_are_refused() {
        let f = Path::new("v.mp4");
        let mut out = Vec::new();
        annex_b(f, 4, &[0, 0, 0, 2, 0x65, 0x01, 0, 0, 0, 1, 0x06], &mut out).unwrap();
        assert_eq!(out, [0, 0, 0, 1, 0x65, 0x01, 0, 0, 0, 1, 0x06]);
        assert!(annex_b(f, 4, &[0, 0, 0, 9, 0x65], &mut Vec::new()).is_err());
        assert!(annex_b(f, 4, &[0, 0], &mut Vec::new()).is_err());
    }
}
