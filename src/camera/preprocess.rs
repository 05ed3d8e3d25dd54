//! JPEG decode and resize to the model's input, into reused buffers.
//!
//! Decoding uses zune-jpeg (the decoder `image` uses) writing into a buffer kept between frames
//! (the decoder itself makes 4 small allocations per frame for its tables and MCU rows);
//! resizing uses [`RgbResizer`] (antialiased bilinear, like PIL's `BILINEAR`), whose tables are
//! built once per source size, so it allocates nothing per frame. A frame already at the
//! model's size is decoded straight into the output.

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
}

/// Decodes JPEG (or takes raw RGB) and resizes it to `dst_w x dst_h` RGB.
pub struct Preprocessor {
    dst_w: u32,
    dst_h: u32,
    src_w: u32,
    src_h: u32,
    decoded: Vec<u8>,
    resizer: Option<RgbResizer>,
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
        }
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

    /// Decodes `jpeg` and resizes it into `out` (`dst_w * dst_h * 3` bytes).
    pub fn process(&mut self, jpeg: &[u8], out: &mut [u8]) -> Result<(), PreprocessError> {
        self.check_out(out)?;
        let (w, h) = read_jpeg_size(jpeg)?;
        if (w, h) == (self.dst_w, self.dst_h) {
            // Already model-sized: decode straight into the output.
            decode_into(jpeg, out)?;
            self.src_w = w;
            self.src_h = h;
            return Ok(());
        }
        self.decode(jpeg)?;
        self.resize_decoded(out)
    }

    /// Decodes `jpeg` into the internal buffer; returns its `(width, height)`.
    pub fn decode(&mut self, jpeg: &[u8]) -> Result<(u32, u32), PreprocessError> {
        let (w, h) = read_jpeg_size(jpeg)?;
        let len = w as usize * h as usize * 3;
        if self.decoded.len() != len {
            if (w, h) != (self.src_w, self.src_h) {
                log::info!(
                    "camera frames are {w}x{h} (expected {}x{}); adapting",
                    self.src_w,
                    self.src_h
                );
            }
            self.decoded.resize(len, 0);
        }
        decode_into(jpeg, &mut self.decoded)?;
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
}
