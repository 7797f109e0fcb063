//! DepthNet's ELU over a block the convolution has just written, while it is in cache and on the
//! thread that wrote it (tract runs the ELU as four single-threaded passes over the whole
//! tensor: Exp, minus 1, a comparison with 0 and a select). The arithmetic is tract's, so the
//! fused output is the unfused graph's bit for bit: tract-linalg's exp kernel (the one tract's
//! Exp op runs), then exp(x) - 1 wherever x is not above 0.

use tract_linalg::element_wise::ElementWise;
use tract_linalg::Func;
use tract_onnx::prelude::*;

use super::Activation;

/// Values the exp kernel is given at once: whole vectors from an aligned buffer, so that each
/// value takes the same path through the kernel wherever it lies in the row.
const BLOCK: usize = 256;

#[repr(C, align(64))]
struct Block([f32; BLOCK]);

/// tract-linalg's exp for f32 on this CPU.
pub(super) struct Elu {
    exp: Box<dyn ElementWise<f32>>,
}

impl Elu {
    /// The pass a convolution followed by `activation` runs: only ELU needs one.
    pub(super) fn for_activation(activation: Activation) -> TractResult<Option<Self>> {
        Ok(match activation {
            Activation::Elu => Some(Elu { exp: Func::Exp.ew_f32()? }),
            Activation::Identity | Activation::Relu => None,
        })
    }

    /// ELU (alpha 1) of `len` values at `p`, in place.
    ///
    /// # Safety
    /// `p` has `len` values that nothing else reads or writes meanwhile.
    pub(super) unsafe fn run(&self, p: *mut f32, len: usize) -> TractResult<()> {
        let row = std::slice::from_raw_parts_mut(p, len);
        let mut e = Block([0.0; BLOCK]);
        for chunk in row.chunks_mut(BLOCK) {
            let n = chunk.len();
            // Whole blocks of the widest kernel (64 values); the zeros past n are not read back.
            let whole = n.next_multiple_of(64);
            e.0[..n].copy_from_slice(chunk);
            e.0[n..whole].fill(0.0);
            self.exp.run(&mut e.0[..whole])?;
            for (x, &ex) in chunk.iter_mut().zip(&e.0) {
                // tract's graph: Iff(0 < x, x, exp(x) - 1); NaN takes the second branch. A
                // select, not a branch: it vectorises.
                *x = if 0.0 < *x { *x } else { ex - 1.0 };
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::fastconv::reference::{conv_model, lacks, run_model as run, values, wire_activation, Spec};
    use crate::fastconv::{lower_convolutions, Activation, ActivationScales, ConvPath};
    use tract_onnx::prelude::*;

    /// The fused ELU gives the bits of tract's own four ops run on the unfused convolution's
    /// output: on every path this CPU has, with one and two threads, over a DepthNet decoder's
    /// reflect-padded 3x3 convolution whose outputs are about half negative.
    #[test]
    fn fused_elu_is_tracts_elu_bit_for_bit() {
        let spec = |activation| Spec {
            cin: 8,
            cout: 12,
            h: 9,
            w: 37,
            kh: 3,
            kw: 3,
            stride: [1, 1],
            pad_before: [0, 0],
            pad_after: [0, 0],
            group: 1,
            reflect: 1,
            activation,
            scalar_bias: false,
        };
        let s = spec(Activation::Identity);
        let (w, b) = (values(s.weights_len(), 2, 0.3), values(s.cout, 3, 0.2));
        let x = tensor1(&values(s.cin * s.h * s.w, 1, 2.0)).into_shape(&[1, s.cin, s.h, s.w]).unwrap();
        let scales = ActivationScales::from([("conv".to_string(), 2.0 / 127.0)]);
        let (ho, wo) = s.out_hw();
        for path in [ConvPath::Fp32, ConvPath::Bf16, ConvPath::Int8] {
            if lacks(path) {
                continue;
            }
            for threads in [1, 2] {
                let lowered = |activation| {
                    let mut m = conv_model(&spec(activation), &w, &b).unwrap();
                    assert_eq!(lower_convolutions(&mut m, path, threads, &scales).unwrap(), 1);
                    m
                };
                let conv = run(lowered(Activation::Identity), x.clone());
                let fused = run(lowered(Activation::Elu), x.clone());
                let mut elu = TypedModel::default();
                let y = elu.add_source("y", f32::fact([1, s.cout, ho, wo])).unwrap();
                let out = wire_activation(&mut elu, Activation::Elu, y).unwrap();
                elu.select_output_outlets(&[out]).unwrap();
                let want = run(elu, tensor1(&conv).into_shape(&[1, s.cout, ho, wo]).unwrap());
                let negative = conv.iter().filter(|v| **v < 0.0).count();
                assert!(negative > conv.len() / 4 && negative < conv.len() * 3 / 4, "{negative} of {}", conv.len());
                for (i, (a, e)) in fused.iter().zip(&want).enumerate() {
                    assert_eq!(a.to_bits(), e.to_bits(), "{path:?}, {threads} thread(s), at {i}: {a} vs {e}");
                }
            }
        }
    }
}
