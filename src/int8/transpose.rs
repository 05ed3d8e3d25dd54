//! Byte matrix transpose for the int8 ops' layout changes (channel-first <-> channel-last):
//! 16 x 16 blocks in SSE2 registers (four rounds of unpacks), the edges one byte at a time.
//! A byte-for-byte copy, so every path gives the same bytes.

/// `dst[c * dst_stride + r] = src[r * src_stride + c]` for `r < rows`, `c < cols`.
///
/// Panics if either slice is too short for its stride and extent.
pub(crate) fn transpose_u8(src: &[u8], rows: usize, cols: usize, src_stride: usize, dst: &mut [u8], dst_stride: usize) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!(src_stride >= cols && dst_stride >= rows);
    assert!(src.len() >= (rows - 1) * src_stride + cols, "transpose: source too short");
    assert!(dst.len() >= (cols - 1) * dst_stride + rows, "transpose: destination too short");
    let (r16, c16) = (rows / 16 * 16, cols / 16 * 16);
    #[cfg(target_arch = "x86_64")]
    {
        for r0 in (0..r16).step_by(16) {
            for c0 in (0..c16).step_by(16) {
                // SAFETY: rows r0..r0 + 16 and columns c0..c0 + 16 are inside both matrices
                // (checked above), so every 16-byte load and store is inside its slice.
                unsafe { block16(src.as_ptr().add(r0 * src_stride + c0), src_stride, dst.as_mut_ptr().add(c0 * dst_stride + r0), dst_stride) };
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    for r0 in (0..r16).step_by(16) {
        for c0 in (0..c16).step_by(16) {
            scalar(src, r0..r0 + 16, c0..c0 + 16, src_stride, dst, dst_stride);
        }
    }
    scalar(src, 0..rows, c16..cols, src_stride, dst, dst_stride);
    scalar(src, r16..rows, 0..c16, src_stride, dst, dst_stride);
}

fn scalar(src: &[u8], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>, src_stride: usize, dst: &mut [u8], dst_stride: usize) {
    for r in rows {
        for c in cols.clone() {
            dst[c * dst_stride + r] = src[r * src_stride + c];
        }
    }
}

/// One 16 x 16 block: after round s, register i holds 2^s-byte runs of rows interleaved.
#[cfg(target_arch = "x86_64")]
#[inline]
unsafe fn block16(src: *const u8, ss: usize, dst: *mut u8, ds: usize) {
    use std::arch::x86_64::*;
    let mut a = [_mm_setzero_si128(); 16];
    for (i, v) in a.iter_mut().enumerate() {
        *v = _mm_loadu_si128(src.add(i * ss) as *const __m128i);
    }
    // Round 1: bytes of rows 2i, 2i + 1. b[2i]: columns 0-7, b[2i + 1]: columns 8-15.
    let mut b = [_mm_setzero_si128(); 16];
    for i in 0..8 {
        b[2 * i] = _mm_unpacklo_epi8(a[2 * i], a[2 * i + 1]);
        b[2 * i + 1] = _mm_unpackhi_epi8(a[2 * i], a[2 * i + 1]);
    }
    // Round 2: 2-byte runs of row pairs (4j, 4j + 2). c[4j + m]: columns 4m..4m + 4 of rows
    // 4j..4j + 4.
    let mut c = [_mm_setzero_si128(); 16];
    for j in 0..4 {
        c[4 * j] = _mm_unpacklo_epi16(b[4 * j], b[4 * j + 2]);
        c[4 * j + 1] = _mm_unpackhi_epi16(b[4 * j], b[4 * j + 2]);
        c[4 * j + 2] = _mm_unpacklo_epi16(b[4 * j + 1], b[4 * j + 3]);
        c[4 * j + 3] = _mm_unpackhi_epi16(b[4 * j + 1], b[4 * j + 3]);
    }
    // Round 3: 4-byte runs of row quads (g, g + 1), g in {0, 2}. d[8h + 2m + t]: columns
    // 4m + 2t..4m + 2t + 2 of rows 8h..8h + 8.
    let mut d = [_mm_setzero_si128(); 16];
    for h in 0..2 {
        for m in 0..4 {
            let (lo, hi) = (c[8 * h + m], c[8 * h + 4 + m]);
            d[8 * h + 2 * m] = _mm_unpacklo_epi32(lo, hi);
            d[8 * h + 2 * m + 1] = _mm_unpackhi_epi32(lo, hi);
        }
    }
    // Round 4: 8-byte runs of rows 0-7 and 8-15: one whole column each.
    for q in 0..8 {
        let (lo, hi) = (d[q], d[8 + q]);
        _mm_storeu_si128(dst.add((2 * q) * ds) as *mut __m128i, _mm_unpacklo_epi64(lo, hi));
        _mm_storeu_si128(dst.add((2 * q + 1) * ds) as *mut __m128i, _mm_unpackhi_epi64(lo, hi));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose_matches_the_definition_on_blocks_and_edges() {
        for (rows, cols) in [(1, 1), (16, 16), (17, 33), (5, 40), (48, 7), (32, 64), (100, 19)] {
            for (ss_pad, ds_pad) in [(0, 0), (3, 5)] {
                let (ss, ds) = (cols + ss_pad, rows + ds_pad);
                let src: Vec<u8> = (0..rows * ss).map(|i| (i * 131 % 251) as u8).collect();
                let mut dst = vec![0xAAu8; cols * ds];
                transpose_u8(&src, rows, cols, ss, &mut dst, ds);
                for r in 0..rows {
                    for c in 0..cols {
                        assert_eq!(dst[c * ds + r], src[r * ss + c], "{rows}x{cols} at ({r}, {c})");
                    }
                }
                // Padding past `rows` in each destination row is untouched.
                for c in 0..cols {
                    assert!(dst[c * ds + rows..c * ds + ds].iter().all(|&v| v == 0xAA));
                }
            }
        }
    }
}
