//! JPEG decode and resize to the model's input, into reused buffers.
//!
//! Decoding uses zune-jpeg (the decoder `image` uses) writing into a buffer kept between frames
//! (the decoder itself makes 4 small allocations per frame for its tables and MCU rows);
//! resizing uses [`RgbResizer`] (antialiased bilinear, like PIL's `BILINEAR`), whose tables are
//! built once per source size, so it allocates nothing per frame. A frame already at the
//! model's size is decoded straight into the output.
//!
//! **DCT-domain downscaling.** A JPEG much larger than the model input (at least
//! `camera.jpeg_dct_min_ratio` times on both sides; a 640x480 camera for a 96x96 model) is
//! decoded at 1/2, 1/4 or 1/8 scale directly by libjpeg-turbo's scaled inverse DCT (through the
//! `mozjpeg` crate, feature `jpeg-dct-scaling`, on by default): the largest factor that leaves
//! the image at least the model's size on both sides, then the same antialiased resize. The
//! scaled IDCT keeps the lowest frequencies of each 8x8 block, a proper low-pass, so the result
//! is close to a full decode then resize at a fraction of the cost (entropy decoding remains).
//! Frames nearer the model's size (the simulator's 224x224 for a 96 px model: 2.33x) decode in
//! full, exactly as the training pipeline saw them. libjpeg allocates its decoder state per
//! frame (the camera thread, not the control tick), and its errors unwind out of the C code into
//! a [`PreprocessError::Decode`] here, never a panic.

use super::resize::RgbResizer;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// Largest accepted source image side, pixels (bounds the decode buffer on garbage headers).
pub const MAX_SOURCE_SIDE_PX: u32 = 8192;

/// Why a frame could not be turned into model input.
#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    /// The JPEG is corrupt, truncated or unsupported.
    #[error("JPEG decode failed: {0}")]
    Decode(String),
    /// The image is larger than [`MAX_SOURCE_SIDE_PX`] or empty.
    #[error("image size {width}x{height} is outside 1..={MAX_SOURCE_SIDE_PX} pixels per side")]
    BadSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// A buffer has the wrong length.
    #[error("{what} buffer has {got} bytes, expected {expected}")]
    BufferSize {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The resizer refused the images.
    #[error("resize failed: {0}")]
    Resize(String),
    /// A raw YUYV frame does not fit its stated size.
    #[error("YUYV frame: {0}")]
    Yuyv(#[from] super::yuyv::YuyvError),
}

/// Decodes JPEG (or takes raw RGB) and resizes it to `dst_w x dst_h` RGB.
pub struct Preprocessor {
    dst_w: u32,
    dst_h: u32,
    src_w: u32,
    src_h: u32,
    decoded: Vec<u8>,
    resizer: Option<RgbResizer>,
    /// Sources at least this many times the output on both sides decode at a reduced DCT scale
    /// (0 = never); see the module docs.
    dct_min_ratio: f64,
    /// The DCT scale denominator (or YUYV box factor) of the last decode (1 = full).
    last_dct_denom: u32,
    /// Per-byte column sums of [`Preprocessor::decode_yuyv`]'s box reduction.
    yuyv_sums: Vec<u16>,
}

impl std::fmt::Debug for Preprocessor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Preprocessor")
            .field("src", &(self.src_w, self.src_h))
            .field("dst", &(self.dst_w, self.dst_h))
            .finish()
    }
}

fn decoder_options() -> DecoderOptions {
    DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(MAX_SOURCE_SIDE_PX as usize)
        .set_max_height(MAX_SOURCE_SIDE_PX as usize)
}

impl Preprocessor {
    /// A preprocessor for `src_w x src_h` frames (the expected camera size: buffers are sized
    /// for it up front; other sizes are accepted and resize the buffers once) to
    /// `dst_w x dst_h`.
    pub fn new(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> Self {
        Self {
            dst_w,
            dst_h,
            src_w,
            src_h,
            decoded: vec![0; src_w as usize * src_h as usize * 3],
            resizer: (src_w > 0 && src_h > 0 && (src_w, src_h) != (dst_w, dst_h))
                .then(|| RgbResizer::new(src_w, src_h, dst_w, dst_h)),
            dct_min_ratio: 0.0,
            last_dct_denom: 1,
            yuyv_sums: Vec::new(),
        }
    }

    /// Enables DCT-domain downscaling for sources at least `ratio` times the output on both
    /// sides (0 or a non-finite value: never). Without the `jpeg-dct-scaling` feature every
    /// JPEG decodes in full. Raw YUYV frames ([`Preprocessor::decode_yuyv`]) are box-reduced by
    /// the same rule, with or without the feature.
    pub fn set_dct_min_ratio(&mut self, ratio: f64) {
        self.dct_min_ratio = if ratio.is_finite() && ratio > 0.0 { ratio.max(1.0) } else { 0.0 };
        // Size the buffers for the expected camera's scaled decode now, not on the first frame.
        let denom = self.dct_denominator(self.src_w, self.src_h);
        self.yuyv_sums.resize(self.src_w as usize * 2, 0);
        if denom > 1 {
            let (w, h) = (self.src_w.div_ceil(denom), self.src_h.div_ceil(denom));
            self.decoded.resize(w as usize * h as usize * 3, 0);
            if (w, h) != (self.dst_w, self.dst_h) {
                self.resizer = Some(RgbResizer::new(w, h, self.dst_w, self.dst_h));
            }
        }
    }

    /// The DCT scale denominator (1, 2, 4 or 8) that a `w x h` JPEG decodes at.
    pub fn dct_denominator(&self, w: u32, h: u32) -> u32 {
        dct_denominator(w, h, self.dst_w, self.dst_h, self.dct_min_ratio)
    }

    /// The DCT scale denominator of the last decode (1 = full decode).
    pub fn last_dct_denominator(&self) -> u32 {
        self.last_dct_denom
    }

    /// Output size `(width, height)`.
    pub fn dst_size(&self) -> (u32, u32) {
        (self.dst_w, self.dst_h)
    }

    /// Size `(width, height)` of the last decoded source image.
    pub fn src_size(&self) -> (u32, u32) {
        (self.src_w, self.src_h)
    }

    fn out_len(&self) -> usize {
        self.dst_w as usize * self.dst_h as usize * 3
    }

    /// Decodes `jpeg` and resizes it into `out` (`dst_w * dst_h * 3` bytes). A JPEG without its
    /// end-of-image marker (cut short) is an error, not a partly grey frame.
    pub fn process(&mut self, jpeg: &[u8], out: &mut [u8]) -> Result<(), PreprocessError> {
        self.check_out(out)?;
        let (w, h) = read_jpeg_size(jpeg)?;
        if (w, h) == (self.dst_w, self.dst_h) {
            // Already model-sized: decode straight into the output.
            check_complete(jpeg)?;
            decode_into(jpeg, out)?;
            self.src_w = w;
            self.src_h = h;
            return Ok(());
        }
        self.decode(jpeg)?;
        self.resize_decoded(out)
    }

    /// Decodes `jpeg` into the internal buffer (at a reduced DCT scale where enabled and the
    /// source is large enough); returns the decoded `(width, height)`.
    pub fn decode(&mut self, jpeg: &[u8]) -> Result<(u32, u32), PreprocessError> {
        check_complete(jpeg)?;
        let (full_w, full_h) = read_jpeg_size(jpeg)?;
        let denom = self.dct_denominator(full_w, full_h);
        self.last_dct_denom = denom;
        let (w, h) = (full_w.div_ceil(denom), full_h.div_ceil(denom));
        let len = w as usize * h as usize * 3;
        if self.decoded.len() != len {
            if denom == 1 && (w, h) != (self.src_w, self.src_h) {
                log::info!(
                    "camera frames are {w}x{h} (expected {}x{}); adapting",
                    self.src_w,
                    self.src_h
                );
            }
            self.decoded.resize(len, 0);
        }
        if denom > 1 {
            scaled::decode_into(jpeg, denom, w, h, &mut self.decoded)?;
        } else {
            decode_into(jpeg, &mut self.decoded)?;
        }
        self.src_w = w;
        self.src_h = h;
        Ok((w, h))
    }

    /// Resizes the last decoded image into `out`.
    pub fn resize_decoded(&mut self, out: &mut [u8]) -> Result<(), PreprocessError> {
        self.check_out(out)?;
        let (w, h) = (self.src_w, self.src_h);
        let len = w as usize * h as usize * 3;
        let src = self.decoded.get(..len).ok_or(PreprocessError::BufferSize {
            what: "decoded",
            expected: len,
            got: self.decoded.len(),
        })?;
        resize(&mut self.resizer, src, w, h, out, self.dst_w, self.dst_h)
    }

    /// Converts a packed YUYV `width x height` frame (rows of `stride` bytes, 0 = `width * 2`)
    /// into the internal buffer, box-reduced by 2, 4 or 8 in the same pass where the frame is
    /// large enough (the JPEG path's rule and ratio, [`super::yuyv::box_factor`]; without the
    /// `jpeg-dct-scaling` feature too); returns the converted `(width, height)`. The buffers are
    /// resized only when the frame size changes.
    pub fn decode_yuyv(
        &mut self,
        yuyv: &[u8],
        width: u32,
        height: u32,
        stride: usize,
    ) -> Result<(u32, u32), PreprocessError> {
        if width == 0 || height == 0 || width > MAX_SOURCE_SIDE_PX || height > MAX_SOURCE_SIDE_PX {
            return Err(PreprocessError::BadSize { width, height });
        }
        let k = super::yuyv::box_factor(width, height, self.dst_w, self.dst_h, self.dct_min_ratio);
        let (w, h) = super::yuyv::reduced_size(width, height, k);
        let len = w as usize * h as usize * 3;
        if self.decoded.len() != len {
            self.decoded.resize(len, 0);
        }
        if self.yuyv_sums.len() < width as usize * 2 {
            self.yuyv_sums.resize(width as usize * 2, 0);
        }
        let (sums, rgb) = (&mut self.yuyv_sums, &mut self.decoded);
        super::yuyv::yuyv_to_rgb_box(yuyv, width, height, stride, k, sums, rgb)?;
        self.last_dct_denom = k;
        self.src_w = w;
        self.src_h = h;
        Ok((w, h))
    }

    /// [`Preprocessor::decode_yuyv`], then the resize into `out`.
    pub fn process_yuyv(
        &mut self,
        yuyv: &[u8],
        width: u32,
        height: u32,
        stride: usize,
        out: &mut [u8],
    ) -> Result<(), PreprocessError> {
        self.check_out(out)?;
        let (w, h) = self.decode_yuyv(yuyv, width, height, stride)?;
        if (w, h) == (self.dst_w, self.dst_h) {
            out.copy_from_slice(&self.decoded);
            return Ok(());
        }
        self.resize_decoded(out)
    }

    /// Resizes a raw `width x height` RGB image into `out` (copies when sizes match).
    pub fn process_rgb(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        out: &mut [u8],
    ) -> Result<(), PreprocessError> {
        self.check_out(out)?;
        let len = width as usize * height as usize * 3;
        if rgb.len() != len {
            return Err(PreprocessError::BufferSize {
                what: "source RGB",
                expected: len,
                got: rgb.len(),
            });
        }
        if (width, height) == (self.dst_w, self.dst_h) {
            out.copy_from_slice(rgb);
            return Ok(());
        }
        resize(
            &mut self.resizer,
            rgb,
            width,
            height,
            out,
            self.dst_w,
            self.dst_h,
        )
    }

    fn check_out(&self, out: &[u8]) -> Result<(), PreprocessError> {
        if out.len() != self.out_len() {
            return Err(PreprocessError::BufferSize {
                what: "output",
                expected: self.out_len(),
                got: out.len(),
            });
        }
        Ok(())
    }
}

fn resize(
    resizer: &mut Option<RgbResizer>,
    src: &[u8],
    sw: u32,
    sh: u32,
    out: &mut [u8],
    dw: u32,
    dh: u32,
) -> Result<(), PreprocessError> {
    if resizer.as_ref().map(RgbResizer::sizes) != Some((sw, sh, dw, dh)) {
        *resizer = Some(RgbResizer::new(sw, sh, dw, dh));
    }
    let ok = resizer.as_mut().is_some_and(|r| r.resize(src, out));
    if !ok {
        return Err(PreprocessError::Resize(format!(
            "buffers of {} and {} bytes do not fit {sw}x{sh} -> {dw}x{dh}",
            src.len(),
            out.len()
        )));
    }
    Ok(())
}

fn decode_into(jpeg: &[u8], out: &mut [u8]) -> Result<(), PreprocessError> {
    let mut dec = JpegDecoder::new_with_options(ZCursor::new(jpeg), decoder_options());
    dec.decode_headers()
        .map_err(|e| PreprocessError::Decode(format!("{e:?}")))?;
    let need = dec.output_buffer_size().unwrap_or(0);
    if need != out.len() {
        return Err(PreprocessError::BufferSize {
            what: "decode",
            expected: need,
            got: out.len(),
        });
    }
    dec.decode_into(out)
        .map_err(|e| PreprocessError::Decode(format!("{e:?}")))
}

/// The largest DCT scale denominator `k` in {1, 2, 4, 8} for a `sw x sh` JPEG and a `dw x dh`
/// output: the source must be at least `min_ratio` times the output on both sides (else 1), and
/// the decoded `ceil(sw / k) x ceil(sh / k)` must still cover the output. Always 1 when
/// `min_ratio` is 0 or the `jpeg-dct-scaling` feature is off.
pub fn dct_denominator(sw: u32, sh: u32, dw: u32, dh: u32, min_ratio: f64) -> u32 {
    if !scaled::AVAILABLE {
        return 1;
    }
    super::yuyv::box_factor(sw, sh, dw, dh, min_ratio)
}

#[cfg(feature = "jpeg-dct-scaling")]
mod scaled {
    //! libjpeg-turbo's scaled decode (the `mozjpeg` crate).
    use super::PreprocessError;

    pub const AVAILABLE: bool = true;

    /// Decodes `jpeg` at `1/denom` scale into `out` (`w * h * 3` bytes, `w x h` the scaled size).
    pub fn decode_into(jpeg: &[u8], denom: u32, w: u32, h: u32, out: &mut [u8]) -> Result<(), PreprocessError> {
        let bad = |m: String| PreprocessError::Decode(m);
        // libjpeg reports errors by unwinding out of the C code (the crate's error manager);
        // they end here as an error (resume_unwind does not run the panic hook).
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(), PreprocessError> {
            let mut d = mozjpeg::Decompress::new_mem(jpeg).map_err(|e| bad(e.to_string()))?;
            d.scale((8 / denom) as u8);
            let mut s = d.rgb().map_err(|e| bad(e.to_string()))?;
            if (s.width(), s.height()) != (w as usize, h as usize) {
                return Err(PreprocessError::BufferSize {
                    what: "scaled decode",
                    expected: w as usize * h as usize * 3,
                    got: s.width() * s.height() * 3,
                });
            }
            let got = s.read_scanlines_into(out).map_err(|e| bad(e.to_string()))?.len();
            if got != out.len() {
                return Err(bad(format!("truncated JPEG: {} of {} rows", got / (w as usize * 3), h)));
            }
            s.finish().map_err(|e| bad(e.to_string()))
        }));
        match run {
            Ok(r) => r,
            Err(payload) => {
                let msg = payload
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "libjpeg error".into());
                Err(bad(msg))
            }
        }
    }
}

#[cfg(not(feature = "jpeg-dct-scaling"))]
mod scaled {
    use super::PreprocessError;

    pub const AVAILABLE: bool = false;

    pub fn decode_into(_: &[u8], _: u32, _: u32, _: u32, _: &mut [u8]) -> Result<(), PreprocessError> {
        Err(PreprocessError::Decode("built without the jpeg-dct-scaling feature".into()))
    }
}

/// A complete JPEG ends with its end-of-image marker (0xFF 0xD9), followed only by padding if
/// any (zeros, CR, LF, spaces: some cameras pad their buffers). In entropy-coded data 0xFF is always stuffed or a restart
/// marker, so a frame cut anywhere after its header fails this check; decoders fill the missing
/// rows with grey instead of failing.
pub fn check_complete(jpeg: &[u8]) -> Result<(), PreprocessError> {
    let end = jpeg
        .iter()
        .rposition(|&b| !matches!(b, 0 | b'\r' | b'\n' | b' '))
        .map_or(0, |i| i + 1);
    if end < 4 || jpeg[end - 2..end] != [0xFF, 0xD9] {
        return Err(PreprocessError::Decode(
            "incomplete JPEG: no end-of-image marker (frame cut short)".into(),
        ));
    }
    Ok(())
}

/// Reads a JPEG's `(width, height)` from its SOF marker without decoding.
pub fn read_jpeg_size(jpeg: &[u8]) -> Result<(u32, u32), PreprocessError> {
    let bad = |m: &str| PreprocessError::Decode(m.to_string());
    if jpeg.len() < 4 || jpeg[0] != 0xFF || jpeg[1] != 0xD8 {
        return Err(bad("no JPEG start-of-image marker"));
    }
    let mut i = 2;
    while i + 4 <= jpeg.len() {
        if jpeg[i] != 0xFF {
            return Err(bad("corrupt JPEG marker stream"));
        }
        let marker = jpeg[i + 1];
        if marker == 0xFF {
            i += 1; // fill byte
            continue;
        }
        if marker == 0xD8 || (0xD0..=0xD7).contains(&marker) || marker == 0x01 {
            i += 2;
            continue;
        }
        let seg_len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        if seg_len < 2 {
            return Err(bad("corrupt JPEG segment length"));
        }
        // SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC).
        if (0xC0..=0xCF).contains(&marker) && marker != 0xC4 && marker != 0xC8 && marker != 0xCC {
            if i + 9 > jpeg.len() {
                break;
            }
            let h = u16::from_be_bytes([jpeg[i + 5], jpeg[i + 6]]) as u32;
            let w = u16::from_be_bytes([jpeg[i + 7], jpeg[i + 8]]) as u32;
            if w == 0 || h == 0 || w > MAX_SOURCE_SIDE_PX || h > MAX_SOURCE_SIDE_PX {
                return Err(PreprocessError::BadSize {
                    width: w,
                    height: h,
                });
            }
            return Ok((w, h));
        }
        if marker == 0xDA || marker == 0xD9 {
            break;
        }
        i += 2 + seg_len;
    }
    Err(bad("no JPEG frame header (SOF) found"))
}

/// Encodes an RGB image as JPEG (test and bench support; uses `image`'s encoder).
pub fn encode_jpeg(
    rgb: &[u8],
    width: u32,
    height: u32,
    quality: u8,
) -> Result<Vec<u8>, PreprocessError> {
    let mut out = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100));
    image::ImageEncoder::write_image(enc, rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| PreprocessError::Decode(format!("encode: {e}")))?;
    Ok(out)
}

/// A synthetic test scene (`width x height` RGB): sky gradient, ground, and a yellow box.
/// Deterministic in `variant`; used by tests and benches to make realistic-ish JPEGs.
pub fn synthetic_scene(width: u32, height: u32, variant: u32) -> Vec<u8> {
    let mut v = Vec::with_capacity(width as usize * height as usize * 3);
    let horizon = height / 2 + (variant % 7) * height / 40;
    let bx = (variant * 13) % width.max(1);
    for y in 0..height {
        for x in 0..width {
            let px = if y < horizon {
                let t = y as f32 / horizon.max(1) as f32;
                [(120.0 + 80.0 * t) as u8, (170.0 + 50.0 * t) as u8, 235]
            } else {
                let n = ((x * 31 + y * 17 + variant * 7) % 23) as u8;
                [60 + n, 110 + n, 40 + n / 2]
            };
            let in_box = x >= bx
                && x < bx + width / 8
                && y >= horizon.saturating_sub(height / 12)
                && y < horizon + height / 24;
            let px = if in_box { [230, 200, 30] } else { px };
            v.extend_from_slice(&px);
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_and_resizes_a_jpeg() {
        let rgb = synthetic_scene(160, 120, 3);
        let jpeg = encode_jpeg(&rgb, 160, 120, 90).unwrap();
        assert_eq!(read_jpeg_size(&jpeg).unwrap(), (160, 120));
        let mut p = Preprocessor::new(160, 120, 80, 60);
        let mut out = vec![0u8; 80 * 60 * 3];
        p.process(&jpeg, &mut out).unwrap();
        // Compare against a plain box-average of the original at 2x2 (JPEG + filter tolerance).
        let mut max_err = 0i32;
        let mut sum_err = 0f64;
        for y in 0..60 {
            for x in 0..80 {
                for c in 0..3 {
                    let mut s = 0i32;
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        s += rgb[((2 * y + dy) * 160 + 2 * x + dx) * 3 + c] as i32;
                    }
                    let e = (out[(y * 80 + x) * 3 + c] as i32 - s / 4).abs();
                    max_err = max_err.max(e);
                    sum_err += e as f64;
                }
            }
        }
        let mean_err = sum_err / (80.0 * 60.0 * 3.0);
        assert!(mean_err < 6.0, "mean error {mean_err}");
        assert!(max_err < 90, "max error {max_err}");
    }

    #[test]
    fn same_size_decodes_directly() {
        let rgb = synthetic_scene(64, 48, 1);
        let jpeg = encode_jpeg(&rgb, 64, 48, 95).unwrap();
        let mut p = Preprocessor::new(64, 48, 64, 48);
        let mut out = vec![0u8; 64 * 48 * 3];
        p.process(&jpeg, &mut out).unwrap();
        let mean_err: f64 = out
            .iter()
            .zip(&rgb)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / out.len() as f64;
        assert!(mean_err < 4.0, "{mean_err}");
    }

    #[test]
    fn adapts_to_another_source_size() {
        let mut p = Preprocessor::new(640, 480, 32, 32);
        let mut out = vec![0u8; 32 * 32 * 3];
        for (w, h) in [(100, 80), (64, 64), (100, 80)] {
            let jpeg = encode_jpeg(&synthetic_scene(w, h, 0), w, h, 80).unwrap();
            p.process(&jpeg, &mut out).unwrap();
            assert_eq!(p.src_size(), (w, h));
        }
    }

    #[test]
    fn bad_jpegs_are_errors_not_panics() {
        let mut p = Preprocessor::new(64, 48, 32, 24);
        let mut out = vec![0u8; 32 * 24 * 3];
        let jpeg = encode_jpeg(&synthetic_scene(64, 48, 2), 64, 48, 80).unwrap();
        assert!(p.process(b"", &mut out).is_err());
        assert!(p.process(b"\xff\xd8\xff", &mut out).is_err());
        assert!(p.process(b"GIF89a....", &mut out).is_err());
        // Truncations at many points and corrupted bytes: error or a decoded (damaged) image,
        // never a panic.
        for cut in (0..jpeg.len()).step_by(37) {
            let _ = p.process(&jpeg[..cut], &mut out);
        }
        let mut bad = jpeg.clone();
        for i in (20..bad.len()).step_by(11) {
            bad[i] ^= 0x5A;
        }
        let _ = p.process(&bad, &mut out);
        // Wrong output size is reported.
        let mut small = vec![0u8; 10];
        assert!(matches!(
            p.process(&jpeg, &mut small),
            Err(PreprocessError::BufferSize { .. })
        ));
        // Still works afterwards.
        p.process(&jpeg, &mut out).unwrap();
    }

    #[test]
    fn raw_rgb_resize() {
        let rgb = synthetic_scene(50, 40, 4);
        let mut p = Preprocessor::new(50, 40, 25, 20);
        let mut out = vec![0u8; 25 * 20 * 3];
        p.process_rgb(&rgb, 50, 40, &mut out).unwrap();
        assert!(p.process_rgb(&rgb[..10], 50, 40, &mut out).is_err());
        let mut same = Preprocessor::new(50, 40, 50, 40);
        let mut out2 = vec![0u8; 50 * 40 * 3];
        same.process_rgb(&rgb, 50, 40, &mut out2).unwrap();
        assert_eq!(out2, rgb);
    }

    #[test]
    fn dct_scale_is_the_largest_that_still_covers_the_model_input() {
        let on = scaled::AVAILABLE;
        let k = |sw, sh, dw, dh, r| dct_denominator(sw, sh, dw, dh, r);
        // A 640x480 camera for a 96 px model: 1/4 (160x120); 1/8 would be 80x60 < 96.
        assert_eq!(k(640, 480, 96, 96, 3.0), if on { 4 } else { 1 });
        assert_eq!(k(640, 480, 32, 32, 3.0), if on { 8 } else { 1 });
        assert_eq!(k(1280, 720, 224, 224, 3.0), if on { 2 } else { 1 });
        // The simulator's 224x224 for a 96 px model (2.33x) decodes in full, as in training.
        assert_eq!(k(224, 224, 96, 96, 3.0), 1);
        assert_eq!(k(224, 224, 96, 96, 2.0), if on { 2 } else { 1 });
        // Disabled, degenerate and too-small inputs.
        assert_eq!(k(640, 480, 96, 96, 0.0), 1);
        assert_eq!(k(640, 480, 96, 96, f64::NAN), 1);
        assert_eq!(k(640, 480, 0, 0, 3.0), 1);
        assert_eq!(k(100, 80, 96, 96, 1.0), 1);
        // Odd sizes round up like libjpeg's scaled output (ceil).
        assert_eq!(k(767, 385, 96, 96, 3.0), if on { 4 } else { 1 });
    }

    /// Mean absolute difference between two images of equal size.
    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.len() as f64
    }

    #[test]
    fn a_dct_scaled_decode_matches_the_full_decode_and_resize() {
        if !scaled::AVAILABLE {
            return;
        }
        let (w, h) = (640, 480);
        let mut full = Preprocessor::new(w, h, 96, 96);
        let mut fast = Preprocessor::new(w, h, 96, 96);
        fast.set_dct_min_ratio(3.0);
        let (mut a, mut b) = (vec![0u8; 96 * 96 * 3], vec![0u8; 96 * 96 * 3]);
        for seed in 0..4 {
            let jpeg = encode_jpeg(&synthetic_scene(w, h, seed), w, h, 85).unwrap();
            full.process(&jpeg, &mut a).unwrap();
            fast.process(&jpeg, &mut b).unwrap();
            assert_eq!(full.last_dct_denominator(), 1);
            assert_eq!(fast.last_dct_denominator(), 4);
            assert_eq!(fast.src_size(), (160, 120));
            let d = mean_abs_diff(&a, &b);
            assert!(d < 3.0, "seed {seed}: mean |full - scaled| = {d}");
        }
        // A frame of another size on the same preprocessor adapts (and below the ratio decodes
        // in full).
        let jpeg = encode_jpeg(&synthetic_scene(200, 150, 1), 200, 150, 85).unwrap();
        fast.process(&jpeg, &mut b).unwrap();
        assert_eq!((fast.last_dct_denominator(), fast.src_size()), (1, (200, 150)));
    }

    /// libjpeg-turbo's scaled decode gives the same bits on its SIMD paths (NEON on ARM;
    /// SSE2/AVX2 on x86 when built with nasm) as on its C code, so a build with or without nasm
    /// flies the same flight. The digests were recorded on x86 with the SIMD paths, and the test
    /// passes on a C-only build of the same code (mozjpeg-sys rebuilt without nasm;
    /// reports/2026-12-23-frame-path/run.sh does both).
    #[test]
    fn scaled_decode_bits_are_the_recorded_ones_on_simd_and_c_paths() {
        if !scaled::AVAILABLE {
            return;
        }
        let (w, h) = (640u32, 480u32);
        let jpeg = encode_jpeg(&synthetic_scene(w, h, 3), w, h, 85).unwrap();
        let mut got = Vec::new();
        for denom in [2u32, 4, 8] {
            let (sw, sh) = (w.div_ceil(denom), h.div_ceil(denom));
            let mut out = vec![0u8; (sw * sh * 3) as usize];
            scaled::decode_into(&jpeg, denom, sw, sh, &mut out).unwrap();
            got.push((denom, crate::policy::sha256_hex(&out)[..16].to_string()));
        }
        let want: Vec<(u32, String)> = RECORDED_SCALED_DECODE
            .iter()
            .map(|(d, h)| (*d, h.to_string()))
            .collect();
        assert_eq!(got, want, "the JPEG itself: {}", &crate::policy::sha256_hex(&jpeg)[..16]);
    }

    /// See [`scaled_decode_bits_are_the_recorded_ones_on_simd_and_c_paths`].
    const RECORDED_SCALED_DECODE: [(u32, &str); 3] =
        [(2, "db0601d206f7d7ef"), (4, "41abc296b45c22fd"), (8, "2b8cf0e2f662d610")];

    #[test]
    fn bad_jpegs_on_the_scaled_path_are_errors_not_panics() {
        let (w, h) = (320, 240);
        let mut p = Preprocessor::new(w, h, 32, 24);
        p.set_dct_min_ratio(3.0);
        let mut out = vec![0u8; 32 * 24 * 3];
        let jpeg = encode_jpeg(&synthetic_scene(w, h, 2), w, h, 80).unwrap();
        p.process(&jpeg, &mut out).unwrap();
        assert_eq!(p.last_dct_denominator(), if scaled::AVAILABLE { 8 } else { 1 });
        // Truncated after the header, corrupted entropy data, a lying SOF: errors or a damaged
        // image, never a panic (libjpeg's errors unwind out of the C code into an error).
        for cut in (200..jpeg.len()).step_by(53) {
            let _ = p.process(&jpeg[..cut], &mut out);
        }
        let mut bad = jpeg.clone();
        for i in (300..bad.len()).step_by(7) {
            bad[i] ^= 0xA5;
        }
        let _ = p.process(&bad, &mut out);
        // Header intact, scan data replaced by garbage markers.
        let sos = jpeg.windows(2).position(|m| m == [0xFF, 0xDA]).unwrap();
        let mut garbage = jpeg[..sos].to_vec();
        garbage.extend_from_slice(&[0xFF, 0xDA, 0x00, 0x02, 0xFF, 0xC0, 0x00, 0x01]);
        assert!(p.process(&garbage, &mut out).is_err());
        // Still decodes a good frame afterwards.
        p.process(&jpeg, &mut out).unwrap();
    }

    #[test]
    fn a_jpeg_cut_short_is_a_bad_frame() {
        let jpeg = encode_jpeg(&synthetic_scene(160, 120, 4), 160, 120, 85).unwrap();
        for ratio in [0.0, 1.0] {
            let mut p = Preprocessor::new(160, 120, 40, 30);
            p.set_dct_min_ratio(ratio);
            let mut out = vec![0u8; 40 * 30 * 3];
            p.process(&jpeg, &mut out).unwrap();
            // Cut anywhere after the header (half a frame, all but the last byte): refused.
            for cut in [jpeg.len() / 2, jpeg.len() - 1, jpeg.len() - 2, 700] {
                let e = p.process(&jpeg[..cut], &mut out).unwrap_err();
                assert!(e.to_string().contains("end-of-image"), "{cut}: {e}");
                assert!(p.decode(&jpeg[..cut]).is_err());
            }
            // Padding after the marker is accepted.
            let mut padded = jpeg.clone();
            padded.extend_from_slice(b"\r\n");
            padded.extend_from_slice(&[0u8; 300]);
            p.process(&padded, &mut out).unwrap();
            // Garbage after the marker is not a complete frame either.
            let mut trailing = jpeg.clone();
            trailing.extend_from_slice(b"xyz");
            assert!(p.process(&trailing, &mut out).is_err());
        }
    }
}
