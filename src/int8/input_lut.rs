//! The model contract's input normalization as one table lookup.
//!
//! The contract's model takes uint8 NHWC pixels and normalizes inside the graph:
//! `Cast -> Mul(1/255) -> Sub(mean[c]) -> Mul(1/std[c])`, and in the int8 model a
//! `QuantizeLinear` after it. tract runs those as three or four full passes over the image in
//! f32 with per-channel broadcasting (0.8 ms at 96x96 on this project's CPU, a third of the
//! whole int8 inference). Every value of that chain depends only on the pixel's byte and its
//! channel, so [`fold_input_lut`] evaluates the chain once, with tract itself, on the 256
//! possible bytes of each channel, and replaces it by [`ChannelLut`]: `out[i] =
//! table[channel(i)][x[i]]`. The table holds exactly what the chain computes for each byte
//! (same ops, same rounding), so outputs are unchanged.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cast::Cast;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;

/// Per-channel lookup table on a channel-last u8 tensor: `out[.., c] = table[c][x[.., c]]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ChannelLut {
    /// [C, 256] table, of the output type (u8, i8 or f32).
    pub table: Arc<Tensor>,
}

impl ChannelLut {
    fn channels(&self) -> usize {
        self.table.shape()[0]
    }

    fn gather<D: Datum + Copy>(&self, x: &[u8], out: &mut [D]) -> TractResult<()> {
        let c_n = self.channels();
        let plain = self.table.try_as_plain_ram()?;
        let table = plain.as_slice::<D>()?;
        ensure!(x.len() % c_n == 0 && x.len() == out.len());
        for (xs, os) in x.chunks_exact(c_n).zip(out.chunks_exact_mut(c_n)) {
            for (c, (o, &v)) in os.iter_mut().zip(xs).enumerate() {
                *o = table[c * 256 + v as usize];
            }
        }
        Ok(())
    }
}

impl Op for ChannelLut {
    fn name(&self) -> StaticName {
        "GrilChannelLut".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{} channels -> {:?}", self.channels(), self.table.datum_type())])
    }

    op_as_typed_op!();
}

impl EvalOp for ChannelLut {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        ensure!(x.datum_type() == u8::datum_type(), "GrilChannelLut: input {:?}, expected u8", x.datum_type());
        ensure!(
            x.shape().last() == Some(&self.channels()),
            "GrilChannelLut: input {:?} does not end in {} channels",
            x.shape(),
            self.channels()
        );
        let dt = self.table.datum_type();
        let mut out = unsafe { Tensor::uninitialized_dt(dt, x.shape())? };
        let xr = x.try_as_plain_ram()?;
        let xs = xr.as_slice::<u8>()?;
        {
            let mut or = out.try_as_plain_ram_mut()?;
            match dt.unquantized() {
                DatumType::U8 => self.gather(xs, or.as_slice_mut::<u8>()?)?,
                DatumType::I8 => self.gather(xs, or.as_slice_mut::<i8>()?)?,
                DatumType::F32 => self.gather(xs, or.as_slice_mut::<f32>()?)?,
                other => bail!("GrilChannelLut: unsupported output type {other:?}"),
            }
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for ChannelLut {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1);
        Ok(tvec!(self.table.datum_type().fact(inputs[0].shape.clone())))
    }

    as_op!();
}

/// Whether `shape` (a constant operand) varies at most along the last axis of a rank-`rank`
/// tensor with `c` channels.
fn per_channel_const(shape: &[usize], rank: usize, c: usize) -> bool {
    shape.len() <= rank
        && shape
            .iter()
            .enumerate()
            .all(|(i, &d)| d == 1 || (i + 1 == shape.len() && shape.len() == rank && d == c))
}

/// Replaces, for each u8 channel-last model input, the chain of per-pixel ops that follows it
/// (casts, binary ops with a per-channel or scalar constant, unary element-wise ops such as
/// QuantizeLinear) by one [`ChannelLut`]. Run on a decluttered model (before the QDQ rewrite
/// and codegen). Returns the number of ops folded (0: no such chain).
pub fn fold_input_lut(model: &mut TypedModel) -> TractResult<usize> {
    let mut folded = 0;
    for input in model.input_outlets()?.to_vec() {
        let fact = model.outlet_fact(input)?.clone();
        let Some(shape) = fact.shape.as_concrete().map(|s| s.to_vec()) else {
            continue;
        };
        if fact.datum_type != u8::datum_type() || shape.len() < 2 {
            continue;
        }
        let rank = shape.len();
        let c = shape[rank - 1];
        // Walk the single-successor chain of per-pixel ops.
        let mut chain: Vec<usize> = vec![];
        let mut cur = input;
        loop {
            let succ = &model.node(cur.node).outputs[cur.slot].successors;
            if succ.len() != 1 || model.output_outlets()?.contains(&cur) {
                break;
            }
            let n = model.node(succ[0].node);
            if n.outputs.len() != 1 {
                break;
            }
            let ok = if n.op_is::<Cast>() || n.op_is::<ElementWiseOp>() {
                n.inputs.len() == 1
            } else if n.op_is::<TypedBinOp>() && n.inputs.len() == 2 {
                let other = if n.inputs[0] == cur { n.inputs[1] } else { n.inputs[0] };
                let of = model.outlet_fact(other)?;
                of.konst.is_some()
                    && of
                        .shape
                        .as_concrete()
                        .is_some_and(|s| per_channel_const(s, rank, c))
            } else {
                false
            };
            if !ok {
                break;
            }
            chain.push(n.id);
            cur = OutletId::new(n.id, 0);
        }
        if chain.iter().all(|&id| model.node(id).op_is::<Cast>()) {
            continue;
        }
        let table = chain_table(model, &chain, input, rank, c)?;
        let last = OutletId::new(*chain.last().context("empty chain")?, 0);
        let mut patch = TypedModelPatch::new("input normalization as a table");
        let x = patch.tap_model(model, input)?;
        let y = patch.wire_node("input.lut", ChannelLut { table: Arc::new(table) }, &[x])?[0];
        patch.shunt_outside(model, last, y)?;
        patch.apply(model)?;
        folded += chain.len();
    }
    if folded > 0 {
        let cleaned = model.clone().into_compact()?;
        *model = cleaned;
    }
    Ok(folded)
}

/// Runs the chain (`chain` node ids, fed by `input`) on every byte of every channel: an input
/// of shape [1, .., 1, 256, C] holding byte v at [.., v, c]. Returns the [C, 256] table.
fn chain_table(model: &TypedModel, chain: &[usize], input: OutletId, rank: usize, c: usize) -> TractResult<Tensor> {
    let mut shape = vec![1usize; rank];
    shape[rank - 2] = 256;
    shape[rank - 1] = c;
    let mut m = TypedModel::default();
    let mut cur = m.add_source("bytes", u8::fact(&shape))?;
    let mut prev = input;
    for &id in chain {
        let n = model.node(id);
        let mut ins = tvec![];
        for i in &n.inputs {
            if *i == prev {
                ins.push(cur);
            } else {
                let k = model.outlet_fact(*i)?.konst.clone().context("chain operand is not constant")?;
                ins.push(m.add_const(format!("{}.k{}", n.name, ins.len()), k)?);
            }
        }
        cur = m.wire_node(&n.name, n.op.clone(), &ins)?[0];
        prev = OutletId::new(id, 0);
    }
    m.select_output_outlets(&[cur])?;
    let bytes: Vec<u8> = (0..256 * c).map(|i| (i / c) as u8).collect();
    let x = Tensor::from_shape(&shape, &bytes)?;
    let out = m.into_runnable()?.run(tvec!(x.into_tvalue()))?;
    let y = out[0].clone().into_tensor();
    // [.., 256, C] -> [C, 256].
    let y = y.into_shape(&[256, c])?.permute_axes(&[1, 0])?;
    Ok(y.into_shape(&[c, 256])?)
}
