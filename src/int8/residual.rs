//! MobileNetV2's residual adds as one u8 op: `QuantizeLinear(DequantizeLinear(a) +
//! DequantizeLinear(b))`, which tract runs as three f32 passes (two dequantizes, the add) and a
//! scalar quantize, with every intermediate tensor in f32 (0.5 ms of the 1.0 @ 224 model).
//!
//! [`QResidualAdd`] computes exactly what those four ops compute, in the same f32 operations
//! and order: `fa = (a - za) as f32 * sa`, `fb = (b - zb) as f32 * sb`, `s = fa + fb`,
//! `y = sat(round_half_even(s * q) + zy)` with `q` tract's stored `1 / y_scale`. So its outputs
//! are bit-identical to the unfused graph's (tested), and a rewritten model gives the same
//! flights as before. AVX2 path where the bound on `|s * q|` keeps `vcvtps2dq` in range
//! (checked at build), else portable; both the same bits.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::Add;
use tract_onnx::tract_core::ops::quant::{DequantizeLinearF32, QuantizeLinearU8};

/// `u8 = Q(DQ(a) + DQ(b))` on two u8 tensors of one shape (any layout: element-wise).
#[derive(Debug, Clone, PartialEq)]
pub struct QResidualAdd {
    /// Zero point and scale of `a`'s DequantizeLinear.
    pub a: (i32, f32),
    /// Zero point and scale of `b`'s DequantizeLinear.
    pub b: (i32, f32),
    /// The QuantizeLinear's multiplier (tract stores `1 / y_scale`) and zero point.
    pub q: (f32, i32),
}

impl Eq for QResidualAdd {}

impl QResidualAdd {
    /// Whether the SIMD path's f32 -> i32 conversion stays in range for every input.
    fn simd_ok(&self) -> bool {
        let worst = (255.0 * f64::from(self.a.1).abs() + 255.0 * f64::from(self.b.1).abs()) * f64::from(self.q.0).abs();
        [self.a.1, self.b.1, self.q.0].iter().all(|v| v.is_finite()) && worst < (1u64 << 30) as f64
    }

    #[inline(always)]
    fn one(&self, a: u8, b: u8) -> u8 {
        let fa = (i32::from(a) - self.a.0) as f32 * self.a.1;
        let fb = (i32::from(b) - self.b.0) as f32 * self.b.1;
        (((fa + fb) * self.q.0).round_ties_even() as i32 + self.q.1).clamp(0, 255) as u8
    }

    fn run(&self, a: &[u8], b: &[u8], out: &mut [u8]) {
        #[allow(unused_mut)]
        let mut i = 0;
        #[cfg(target_arch = "x86_64")]
        if super::level_allowed(super::LEVEL_AVX2) && std::is_x86_feature_detected!("avx2") && self.simd_ok() {
            // SAFETY: AVX2 is present; the kernel reads and writes whole blocks of 16 inside
            // the three slices (of one length) and returns how far it got.
            i = unsafe { self.run_avx2(a, b, out) };
        }
        for j in i..out.len() {
            out[j] = self.one(a[j], b[j]);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, a: &[u8], b: &[u8], out: &mut [u8]) -> usize {
        use std::arch::x86_64::*;
        let n = out.len().min(a.len()).min(b.len()) / 16 * 16;
        let (za, sa) = (_mm256_set1_epi32(self.a.0), _mm256_set1_ps(self.a.1));
        let (zb, sb) = (_mm256_set1_epi32(self.b.0), _mm256_set1_ps(self.b.1));
        let (q, zy) = (_mm256_set1_ps(self.q.0), _mm256_set1_epi32(self.q.1));
        let half = |x: __m128i, y: __m128i| {
            let fa = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_cvtepu8_epi32(x), za)), sa);
            let fb = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_cvtepu8_epi32(y), zb)), sb);
            _mm256_add_epi32(_mm256_cvtps_epi32(_mm256_mul_ps(_mm256_add_ps(fa, fb), q)), zy)
        };
        let mut i = 0;
        while i < n {
            let x = _mm_loadu_si128(a.as_ptr().add(i) as *const __m128i);
            let y = _mm_loadu_si128(b.as_ptr().add(i) as *const __m128i);
            let lo = half(x, y);
            let hi = half(_mm_srli_si128::<8>(x), _mm_srli_si128::<8>(y));
            // Saturating packs are the clamp; the permute undoes `vpackssdw`'s lane interleave.
            let w = _mm256_permute4x64_epi64::<0xD8>(_mm256_packs_epi32(lo, hi));
            let v = _mm_packus_epi16(_mm256_castsi256_si128(w), _mm256_extracti128_si256::<1>(w));
            _mm_storeu_si128(out.as_mut_ptr().add(i) as *mut __m128i, v);
            i += 16;
        }
        n
    }
}

impl Op for QResidualAdd {
    fn name(&self) -> StaticName {
        "GrilQResidualAdd".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("a {:?} b {:?} q {:?}", self.a, self.b, self.q)])
    }

    op_as_typed_op!();
}

impl EvalOp for QResidualAdd {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (a, b) = args_2!(inputs);
        ensure!(
            a.shape() == b.shape() && a.datum_type().unquantized() == DatumType::U8 && b.datum_type().unquantized() == DatumType::U8,
            "GrilQResidualAdd: inputs {:?} {:?} and {:?} {:?}, expected u8 of one shape",
            a.datum_type(),
            a.shape(),
            b.datum_type(),
            b.shape()
        );
        let mut out = unsafe { Tensor::uninitialized::<u8>(a.shape())? };
        {
            let (ar, br) = (a.try_as_plain_ram()?, b.try_as_plain_ram()?);
            let mut or = out.try_as_plain_ram_mut()?;
            self.run(ar.as_slice::<u8>()?, br.as_slice::<u8>()?, or.as_slice_mut::<u8>()?);
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for QResidualAdd {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 2 && inputs[0].shape == inputs[1].shape);
        Ok(tvec!(u8::fact(inputs[0].shape.clone())))
    }

    as_op!();
}

/// The u8 input and (zero point, scale) of a `DequantizeLinear` node on a u8 tensor.
fn dq_input(model: &TypedModel, outlet: OutletId) -> TractResult<Option<(OutletId, (i32, f32))>> {
    let node = model.node(outlet.node);
    let Some(dq) = node.op_as::<DequantizeLinearF32>() else {
        return Ok(None);
    };
    let x = node.inputs[0];
    if model.outlet_fact(x)?.datum_type.unquantized() != u8::datum_type() {
        return Ok(None);
    }
    Ok(Some((x, (dq.zero_point, dq.scale))))
}

/// Replaces every `QuantizeLinear(u8)(DequantizeLinear(u8 a) + DequantizeLinear(u8 b))` of a
/// decluttered model, where the add's only consumer is the quantize and `a`, `b` have one
/// concrete shape, by [`QResidualAdd`]; returns how many. Run [`TypedModel::into_compact`]
/// afterwards to drop the dead float nodes.
pub fn fuse_residual_adds(model: &mut TypedModel) -> TractResult<usize> {
    let mut n = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(ew) = node.op_as::<ElementWiseOp>() else {
            continue;
        };
        let Some(q) = ew.0.downcast_ref::<QuantizeLinearU8>() else {
            continue;
        };
        let q = (q.scale, i32::from(q.zero_point));
        let add = model.node(node.inputs[0].node);
        let is_add = add.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Add>()) && add.inputs.len() == 2;
        if !is_add || add.outputs[0].successors.len() != 1 || model.output_outlets()?.contains(&OutletId::new(add.id, 0)) {
            continue;
        }
        let (Some((xa, a)), Some((xb, b))) = (dq_input(model, add.inputs[0])?, dq_input(model, add.inputs[1])?) else {
            continue;
        };
        let (sa, sb) = (model.outlet_fact(xa)?.shape.as_concrete(), model.outlet_fact(xb)?.shape.as_concrete());
        if sa.is_none() || sa != sb || model.outlet_fact(node.inputs[0])?.shape.as_concrete() != sa {
            continue;
        }
        let name = node.name.clone();
        let q_out = OutletId::new(id, 0);
        let mut patch = TypedModelPatch::new(format!("int8 residual add {name}"));
        let ta = patch.tap_model(model, xa)?;
        let tb = patch.tap_model(model, xb)?;
        let y = patch.wire_node(format!("{name}.int8add"), QResidualAdd { a, b, q }, &[ta, tb])?[0];
        patch.shunt_outside(model, q_out, y)?;
        patch.apply(model)?;
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every (a, b) byte pair against the four tract ops the fusion replaces, on every path.
    #[test]
    fn fused_add_is_bit_identical_to_tract_dq_add_q() {
        let a: Vec<u8> = (0..65536u32).map(|i| (i & 255) as u8).collect();
        let b: Vec<u8> = (0..65536u32).map(|i| (i >> 8) as u8).collect();
        for (za, sa, zb, sb, qs, zy) in [(125, 0.0794f32, 127, 0.0746f32, 9.71042f32, 127), (0, 0.05, 255, 0.11, 30.0, 3), (131, 1e-3, 119, 2e-3, 0.5, 250)] {
            let mut m = TypedModel::default();
            let xa = m.add_source("a", u8::fact([65536])).unwrap();
            let xb = m.add_source("b", u8::fact([65536])).unwrap();
            let da = m.wire_node("da", DequantizeLinearF32::new(sa, za), &[xa]).unwrap()[0];
            let db = m.wire_node("db", DequantizeLinearF32::new(sb, zb), &[xb]).unwrap()[0];
            let s = m.wire_node("add", tract_onnx::tract_core::ops::math::add(), &[da, db]).unwrap()[0];
            let y = m
                .wire_node("q", ElementWiseOp(Box::new(QuantizeLinearU8 { scale: qs, zero_point: zy as u8 }), None), &[s])
                .unwrap()[0];
            m.select_output_outlets(&[y]).unwrap();
            let inputs = || tvec!(Tensor::from_shape(&[65536], &a).unwrap().into_tvalue(), Tensor::from_shape(&[65536], &b).unwrap().into_tvalue());
            let want = m.clone().into_runnable().unwrap().run(inputs()).unwrap();
            let mut fused = m.clone();
            assert_eq!(fuse_residual_adds(&mut fused).unwrap(), 1);
            let fused = fused.into_compact().unwrap();
            assert!(fused.nodes().iter().all(|n| !n.op_is::<DequantizeLinearF32>()), "float nodes left");
            let runnable = fused.into_runnable().unwrap();
            for level in [super::super::LEVEL_AVX2, super::super::LEVEL_PORTABLE] {
                let got = super::super::with_max_level(level, || runnable.run(inputs()).unwrap());
                assert_eq!(
                    got[0].try_as_plain_ram().unwrap().as_slice::<u8>().unwrap(),
                    want[0].try_as_plain_ram().unwrap().as_slice::<u8>().unwrap(),
                    "za {za} sa {sa} zb {zb} sb {sb} q {qs} zy {zy} level {level}"
                );
            }
        }
    }
}
