//! AV1 samples through `re_rav1d` (dav1d's algorithms in Rust; no system library).

use image::RgbImage;
use re_rav1d::dav1d::{self, pixel::MatrixCoefficients, pixel::YUVRange, PixelLayout, PlanarImageComponent};

use super::color::{yuv420_to_rgb, Matrix, Plane};
use super::{VideoError, VideoStream};

/// Decode `samples` (a run from a keyframe, decode order; `shown[i]` is sample i's
/// presentation index) and hand every picture to `take`.
pub(super) fn decode(
    stream: &VideoStream,
    samples: Vec<Vec<u8>>,
    shown: &[usize],
    take: &mut impl FnMut(usize, RgbImage),
) -> Result<(), VideoError> {
    let mut settings = dav1d::Settings::new();
    // Frame threads on both cores; the decoder's output order is unchanged by them.
    settings.set_n_threads(std::thread::available_parallelism().map_or(1, |n| n.get()) as u32);
    let mut decoder = dav1d::Decoder::with_settings(&settings)
        .map_err(|e| VideoError::new(&stream.file, format!("AV1 decoder: {e}")))?;
    for (bytes, &presentation) in samples.into_iter().zip(shown) {
        let mut sent = decoder.send_data(bytes, None, Some(presentation as i64), None);
        loop {
            match sent {
                Ok(()) => break,
                Err(dav1d::Error::Again) => {
                    drain(stream, &mut decoder, take)?;
                    sent = decoder.send_pending_data();
                }
                Err(e) => return Err(damaged(stream, e)),
            }
        }
        drain(stream, &mut decoder, take)?;
    }
    // Pictures still held by frame threads: dav1d waits for them only on the second
    // `get_picture` after the last `send_data` (the first one sets its drain flag), so
    // draining twice empties it.
    drain(stream, &mut decoder, take)?;
    drain(stream, &mut decoder, take)
}

fn damaged(stream: &VideoStream, e: dav1d::Error) -> VideoError {
    VideoError::new(&stream.file, format!("AV1 stream is damaged: {e}"))
}

fn drain(
    stream: &VideoStream,
    decoder: &mut dav1d::Decoder,
    take: &mut impl FnMut(usize, RgbImage),
) -> Result<(), VideoError> {
    loop {
        match decoder.get_picture() {
            Ok(picture) => deliver(stream, &picture, take)?,
            Err(dav1d::Error::Again) => return Ok(()),
            Err(e) => return Err(damaged(stream, e)),
        }
    }
}

fn deliver(
    stream: &VideoStream,
    picture: &dav1d::Picture,
    take: &mut impl FnMut(usize, RgbImage),
) -> Result<(), VideoError> {
    let (w, h) = (picture.width() as usize, picture.height() as usize);
    if (w, h) != (stream.width, stream.height) {
        return Err(VideoError::new(
            &stream.file,
            format!("a frame is {w}×{h}, the track says {}×{}", stream.width, stream.height),
        ));
    }
    if picture.bit_depth() != 8 {
        return Err(VideoError::new(
            &stream.file,
            format!("{}-bit frames are not supported", picture.bit_depth()),
        ));
    }
    let matrix = match picture.matrix_coefficients() {
        MatrixCoefficients::BT709 => Matrix::Bt709,
        MatrixCoefficients::BT2020NonConstantLuminance => Matrix::Bt2020,
        MatrixCoefficients::Unspecified | MatrixCoefficients::BT470BG | MatrixCoefficients::ST170M => {
            Matrix::Bt601
        }
        other => {
            return Err(VideoError::new(&stream.file, format!("colour matrix {other:?} is not supported")));
        }
    };
    let full_range = picture.color_range() == YUVRange::Full;
    let y = picture.plane(PlanarImageComponent::Y);
    let y = Plane { data: &y, stride: picture.stride(PlanarImageComponent::Y) as usize };
    let rgb = match picture.pixel_layout() {
        PixelLayout::I420 => {
            let (u, v) = (picture.plane(PlanarImageComponent::U), picture.plane(PlanarImageComponent::V));
            let stride = picture.stride(PlanarImageComponent::U) as usize;
            yuv420_to_rgb(
                y,
                Some((Plane { data: &u, stride }, Plane { data: &v, stride })),
                w,
                h,
                matrix,
                full_range,
            )
        }
        PixelLayout::I400 => yuv420_to_rgb(y, None, w, h, matrix, full_range),
        other => {
            return Err(VideoError::new(&stream.file, format!("pixel layout {other:?} is not supported")));
        }
    };
    let rgb = rgb.and_then(|rgb| RgbImage::from_raw(w as u32, h as u32, rgb)).ok_or_else(|| {
        VideoError::new(&stream.file, "the decoder returned a picture smaller than its size")
    })?;
    let presentation = picture.timestamp().unwrap_or(-1);
    if presentation < 0 || presentation as usize >= stream.frames() {
        return Err(VideoError::new(&stream.file, "the decoder returned a frame that was not sent"));
    }
    take(presentation as usize, rgb);
    Ok(())
}
