//! [`FastConv`]: the tract op standing in for a lowered convolution (+ activation) in the typed
//! graph.

use std::fmt;
use std::sync::Arc;

use super::kernel::ConvKernel;
use super::narrow::Narrow;
use super::winograd::Winograd;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// How a convolution is lowered.
pub(super) enum Lowered {
    /// im2col into the kernel's panels (every path).
    Im2col(Box<ConvKernel>),
    /// Winograd F(2x2, 3x3) (fp32, 3x3 stride 1, where the kernel table says so).
    Winograd(Box<Winograd>),
    /// Direct, pixels on the lanes (fp32, stride 1, few output channels, where the kernel table
    /// says so).
    Narrow(Box<Narrow>),
}

impl Lowered {
    fn run(&self, input: &[f32], residual: Option<&[f32]>) -> TractResult<Tensor> {
        match self {
            Lowered::Im2col(k) => k.run(input, residual),
            Lowered::Winograd(k) => {
                ensure!(residual.is_none(), "Winograd convolutions take no residual");
                k.run(input)
            }
            Lowered::Narrow(k) => {
                ensure!(residual.is_none(), "direct fp32 convolutions take no residual");
                k.run(input)
            }
        }
    }

    fn out_shape(&self) -> TVec<usize> {
        match self {
            Lowered::Im2col(k) => k.g.out_shape(k.cout),
            Lowered::Winograd(k) => k.g.out_shape(k.cout),
            Lowered::Narrow(k) => k.g.out_shape(k.cout),
        }
    }
}

/// The tract op standing in for a lowered convolution (+ activation), with a second input where the
/// block's residual add is fused into it.
#[derive(Clone)]
pub struct FastConv {
    pub(super) kernel: Arc<Lowered>,
    pub(super) residual: bool,
}

impl fmt::Debug for FastConv {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        let (arithmetic, cin, cout, g, activation) = match &*self.kernel {
            Lowered::Im2col(k) => (format!("{:?}", k.precision), k.cin, k.cout, k.g, k.activation),
            Lowered::Winograd(k) => ("Float(Fp32) Winograd F(2x2,3x3)".to_string(), k.cin, k.cout, k.g, k.activation),
            Lowered::Narrow(k) => ("Float(Fp32) direct".to_string(), k.cin, k.cout, k.g, k.activation),
        };
        write!(
            f,
            "FastConv({arithmetic}, {cin}->{cout} {}x{}/{} pad {}{}{}{})",
            g.kh,
            g.kw,
            g.stride,
            g.pad,
            if g.reflect { " reflect" } else { "" },
            if self.residual { " +residual" } else { "" },
            activation.suffix()
        )
    }
}

ppgeo_op!(FastConv, "PpgeoConv", kernel);

impl EvalOp for FastConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let residual = match inputs.get(1) {
            Some(r) => Some(r.try_as_plain_ram()?.as_slice::<f32>()?),
            None => None,
        };
        let out = self.kernel.run(inputs[0].try_as_plain_ram()?.as_slice::<f32>()?, residual)?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for FastConv {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.kernel.out_shape())))
    }

    as_op!();
}
