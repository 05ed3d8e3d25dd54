//! A baseline JPEG encoder for the camera server that writes **byte for byte** what
//! `image::codecs::jpeg::JpegEncoder` writes for an RGB8 frame (4:4:4, the standard Huffman
//! tables, its quality scaling), about 4x faster.
//!
//! Why byte-identical: a lockstep flight is a pure function of the frames the pilot decodes, so
//! an encoder that changed one byte would change every recorded flight and every report. The
//! speed comes from the work around the same arithmetic, not from other arithmetic:
//! - the headers (SOI, JFIF, DQT, SOF0, DHT, SOS) are `image`'s own, produced once per frame
//!   size by encoding a blank frame with it, and the quantization and Huffman tables are read
//!   back from those headers (so they cannot drift from the crate's);
//! - the colour conversion is the same 16-bit fixed-point BT.601 formula on whole rows;
//! - the forward DCT is the same integer transform (`image`'s port of IJG's `jfdctint.c`,
//!   including its rounding constants: this software is based in part on the work of the
//!   Independent JPEG Group);
//! - quantization is the same f32 division, rounded half away from zero by an exact inline
//!   rule instead of a `roundf` call per coefficient;
//! - entropy coding uses a 64-bit bit buffer and writes bytes (with 0xFF stuffing) into the
//!   reused output `Vec` instead of one `write_all` per byte.
//!
//! `tests::bytes_equal_the_image_crate_encoder` checks the identity on many frames, sizes
//! (including sizes that are not multiples of 8) and qualities.

/// Zigzag position -> natural (row-major) index of an 8x8 block.
const UNZIGZAG: [u8; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27,
    20, 13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58,
    59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
];

/// Why a frame could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum JpegError {
    /// Zero or more than 65535 pixels on a side.
    #[error("frame size {0}x{1} cannot be a JPEG (1..=65535 per side)")]
    Size(u32, u32),
    /// The RGB buffer does not hold `width * height * 3` bytes.
    #[error("RGB buffer has {got} bytes, a {width}x{height} frame needs {expected}")]
    Buffer {
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// The reference encoder failed on the header frame.
    #[error("header: {0}")]
    Header(String),
}

/// A Huffman code table: (length, code) per symbol.
type HuffLut = [(u8, u16); 256];

/// Headers and tables for one frame size and quality.
#[derive(Clone)]
struct Layout {
    width: u32,
    height: u32,
    quality: u8,
    /// Everything before the entropy-coded data (through the SOS segment).
    header: Vec<u8>,
    /// Quantization divisors in natural order: luma, chroma.
    q: [[f32; 64]; 2],
    /// DC and AC tables: luma, chroma.
    dc: [Box<HuffLut>; 2],
    ac: [Box<HuffLut>; 2],
}

/// The camera server's encoder; keeps the headers and tables of the last frame size.
#[derive(Default)]
pub struct FrameEncoder {
    layout: Option<Layout>,
    /// Y, Cb, Cr planes of the current 8-row stripe (width rounded up to 8, edge-replicated).
    planes: [Vec<u8>; 3],
}

impl FrameEncoder {
    /// A new encoder (tables are built on the first frame).
    pub fn new() -> Self {
        Self::default()
    }

    /// Encodes a `width x height` RGB8 frame (row-major, top row first) at `quality`
    /// (clamped to 1..=100) into `out` (cleared first; its capacity is reused).
    pub fn encode(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        quality: u8,
        out: &mut Vec<u8>,
    ) -> Result<(), JpegError> {
        if !(1..=65535).contains(&width) || !(1..=65535).contains(&height) {
            return Err(JpegError::Size(width, height));
        }
        let expected = width as usize * height as usize * 3;
        if rgb.len() != expected {
            return Err(JpegError::Buffer { width, height, expected, got: rgb.len() });
        }
        let quality = quality.clamp(1, 100);
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { self.encode_avx2(rgb, width, height, quality, out) };
        }
        self.encode_body(rgb, width, height, quality, out)
    }

    /// [`Self::encode_body`] compiled for AVX2 (no FMA): the same integer and IEEE operations,
    /// the same bytes (the identity tests run whichever the CPU takes), in fewer instructions.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn encode_avx2(&mut self, rgb: &[u8], width: u32, height: u32, quality: u8, out: &mut Vec<u8>) -> Result<(), JpegError> {
        self.encode_body(rgb, width, height, quality, out)
    }

    /// [`Self::encode`] after the size checks.
    #[inline(always)]
    fn encode_body(&mut self, rgb: &[u8], width: u32, height: u32, quality: u8, out: &mut Vec<u8>) -> Result<(), JpegError> {
        let layout = match &mut self.layout {
            Some(l) if (l.width, l.height, l.quality) == (width, height, quality) => l,
            slot => slot.insert(Layout::new(width, height, quality)?),
        };
        out.clear();
        out.extend_from_slice(&layout.header);
        let (w, h) = (width as usize, height as usize);
        let bw = w.div_ceil(8);
        let stride = bw * 8;
        for p in &mut self.planes {
            p.resize(stride * 8, 0);
        }
        let mut bits = BitSink::new(out);
        let mut prev_dc = [0i32; 3];
        let mut samples = [0u8; 64];
        let mut coeffs = [0i32; 64];
        let mut quant = [0i32; 64];
        for by in 0..h.div_ceil(8) {
            // Colour-convert the stripe's 8 rows (rows and columns past the edge repeat the
            // last pixel, as the reference's `pixel_at_or_near` does).
            for r in 0..8 {
                let y = (by * 8 + r).min(h - 1);
                let row = &rgb[y * w * 3..(y + 1) * w * 3];
                let [py, pb, pr] = &mut self.planes;
                let (py, pb, pr) = (
                    &mut py[r * stride..(r + 1) * stride],
                    &mut pb[r * stride..(r + 1) * stride],
                    &mut pr[r * stride..(r + 1) * stride],
                );
                for (x, px) in row.chunks_exact(3).enumerate() {
                    let (yy, cb, cr) = rgb_to_ycbcr(px[0], px[1], px[2]);
                    py[x] = yy;
                    pb[x] = cb;
                    pr[x] = cr;
                }
                for x in w..stride {
                    py[x] = py[w - 1];
                    pb[x] = pb[w - 1];
                    pr[x] = pr[w - 1];
                }
            }
            for bx in 0..bw {
                for (c, plane) in self.planes.iter().enumerate() {
                    for r in 0..8 {
                        samples[r * 8..r * 8 + 8]
                            .copy_from_slice(&plane[r * stride + bx * 8..r * stride + bx * 8 + 8]);
                    }
                    fdct(&samples, &mut coeffs);
                    let t = usize::from(c > 0);
                    quantize(&coeffs, &layout.q[t], &mut quant);
                    prev_dc[c] = bits.block(&quant, prev_dc[c], &layout.dc[t], &layout.ac[t]);
                }
            }
        }
        // The reference pads with 7 one-bits, then writes EOI.
        bits.put(0x7F, 7);
        bits.flush_whole_bytes();
        out.extend_from_slice(&[0xFF, 0xD9]);
        Ok(())
    }
}

impl Layout {
    fn new(width: u32, height: u32, quality: u8) -> Result<Layout, JpegError> {
        // The reference's own headers: encode a blank frame of this size and keep everything
        // up to the end of the SOS segment.
        let blank = vec![0u8; width as usize * height as usize * 3];
        let mut reference = Vec::new();
        let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut reference, quality);
        image::ImageEncoder::write_image(enc, &blank, width, height, image::ExtendedColorType::Rgb8)
            .map_err(|e| JpegError::Header(e.to_string()))?;
        let bad = |m: &str| JpegError::Header(m.to_string());
        let mut q = [[0f32; 64]; 2];
        let mut dc: [Box<HuffLut>; 2] = [Box::new([(17, 0); 256]), Box::new([(17, 0); 256])];
        let mut ac: [Box<HuffLut>; 2] = [Box::new([(17, 0); 256]), Box::new([(17, 0); 256])];
        let mut i = 2;
        let header_end = loop {
            if i + 4 > reference.len() || reference[i] != 0xFF {
                return Err(bad("no SOS segment"));
            }
            let marker = reference[i + 1];
            let len = usize::from(u16::from_be_bytes([reference[i + 2], reference[i + 3]]));
            let seg = reference.get(i + 4..i + 2 + len).ok_or_else(|| bad("short segment"))?;
            match marker {
                0xDB => {
                    // DQT: one 8-bit table per segment, values in zigzag order.
                    let id = usize::from(seg[0] & 0x0F);
                    if id > 1 || seg.len() < 65 {
                        return Err(bad("unexpected DQT"));
                    }
                    for (k, &v) in seg[1..65].iter().enumerate() {
                        q[id][usize::from(UNZIGZAG[k])] = f32::from(v);
                    }
                }
                0xC4 => {
                    let class = seg[0] >> 4;
                    let id = usize::from(seg[0] & 0x0F);
                    if id > 1 || seg.len() < 17 {
                        return Err(bad("unexpected DHT"));
                    }
                    let counts: [u8; 16] = seg[1..17].try_into().map_err(|_| bad("DHT"))?;
                    let lut = huffman_lut(&counts, &seg[17..]).ok_or_else(|| bad("bad DHT"))?;
                    if class == 0 {
                        dc[id] = Box::new(lut);
                    } else {
                        ac[id] = Box::new(lut);
                    }
                }
                0xDA => break i + 2 + len,
                _ => {}
            }
            i += 2 + len;
        };
        Ok(Layout {
            width,
            height,
            quality,
            header: reference[..header_end].to_vec(),
            q,
            dc,
            ac,
        })
    }
}

/// Canonical Huffman codes (JPEG Annex C) from the 16 code-length counts and the symbols.
fn huffman_lut(counts: &[u8; 16], symbols: &[u8]) -> Option<HuffLut> {
    let mut lut = [(17u8, 0u16); 256];
    let mut code = 0u32;
    let mut k = 0usize;
    for (len_minus_1, &n) in counts.iter().enumerate() {
        for _ in 0..n {
            let sym = *symbols.get(k)?;
            lut[usize::from(sym)] = ((len_minus_1 + 1) as u8, code as u16);
            code += 1;
            k += 1;
        }
        code <<= 1;
    }
    Some(lut)
}

/// BT.601 full-range RGB -> YCbCr in 16-bit fixed point (the reference's formula and rounding).
#[inline(always)]
fn rgb_to_ycbcr(r: u8, g: u8, b: u8) -> (u8, u8, u8) {
    let (r, g, b) = (i32::from(r), i32::from(g), i32::from(b));
    const Y_ROUND: i32 = (1 << 15) - 1;
    const UV_BIAS: i32 = (128 << 16) + (1 << 15) - 1;
    let y = (19595 * r + 38469 * g + 7471 * b + Y_ROUND) >> 16;
    let cb = (-11059 * r - 21709 * g + 32768 * b + UV_BIAS) >> 16;
    let cr = (32768 * r - 27439 * g - 5329 * b + UV_BIAS) >> 16;
    (y as u8, cb as u8, cr as u8)
}

/// `round((c / 8) as f32 / q)` half away from zero, for every coefficient: the same f32 ops
/// as [`round_half_away`], written so that the compiler vectorizes them (the coefficients are
/// at most a few thousand, far inside i32, so the unchecked truncation is exact).
#[inline(always)]
fn quantize(coeffs: &[i32; 64], q: &[f32; 64], out: &mut [i32; 64]) {
    for i in 0..64 {
        let x = (coeffs[i] / 8) as f32 / q[i];
        // SAFETY: |x| <= |coeffs[i]| / 8 < 2^16, finite and inside i32.
        let t = unsafe { x.to_int_unchecked::<i32>() };
        let frac = x - t as f32;
        out[i] = t + i32::from(frac >= 0.5) - i32::from(frac <= -0.5);
    }
}

const CONST_BITS: i32 = 13;
const PASS1_BITS: i32 = 2;
const FIX_0_298631336: i32 = 2446;
const FIX_0_390180644: i32 = 3196;
const FIX_0_541196100: i32 = 4433;
const FIX_0_765366865: i32 = 6270;
const FIX_0_899976223: i32 = 7373;
const FIX_1_175875602: i32 = 9633;
const FIX_1_501321110: i32 = 12_299;
const FIX_1_847759065: i32 = 15_137;
const FIX_1_961570560: i32 = 16_069;
const FIX_2_053119869: i32 = 16_819;
const FIX_2_562915447: i32 = 20_995;
const FIX_3_072711026: i32 = 25_172;

/// One 8-point integer DCT (IJG `jfdctint` butterfly) over `v[0..8]` with the given even-part
/// bias on the DC/4 outputs, descale shifts, and the odd and even rounding biases; writes the
/// outputs back into `v`. `dc_level` is subtracted from the DC term before scaling (row pass).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn dct8(v: [i32; 8], dc_level: i32, dc_bias: i32, dc_shift: i32, dc_left: bool, even_bias: i32, odd_bias: i32, shift: i32) -> [i32; 8] {
    let t0 = v[0] + v[7];
    let t1 = v[1] + v[6];
    let t2 = v[2] + v[5];
    let t3 = v[3] + v[4];
    let t10 = t0 + t3 + dc_bias;
    let t12 = t0 - t3;
    let t11 = t1 + t2;
    let t13 = t1 - t2;
    let o0 = v[0] - v[7];
    let o1 = v[1] - v[6];
    let o2 = v[2] - v[5];
    let o3 = v[3] - v[4];
    let mut out = [0i32; 8];
    if dc_left {
        out[0] = (t10 + t11 - dc_level) << dc_shift;
        out[4] = (t10 - t11) << dc_shift;
    } else {
        out[0] = (t10 + t11) >> dc_shift;
        out[4] = (t10 - t11) >> dc_shift;
    }
    let z1 = (t12 + t13) * FIX_0_541196100 + even_bias;
    out[2] = (z1 + t12 * FIX_0_765366865) >> shift;
    out[6] = (z1 - t13 * FIX_1_847759065) >> shift;
    let s12 = o0 + o2;
    let s13 = o1 + o3;
    let z1 = (s12 + s13) * FIX_1_175875602 + odd_bias;
    let s12 = s12 * (-FIX_0_390180644) + z1;
    let s13 = s13 * (-FIX_1_961570560) + z1;
    let z1 = (o0 + o3) * (-FIX_0_899976223);
    let a0 = o0 * FIX_1_501321110 + z1 + s12;
    let a3 = o3 * FIX_0_298631336 + z1 + s13;
    let z1 = (o1 + o2) * (-FIX_2_562915447);
    let a1 = o1 * FIX_3_072711026 + z1 + s13;
    let a2 = o2 * FIX_2_053119869 + z1 + s12;
    out[1] = a0 >> shift;
    out[3] = a1 >> shift;
    out[5] = a2 >> shift;
    out[7] = a3 >> shift;
    out
}

/// The reference's forward DCT: rows, then columns; outputs scaled by 8.
#[inline(always)]
fn fdct(samples: &[u8; 64], coeffs: &mut [i32; 64]) {
    let row_shift = CONST_BITS - PASS1_BITS;
    let row_round = 1 << (CONST_BITS - PASS1_BITS - 1);
    for y in 0..8 {
        let s = &samples[y * 8..y * 8 + 8];
        let v = std::array::from_fn(|i| i32::from(s[i]));
        let out = dct8(v, 8 * 128, 0, PASS1_BITS, true, row_round, row_round, row_shift);
        coeffs[y * 8..y * 8 + 8].copy_from_slice(&out);
    }
    // Column pass. The reference rounds the even part at CONST_BITS + PASS1_BITS but keeps the
    // row pass's (smaller) bias in the odd part; kept as is, for identical bytes.
    let col_shift = CONST_BITS + PASS1_BITS;
    for x in 0..8 {
        let v = std::array::from_fn(|i| coeffs[x + 8 * i]);
        let out = dct8(
            v,
            0,
            1 << (PASS1_BITS - 1),
            PASS1_BITS,
            false,
            1 << (CONST_BITS + PASS1_BITS - 1),
            row_round,
            col_shift,
        );
        for (i, o) in out.into_iter().enumerate() {
            coeffs[x + 8 * i] = o;
        }
    }
}

/// Entropy-coded output: bits collected MSB first, bytes stuffed after 0xFF.
struct BitSink<'a> {
    out: &'a mut Vec<u8>,
    acc: u64,
    nbits: u32,
}

impl<'a> BitSink<'a> {
    fn new(out: &'a mut Vec<u8>) -> Self {
        Self { out, acc: 0, nbits: 0 }
    }

    #[inline(always)]
    fn put(&mut self, bits: u16, size: u8) {
        if size == 0 {
            return;
        }
        let size = u32::from(size);
        self.acc = (self.acc << size) | u64::from(u32::from(bits) & ((1u32 << size) - 1));
        self.nbits += size;
        if self.nbits >= 32 {
            self.flush_whole_bytes();
        }
    }

    #[inline(always)]
    fn flush_whole_bytes(&mut self) {
        while self.nbits >= 8 {
            self.nbits -= 8;
            let byte = (self.acc >> self.nbits) as u8;
            self.out.push(byte);
            if byte == 0xFF {
                self.out.push(0x00);
            }
        }
        self.acc &= (1u64 << self.nbits) - 1;
    }

    /// One block in zigzag order; returns its DC for the next block's prediction. The AC
    /// coefficients are visited through a mask of the non-zero ones (zero runs are the gaps
    /// between its set bits), not one branch per coefficient: the same symbols, the same bytes.
    #[inline(always)]
    fn block(&mut self, q: &[i32; 64], prev_dc: i32, dc: &HuffLut, ac: &HuffLut) -> i32 {
        let (size, value) = magnitude(q[0] - prev_dc);
        let (l, c) = dc[usize::from(size)];
        self.put(c, l);
        self.put(value, size);
        let mut zz = [0i32; 64];
        let mut nonzero = 0u64;
        for (k, z) in zz.iter_mut().enumerate().skip(1) {
            *z = q[usize::from(UNZIGZAG[k])];
            nonzero |= u64::from(*z != 0) << k;
        }
        let mut last = 0u32;
        while nonzero != 0 {
            let k = nonzero.trailing_zeros();
            nonzero &= nonzero - 1;
            let mut run = k - last - 1;
            while run > 15 {
                let (l, c) = ac[0xF0];
                self.put(c, l);
                run -= 16;
            }
            let (size, value) = magnitude(zz[k as usize]);
            let (l, c) = ac[((run as usize) << 4) | usize::from(size)];
            self.put(c, l);
            self.put(value, size);
            last = k;
        }
        if last != 63 {
            let (l, c) = ac[0x00];
            self.put(c, l);
        }
        q[0]
    }
}

/// JPEG's (category, extra bits) of a coefficient.
#[inline(always)]
fn magnitude(v: i32) -> (u8, u16) {
    let size = (32 - v.unsigned_abs().leading_zeros()) as u8;
    let mask = ((1u32 << size) - 1) as u16;
    let bits = if v < 0 { (v - 1) as u16 & mask } else { v as u16 & mask };
    (size, bits)
}

/// Mean encode time per frame (ms) of [`FrameEncoder`] and of `image`'s encoder on the same
/// frames, `reps` passes over them: `(this, reference)`.
pub fn bench_encoders(frames: &[image::RgbImage], quality: u8, reps: usize) -> (f64, f64) {
    let n = (frames.len() * reps.max(1)).max(1) as f64;
    let mut enc = FrameEncoder::new();
    let mut out = Vec::new();
    let t = std::time::Instant::now();
    for _ in 0..reps.max(1) {
        for f in frames {
            let _ = enc.encode(f.as_raw(), f.width(), f.height(), quality, &mut out);
        }
    }
    let fast_ms = t.elapsed().as_secs_f64() * 1e3 / n;
    let t = std::time::Instant::now();
    for _ in 0..reps.max(1) {
        for f in frames {
            out.clear();
            let e = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
            let _ = image::ImageEncoder::write_image(e, f.as_raw(), f.width(), f.height(), image::ExtendedColorType::Rgb8);
        }
    }
    (fast_ms, t.elapsed().as_secs_f64() * 1e3 / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(rgb: &[u8], w: u32, h: u32, q: u8) -> Vec<u8> {
        let mut out = Vec::new();
        let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, q);
        image::ImageEncoder::write_image(enc, rgb, w, h, image::ExtendedColorType::Rgb8).unwrap();
        out
    }

    /// Smooth gradients, edges, noise and saturated patches (big and small coefficients, long
    /// zero runs, 0xFF bytes in the entropy data).
    fn frame(w: u32, h: u32, seed: u32) -> Vec<u8> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s
        };
        let mut v = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                let n = rnd();
                for c in 0..3u32 {
                    let base = match (x / 16 + y / 16 + seed) % 4 {
                        0 => (x * 255 / w.max(1)) as i32,
                        1 => if (x + y + c) % 7 < 3 { 255 } else { 0 },
                        2 => ((n >> (8 * c)) & 0xFF) as i32,
                        _ => 128 + (100.0 * ((x + c * 5) as f32 * 0.3).sin() * ((y as f32) * 0.2).cos()) as i32,
                    };
                    v.push(base.clamp(0, 255) as u8);
                }
            }
        }
        v
    }

    #[test]
    fn bytes_equal_the_image_crate_encoder() {
        let mut enc = FrameEncoder::new();
        let mut out = Vec::new();
        for (w, h) in [(224, 224), (96, 96), (640, 480), (1, 1), (7, 9), (33, 17), (120, 90)] {
            for q in [85u8, 75, 100, 1, 50, 95] {
                for seed in 0..2 {
                    let rgb = frame(w, h, seed + u32::from(q));
                    enc.encode(&rgb, w, h, q, &mut out).unwrap();
                    assert!(out == reference(&rgb, w, h, q), "{w}x{h} q{q} seed {seed}");
                }
            }
        }
    }

    #[test]
    fn bytes_equal_on_rendered_frames() {
        use crate::render::{CameraConfig, Renderer};
        use crate::world::{Task, World};
        use std::sync::Arc;
        let world = Arc::new(World::generate(7));
        let r = Renderer::new(Arc::clone(&world), CameraConfig::default());
        let mut enc = FrameEncoder::new();
        let mut out = Vec::new();
        for s in world.eval_starts().iter().take(3) {
            let img = r.render_start(s, 2.5, Task::Stationary);
            enc.encode(img.as_raw(), img.width(), img.height(), 85, &mut out).unwrap();
            assert!(out == reference(img.as_raw(), img.width(), img.height(), 85));
        }
    }

    #[test]
    fn quantization_rounds_like_f32_round() {
        let mut out = [0i32; 64];
        for q in [1.0f32, 2.0, 3.0, 7.0, 16.0, 99.0, 255.0] {
            for base in (-20_000..20_000).step_by(64) {
                let c: [i32; 64] = std::array::from_fn(|i| (base + i as i32) * 3 - 7);
                quantize(&c, &[q; 64], &mut out);
                for i in 0..64 {
                    assert_eq!(out[i], ((c[i] / 8) as f32 / q).round() as i32, "{} / {q}", c[i]);
                }
            }
        }
    }

    #[test]
    fn bad_sizes_are_errors() {
        let mut enc = FrameEncoder::new();
        let mut out = Vec::new();
        assert!(matches!(enc.encode(&[], 0, 4, 85, &mut out), Err(JpegError::Size(0, 4))));
        assert!(matches!(enc.encode(&[0; 10], 2, 2, 85, &mut out), Err(JpegError::Buffer { .. })));
    }
}
