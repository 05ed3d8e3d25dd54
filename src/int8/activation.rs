//! The contract's output activations (`tanh` on the action head, `sigmoid` on the gaze head)
//! computed the same way on every CPU.
//!
//! tract-linalg runs f32 `Tanh` and `Sigmoid` with a rational approximation that it picks per
//! CPU at run time (an AVX-512 routine where the CPU has AVX-512F, an FMA one on AVX2, a
//! generic one elsewhere), so their last bits can differ between machines. Everything before
//! them in a rewritten int8 model is integer arithmetic ([`super::QPointwise`],
//! [`super::QDepthWise`]) or IEEE element-wise float, so these two ops are what stood between
//! a model and bit-identical outputs everywhere. [`ExactActivation`] evaluates them in f64
//! (std's `tanh` / `exp`) and rounds once to f32: correctly rounded but for ties far below
//! f32's resolution, hence the same on every machine. They run on the 4 + 2 head outputs only,
//! so the cost is nothing.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;

/// Which activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    /// `tanh(x)`.
    Tanh,
    /// `1 / (1 + exp(-x))`.
    Sigmoid,
}

impl Activation {
    /// The value, from f64 arithmetic rounded once to f32.
    pub fn eval(self, x: f32) -> f32 {
        let x = f64::from(x);
        match self {
            Activation::Tanh => x.tanh() as f32,
            Activation::Sigmoid => (1.0 / (1.0 + (-x).exp())) as f32,
        }
    }
}

/// f32 `Tanh` / `Sigmoid` with machine-independent results.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ExactActivation(pub Activation);

impl Op for ExactActivation {
    fn name(&self) -> StaticName {
        match self.0 {
            Activation::Tanh => "GrilExactTanh".into(),
            Activation::Sigmoid => "GrilExactSigmoid".into(),
        }
    }

    op_as_typed_op!();
}

impl EvalOp for ExactActivation {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let mut t = args_1!(inputs).into_tensor();
        {
            let mut r = t.try_as_plain_ram_mut()?;
            for v in r.as_slice_mut::<f32>()? {
                *v = self.0.eval(*v);
            }
        }
        Ok(tvec!(t.into_tvalue()))
    }
}

impl TypedOp for ExactActivation {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        Ok(tvec!(inputs[0].without_value()))
    }

    as_op!();
}

/// Replaces every f32 `Tanh` and `Sigmoid` of a decluttered model by [`ExactActivation`];
/// returns how many.
pub fn exact_activations(model: &mut TypedModel) -> TractResult<usize> {
    let mut n = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(ew) = node.op_as::<ElementWiseOp>() else {
            continue;
        };
        let kind = match ew.0.name().as_str() {
            "Tanh" => Activation::Tanh,
            "Sigmoid" => Activation::Sigmoid,
            _ => continue,
        };
        if model.outlet_fact(node.inputs[0])?.datum_type != f32::datum_type() {
            continue;
        }
        let patch = TypedModelPatch::replace_single_op(model, node, &node.inputs, ExactActivation(kind))?;
        patch.apply(model)?;
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_values_agree_with_the_functions() {
        for i in -800..=800 {
            let x = i as f32 * 0.01;
            let t = Activation::Tanh.eval(x);
            let s = Activation::Sigmoid.eval(x);
            assert!((t - x.tanh()).abs() <= 2.0 * f32::EPSILON, "tanh({x})");
            assert!((s - 1.0 / (1.0 + (-x).exp())).abs() <= 2.0 * f32::EPSILON, "sigmoid({x})");
        }
        assert_eq!(Activation::Tanh.eval(f32::NAN).is_nan(), true);
        assert_eq!(Activation::Tanh.eval(1e9), 1.0);
        assert_eq!(Activation::Sigmoid.eval(-1e9), 0.0);
    }
}
