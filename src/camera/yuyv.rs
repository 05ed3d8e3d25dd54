//! Packed YUYV (YUV 4:2:2, BT.601 limited range: what V4L2 USB cameras deliver raw) to RGB8,
//! in full or box-reduced by 2, 4 or 8 in the same pass.
//!
//! A raw frame has no entropy coding to undo, so its cost is reading the bytes and converting
//! the colours. Converting every pixel of a 640x480 frame and then resizing it to a 96 x 96
//! model input throws most of that work away; [`yuyv_to_rgb_box`] averages each `k x k` block's
//! luma (and the block's chroma samples) first and converts once per output pixel, like a JPEG
//! decoded at `1/k` DCT scale. The colour conversion is affine, so averaging before it differs
//! from averaging after it only by rounding and by the clamp of out-of-gamut pixels.
//! [`box_factor`] chooses `k` by the rule of the JPEG path (`camera.jpeg_dct_min_ratio`).
//! Nothing here allocates: the caller owns every buffer.

/// Why a YUYV frame could not be converted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum YuyvError {
    /// The width is odd (YUYV pairs pixels), a side is 0, or the factor is not 1, 2, 4 or 8.
    #[error("YUYV {width}x{height} with box factor {factor}: width must be even and > 0, height > 0, factor 1, 2, 4 or 8")]
    BadGeometry {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Box factor asked for.
        factor: u32,
    },
    /// A buffer is too short (source) or not the output size.
    #[error("{what} buffer has {got} bytes, expected {expected}")]
    BufferSize {
        /// Which buffer.
        what: &'static str,
        /// Expected length (the minimum, for the source).
        expected: usize,
        /// Actual length.
        got: usize,
    },
}

/// Output size of a `width x height` frame reduced by `factor`: `ceil(width / factor) x
/// ceil(height / factor)` (partial blocks at the right and bottom edges average what they hold).
pub fn reduced_size(width: u32, height: u32, factor: u32) -> (u32, u32) {
    (width.div_ceil(factor.max(1)), height.div_ceil(factor.max(1)))
}

/// The largest box factor `k` in {1, 2, 4, 8} for a `sw x sh` source and a `dw x dh` output: the
/// source must be at least `min_ratio` times the output on both sides (else 1), and the reduced
/// `ceil(sw / k) x ceil(sh / k)` must still cover the output. 1 when `min_ratio` is not > 0.
/// The JPEG path's DCT scale follows the same rule.
pub fn box_factor(sw: u32, sh: u32, dw: u32, dh: u32, min_ratio: f64) -> u32 {
    if !(min_ratio > 0.0) || dw == 0 || dh == 0 {
        return 1;
    }
    if f64::from(sw) < min_ratio * f64::from(dw) || f64::from(sh) < min_ratio * f64::from(dh) {
        return 1;
    }
    [8u32, 4, 2]
        .into_iter()
        .find(|&k| sw.div_ceil(k) >= dw && sh.div_ceil(k) >= dh)
        .unwrap_or(1)
}

/// BT.601 limited-range YUV to RGB8, 8-bit fixed point (the coefficients V4L2 documents).
#[inline(always)]
fn px(y: i32, u: i32, v: i32, out: &mut [u8]) {
    let c = (y - 16).max(0) * 298;
    let d = u - 128;
    let e = v - 128;
    out[0] = ((c + 409 * e + 128) >> 8).clamp(0, 255) as u8;
    out[1] = ((c - 100 * d - 208 * e + 128) >> 8).clamp(0, 255) as u8;
    out[2] = ((c + 516 * d + 128) >> 8).clamp(0, 255) as u8;
}

fn check(
    yuyv: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    factor: u32,
    rgb: &[u8],
) -> Result<(usize, usize), YuyvError> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || w % 2 != 0 || ![1, 2, 4, 8].contains(&factor) {
        return Err(YuyvError::BadGeometry {
            width,
            height,
            factor,
        });
    }
    let stride = stride.max(w * 2);
    let need = stride * (h - 1) + w * 2;
    if yuyv.len() < need {
        return Err(YuyvError::BufferSize {
            what: "YUYV source",
            expected: need,
            got: yuyv.len(),
        });
    }
    let (ow, oh) = reduced_size(width, height, factor);
    let out = ow as usize * oh as usize * 3;
    if rgb.len() != out {
        return Err(YuyvError::BufferSize {
            what: "RGB output",
            expected: out,
            got: rgb.len(),
        });
    }
    Ok((w, stride))
}

/// Converts packed YUYV to RGB8, pixel for pixel. `yuyv` holds `height` rows of `stride` bytes
/// (at least `width * 2`; a smaller `stride` means `width * 2`), `rgb` is `width * height * 3`.
pub fn yuyv_to_rgb(
    yuyv: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    rgb: &mut [u8],
) -> Result<(), YuyvError> {
    let (w, stride) = check(yuyv, width, height, stride, 1, rgb)?;
    for row in 0..height as usize {
        let src = &yuyv[row * stride..row * stride + w * 2];
        let dst = &mut rgb[row * w * 3..(row + 1) * w * 3];
        for (q, o) in src.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            let (y0, u, y1, v) = (q[0] as i32, q[1] as i32, q[2] as i32, q[3] as i32);
            px(y0, u, v, &mut o[0..3]);
            px(y1, u, v, &mut o[3..6]);
        }
    }
    Ok(())
}

/// Converts packed YUYV to RGB8 reduced by `factor` (1, 2, 4 or 8) in one pass: each output
/// pixel is the colour of its `factor x factor` block's mean luma and mean chroma. `scratch`
/// holds at least `2 * width` column sums (kept by the caller, so nothing is allocated per
/// frame); `rgb` is [`reduced_size`] `* 3` bytes. Factor 1 is [`yuyv_to_rgb`].
///
/// Each band of `factor` rows is first summed byte by byte into `scratch` (a vertical add of
/// whole rows, which the compiler vectorizes), then every block's Y, U and V are summed across
/// its columns once per band, and converted once per output pixel.
pub fn yuyv_to_rgb_box(
    yuyv: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    factor: u32,
    scratch: &mut [u16],
    rgb: &mut [u8],
) -> Result<(), YuyvError> {
    if factor == 1 {
        return yuyv_to_rgb(yuyv, width, height, stride, rgb);
    }
    let (w, stride) = check(yuyv, width, height, stride, factor, rgb)?;
    let k = factor as usize;
    let (ow, oh) = reduced_size(width, height, factor);
    let (ow, oh) = (ow as usize, oh as usize);
    let row_bytes = w * 2;
    if scratch.len() < row_bytes {
        return Err(YuyvError::BufferSize {
            what: "scratch",
            expected: row_bytes,
            got: scratch.len(),
        });
    }
    let cols = &mut scratch[..row_bytes];
    let h = height as usize;
    // One block row is k pixels, k / 2 YUYV quads (k is even, so every block starts on a quad;
    // the last block of a row may be narrower, but holds whole quads since the width is even).
    let block_bytes = k * 2;
    for oy in 0..oh {
        let (y0, y1) = (oy * k, ((oy + 1) * k).min(h));
        // At most 8 rows of 255: the u16 sums cannot overflow.
        cols.fill(0);
        for row in y0..y1 {
            let src = &yuyv[row * stride..row * stride + row_bytes];
            for (c, &b) in cols.iter_mut().zip(src) {
                *c += b as u16;
            }
        }
        let rows = (y1 - y0) as u32;
        let out = &mut rgb[oy * ow * 3..(oy + 1) * ow * 3];
        // Whole blocks of a whole band: unrolled for the factor, shifts for the means.
        let (cols, out) = if rows as usize == k {
            let whole = w / k;
            match k {
                2 => band_whole::<2>(&cols[..whole * 4], &mut out[..whole * 3]),
                4 => band_whole::<4>(&cols[..whole * 8], &mut out[..whole * 3]),
                _ => band_whole::<8>(&cols[..whole * 16], &mut out[..whole * 3]),
            }
            (&cols[whole * block_bytes..], &mut out[whole * 3..])
        } else {
            (&cols[..], &mut out[..])
        };
        for (blk, o) in cols.chunks(block_bytes).zip(out.chunks_exact_mut(3)) {
            let (mut sy, mut su, mut sv) = (0u32, 0u32, 0u32);
            for q in blk.chunks_exact(4) {
                sy += q[0] as u32 + q[2] as u32;
                su += q[1] as u32;
                sv += q[3] as u32;
            }
            // Rounded means (only edge blocks come here: a division each is cheap enough).
            let n_y = (blk.len() / 2) as u32 * rows;
            let n_c = n_y / 2;
            let (y, u, v) = ((sy + n_y / 2) / n_y, (su + n_c / 2) / n_c, (sv + n_c / 2) / n_c);
            px(y as i32, u as i32, v as i32, o);
        }
    }
    Ok(())
}

/// One band's whole `K x K` blocks: `cols` holds the band's column sums of `K` rows, `2 * K`
/// per block; `out` one RGB pixel per block.
#[inline(always)]
fn band_whole<const K: usize>(cols: &[u16], out: &mut [u8]) {
    let sh_y = (K * K).trailing_zeros();
    let sh_c = sh_y - 1;
    let (half_y, half_c) = ((K * K / 2) as u32, (K * K / 4) as u32);
    for (blk, o) in cols.chunks_exact(2 * K).zip(out.chunks_exact_mut(3)) {
        let (mut sy, mut su, mut sv) = (0u32, 0u32, 0u32);
        for q in 0..K / 2 {
            sy += blk[4 * q] as u32 + blk[4 * q + 2] as u32;
            su += blk[4 * q + 1] as u32;
            sv += blk[4 * q + 3] as u32;
        }
        px(((sy + half_y) >> sh_y) as i32, ((su + half_c) >> sh_c) as i32, ((sv + half_c) >> sh_c) as i32, o);
    }
}

/// RGB8 to packed YUYV (BT.601 limited range; each pixel pair's chroma is the mean of the two),
/// the inverse of [`yuyv_to_rgb`] up to rounding and chroma subsampling: for tests and for the
/// benchmark's raw-camera frames. `width` must be even.
pub fn rgb_to_yuyv(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    assert!(w % 2 == 0 && rgb.len() == w * h * 3, "rgb_to_yuyv: {w}x{h}, {} bytes", rgb.len());
    let mut out = Vec::with_capacity(w * h * 2);
    for p in rgb.chunks_exact(6) {
        let yuv = |r: i32, g: i32, b: i32| {
            (
                ((66 * r + 129 * g + 25 * b + 128) >> 8) + 16,
                ((-38 * r - 74 * g + 112 * b + 128) >> 8) + 128,
                ((112 * r - 94 * g - 18 * b + 128) >> 8) + 128,
            )
        };
        let (y0, u0, v0) = yuv(p[0] as i32, p[1] as i32, p[2] as i32);
        let (y1, u1, v1) = yuv(p[3] as i32, p[4] as i32, p[5] as i32);
        let c = |x: i32| x.clamp(0, 255) as u8;
        out.extend_from_slice(&[c(y0), c((u0 + u1 + 1) >> 1), c(y1), c((v0 + v1 + 1) >> 1)]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::resize::RgbResizer;

    #[test]
    fn yuyv_converts_known_colours() {
        // White, black, and mid grey pairs; then a saturated red-ish chroma.
        let yuyv = [235u8, 128, 235, 128, 16, 128, 16, 128, 126, 128, 126, 128, 81, 90, 81, 240];
        let mut rgb = [0u8; 8 * 3];
        yuyv_to_rgb(&yuyv, 8, 1, 16, &mut rgb).unwrap();
        assert_eq!(&rgb[0..6], &[255, 255, 255, 255, 255, 255]);
        assert_eq!(&rgb[6..12], &[0, 0, 0, 0, 0, 0]);
        assert!(rgb[12..18].iter().all(|&v| (v as i32 - 128).abs() <= 2));
        assert!(rgb[18] > 200 && rgb[19] < 40 && rgb[20] < 40, "{:?}", &rgb[18..21]);
        assert!(yuyv_to_rgb(&yuyv[..10], 8, 1, 16, &mut rgb).is_err());
    }

    #[test]
    fn rgb_round_trips_through_yuyv_within_rounding() {
        let rgb = crate::camera::preprocess::synthetic_scene(64, 48, 3);
        let yuyv = rgb_to_yuyv(&rgb, 64, 48);
        let mut back = vec![0u8; rgb.len()];
        yuyv_to_rgb(&yuyv, 64, 48, 0, &mut back).unwrap();
        // Chroma is shared by each pixel pair, so edges between pairs blur a little.
        let mean: f64 = rgb.iter().zip(&back).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / rgb.len() as f64;
        println!("RGB -> YUYV -> RGB: mean abs difference {mean:.3}");
        assert!(mean < 2.0, "mean abs difference {mean}");
    }

    #[test]
    fn box_of_a_flat_frame_is_the_same_colour_at_every_factor() {
        let (w, h) = (40u32, 30u32);
        let yuyv: Vec<u8> = (0..w * h / 2).flat_map(|_| [120u8, 100, 120, 170]).collect();
        let mut full = vec![0u8; (w * h * 3) as usize];
        yuyv_to_rgb(&yuyv, w, h, 0, &mut full).unwrap();
        for k in [2u32, 4, 8] {
            let (ow, oh) = reduced_size(w, h, k);
            let mut out = vec![0u8; (ow * oh * 3) as usize];
            let mut sums = vec![0u16; w as usize * 2];
            yuyv_to_rgb_box(&yuyv, w, h, 0, k, &mut sums, &mut out).unwrap();
            // 40 x 30 at k = 8 leaves partial blocks (30 = 3 x 8 + 6): they average what they hold.
            assert!(out.chunks_exact(3).all(|p| p == &full[0..3]), "k = {k}: {:?}", &out[..6]);
        }
    }

    #[test]
    fn a_box_reduction_matches_converting_in_full_then_averaging() {
        let (w, h) = (640u32, 480u32);
        let rgb = crate::camera::preprocess::synthetic_scene(w, h, 5);
        let yuyv = rgb_to_yuyv(&rgb, w, h);
        let mut full = vec![0u8; rgb.len()];
        yuyv_to_rgb(&yuyv, w, h, 0, &mut full).unwrap();
        for k in [2u32, 4, 8] {
            let (ow, oh) = reduced_size(w, h, k);
            let mut boxed = vec![0u8; (ow * oh * 3) as usize];
            let mut sums = vec![0u16; w as usize * 2];
            yuyv_to_rgb_box(&yuyv, w, h, 0, k, &mut sums, &mut boxed).unwrap();
            // Reference: convert every pixel, then the k x k mean of the RGB values.
            let mut worst = 0i32;
            let mut total = 0f64;
            for oy in 0..oh as usize {
                for ox in 0..ow as usize {
                    for ch in 0..3 {
                        let mut s = 0u32;
                        for y in oy * k as usize..(oy + 1) * k as usize {
                            for x in ox * k as usize..(ox + 1) * k as usize {
                                s += full[(y * w as usize + x) * 3 + ch] as u32;
                            }
                        }
                        let mean = (s as f64 / (k * k) as f64).round() as i32;
                        let d = (mean - boxed[(oy * ow as usize + ox) * 3 + ch] as i32).abs();
                        worst = worst.max(d);
                        total += d as f64;
                    }
                }
            }
            let mean = total / boxed.len() as f64;
            println!("k = {k}: mean abs difference {mean:.3}, worst {worst}");
            // Rounding of the means, and the clamp where a block mixes in-gamut and clipped pixels.
            assert!(mean < 0.6 && worst <= 8, "k = {k}: mean {mean}, worst {worst}");
        }
    }

    #[test]
    fn a_box_reduced_then_resized_frame_is_close_to_the_full_path() {
        // The pilot's 640x480 raw camera for a 96 x 96 model: box 4 (160 x 120) then the
        // antialiased resize, against converting all 307,200 pixels and resizing those.
        let (w, h) = (640u32, 480u32);
        let rgb = crate::camera::preprocess::synthetic_scene(w, h, 7);
        let yuyv = rgb_to_yuyv(&rgb, w, h);
        assert_eq!(box_factor(w, h, 96, 96, 3.0), 4);
        let mut full = vec![0u8; rgb.len()];
        yuyv_to_rgb(&yuyv, w, h, 0, &mut full).unwrap();
        let mut a = vec![0u8; 96 * 96 * 3];
        assert!(RgbResizer::new(w, h, 96, 96).resize(&full, &mut a));
        let mut small = vec![0u8; 160 * 120 * 3];
        let mut sums = vec![0u16; 640 * 2];
        yuyv_to_rgb_box(&yuyv, w, h, 0, 4, &mut sums, &mut small).unwrap();
        let mut b = vec![0u8; 96 * 96 * 3];
        assert!(RgbResizer::new(160, 120, 96, 96).resize(&small, &mut b));
        let mean: f64 = a.iter().zip(&b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.len() as f64;
        println!("96 x 96 from box 4 against the full path: mean abs difference {mean:.3}");
        assert!(mean < 1.0, "mean abs difference {mean}");
    }

    /// The box reduction written plainly: every block's samples summed in nested loops, the
    /// rounded means by division.
    fn reference_box(yuyv: &[u8], w: usize, h: usize, k: usize) -> Vec<u8> {
        let (ow, oh) = (w.div_ceil(k), h.div_ceil(k));
        let mut out = vec![0u8; ow * oh * 3];
        for oy in 0..oh {
            for ox in 0..ow {
                let (mut sy, mut su, mut sv, mut n) = (0u32, 0u32, 0u32, 0u32);
                for y in oy * k..((oy + 1) * k).min(h) {
                    for x in (ox * k..((ox + 1) * k).min(w)).step_by(2) {
                        let q = &yuyv[y * w * 2 + x * 2..y * w * 2 + x * 2 + 4];
                        sy += q[0] as u32 + q[2] as u32;
                        su += q[1] as u32;
                        sv += q[3] as u32;
                        n += 1;
                    }
                }
                let (ny, nc) = (2 * n, n);
                let o = &mut out[(oy * ow + ox) * 3..(oy * ow + ox) * 3 + 3];
                px(((sy + ny / 2) / ny) as i32, ((su + nc / 2) / nc) as i32, ((sv + nc / 2) / nc) as i32, o);
            }
        }
        out
    }

    #[test]
    fn the_unrolled_box_gives_the_plain_reference_bits_with_partial_blocks_too() {
        for (w, h) in [(640u32, 480u32), (44, 30), (642, 482), (20, 3)] {
            let rgb = crate::camera::preprocess::synthetic_scene(w, h, 2);
            let yuyv = rgb_to_yuyv(&rgb, w, h);
            for k in [2u32, 4, 8] {
                let (ow, oh) = reduced_size(w, h, k);
                let mut out = vec![0u8; (ow * oh * 3) as usize];
                let mut sums = vec![0u16; w as usize * 2];
                yuyv_to_rgb_box(&yuyv, w, h, 0, k, &mut sums, &mut out).unwrap();
                assert!(out == reference_box(&yuyv, w as usize, h as usize, k as usize), "{w}x{h}, k = {k}");
            }
        }
    }

    #[test]
    fn the_box_factor_follows_the_jpeg_rule() {
        assert_eq!(box_factor(640, 480, 96, 96, 3.0), 4);
        assert_eq!(box_factor(640, 480, 224, 224, 3.0), 1); // 480 < 3 x 224
        assert_eq!(box_factor(1280, 720, 96, 96, 3.0), 4); // 720 / 8 = 90 < 96
        assert_eq!(box_factor(640, 480, 96, 96, 0.0), 1);
        assert_eq!(box_factor(224, 224, 96, 96, 3.0), 1);
    }

    #[test]
    fn bad_geometry_and_short_buffers_are_errors() {
        let yuyv = vec![0u8; 64 * 2 * 8];
        let mut sums = vec![0u16; 64 * 2];
        let mut out = vec![0u8; 16 * 2 * 3];
        assert!(yuyv_to_rgb_box(&yuyv, 64, 8, 0, 4, &mut sums, &mut out).is_ok());
        assert!(matches!(yuyv_to_rgb_box(&yuyv, 63, 8, 0, 4, &mut sums, &mut out), Err(YuyvError::BadGeometry { .. })));
        assert!(matches!(yuyv_to_rgb_box(&yuyv, 64, 8, 0, 3, &mut sums, &mut out), Err(YuyvError::BadGeometry { .. })));
        assert!(matches!(yuyv_to_rgb_box(&yuyv[..100], 64, 8, 0, 4, &mut sums, &mut out), Err(YuyvError::BufferSize { .. })));
        assert!(matches!(yuyv_to_rgb_box(&yuyv, 64, 8, 0, 4, &mut sums[..3], &mut out), Err(YuyvError::BufferSize { .. })));
        assert!(matches!(yuyv_to_rgb_box(&yuyv, 64, 8, 0, 4, &mut sums, &mut out[..9]), Err(YuyvError::BufferSize { .. })));
        // A longer stride (padded rows) is read row by row.
        let padded = vec![0u8; 160 * 8];
        assert!(yuyv_to_rgb_box(&padded, 64, 8, 160, 4, &mut sums, &mut out).is_ok());
    }
}
