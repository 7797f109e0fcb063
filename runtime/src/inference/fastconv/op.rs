//! [`FastConv`]: the tract op standing in for a lowered convolution (+ ReLU) in the typed graph.

use std::fmt;
use std::sync::Arc;

use super::kernel::ConvKernel;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// The tract op standing in for a lowered convolution (+ ReLU).
#[derive(Clone)]
pub struct FastConv {
    pub(super) kernel: Arc<ConvKernel>,
}

impl fmt::Debug for FastConv {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        let k = &self.kernel;
        write!(
            f,
            "FastConv({:?}, {}->{} {}x{}/{} pad {}{}{})",
            k.precision,
            k.cin,
            k.cout,
            k.g.kh,
            k.g.kw,
            k.g.stride,
            k.g.pad,
            if k.g.reflect { " reflect" } else { "" },
            if k.relu { " +relu" } else { "" }
        )
    }
}

impl PartialEq for FastConv {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.kernel, &other.kernel)
    }
}

impl Eq for FastConv {}

impl Op for FastConv {
    fn name(&self) -> StaticName {
        "PpgeoConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{self:?}")])
    }

    op_as_typed_op!();
}

impl EvalOp for FastConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let out = self.kernel.run(inputs[0].try_as_plain_ram()?.as_slice::<f32>()?)?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for FastConv {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.kernel.g.out_shape(self.kernel.cout))))
    }

    as_op!();
}
