//! int8 quantisation: symmetric weights per output channel (at load, here), symmetric activations
//! per tensor with the export's calibrated scale (while packing: `avx512`/`avx2`), and the i32
//! accumulators back to f32 with scale, bias and ReLU (here, at the kernel's vector width). Every int8
//! kernel computes the same exact i32 sums, so int8 outputs are the same on every tier.

use super::table::Simd;

/// `len` i32 accumulators at `p`, in place: f32 = fma(acc, scale, bias), plus the residual's
/// `len` values if there is one (the block's skip connection, fused), then ReLU if asked. The
/// same arithmetic at every width, and the same roundings as the unfused add after it, so int8
/// outputs are bit-identical across kernels and to the unfused graph.
///
/// # Safety
/// `p` has `len` values, and so has `residual`.
pub(super) unsafe fn dequantize_row(
    simd: Simd,
    p: *mut f32,
    len: usize,
    scale: f32,
    bias: f32,
    residual: Option<*const f32>,
    relu: bool,
) {
    #[cfg(target_arch = "x86_64")]
    match simd {
        Simd::Avx512 => super::avx512::dequantize_row(p, len, scale, bias, residual, relu),
        Simd::Avx2 => super::avx2::dequantize_row(p, len, scale, bias, residual, relu),
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("no kernels of ours on this architecture: {simd:?} {p:?} {len} {scale} {bias} {residual:?} {relu}")
}

/// Activations as int8 bytes with the tensor's scale: round_half_even(x * inv_scale) clamped to
/// [-127, 127] (`avx2::quantize`), for the packed path's padded planes and the direct path's
/// channel planes alike.
pub(super) fn quantize_activations(src: &[f32], inv_scale: f32, dst: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: every int8 kernel of the table needs AVX2 and FMA.
    unsafe {
        super::avx2::quantize(src, inv_scale, dst)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("no kernels of ours on this architecture: {} {inv_scale} {}", src.len(), dst.len())
}

/// Symmetric per-output-channel int8 weights: scale = max|w| / 127 (1 for an all-zero channel).
pub(super) fn quantize_weights(w: &[f32], cout: usize, k: usize) -> (Vec<i8>, Vec<f32>) {
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(cout);
    for row in w.chunks_exact(k).take(cout) {
        let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = if max > 0.0 { max / 127.0 } else { 1.0 };
        q.extend(row.iter().map(|v| (v / s).round_ties_even().clamp(-127.0, 127.0) as i8));
        scales.push(s);
    }
    (q, scales)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::kernel::{ConvKernel, Precision};
    use crate::fastconv::reference::{case, f32s, geometry, lacks, reference};
    use crate::fastconv::{table, Activation, ConvPath};

    #[test]
    fn int8_matches_integer_arithmetic_exactly() {
        if lacks(ConvPath::Int8) {
            return;
        }
        let (cin, cout, g) = (5, 19, geometry(false));
        let (x, w, b) = case(cin, cout, &g, 1, 3.0);
        let act_scale = 3.0 / 127.0;
        let choice = table::choose(ConvPath::Int8).unwrap();
        let k = ConvKernel::new(choice, &w, &b, cin, cout, g, Activation::Relu, Precision::Int8 { act_scale }, None)
            .unwrap();
        let got = k.run(&x, None).unwrap();
        let (qw, sw) = quantize_weights(&w, cout, cin * 9);
        let inv = 1.0 / act_scale;
        let want = reference(&x, &w, &b, cin, cout, &g, Activation::Relu, |o, terms| {
            // The kernel's arithmetic: exact i32 sums of int8 products, then one f32 fma.
            let acc: i32 = terms
                .iter()
                .enumerate()
                .map(|(i, &(_, v))| {
                    let qx = (v * inv).round_ties_even().clamp(-127.0, 127.0) as i32;
                    qx * qw[o * cin * 9 + i] as i32
                })
                .sum();
            (acc as f32).mul_add(sw[o] * act_scale, 0.0)
        });
        // The reference adds the bias after its own fma(acc, scale, 0); the kernel fuses it into
        // one fma: equal to within one rounding of the output.
        for (a, e) in f32s(&got).iter().zip(&want) {
            assert!((a - e).abs() <= 1e-6 * e.abs().max(1.0), "{a} vs {e}");
        }
        // And it is a real int8 approximation of the f32 convolution.
        let f32_ref = reference(&x, &w, &b, cin, cout, &g, Activation::Relu, |_, t| t.iter().map(|(a, b)| a * b).sum());
        let worst = f32s(&got).iter().zip(&f32_ref).map(|(a, e)| (a - e).abs()).fold(0f32, f32::max);
        assert!(worst > 0.0 && worst < 0.25, "int8 vs f32: {worst}");
    }

    /// The residual fused into the requantisation gives the unfused graph's bits: the
    /// convolution's f32 output, plus the residual, then ReLU, each rounded as tract's ops do; at
    /// every int8 kernel this CPU has, with one and two threads (other splits of the rows).
    #[test]
    fn fused_residual_is_the_unfused_add_bit_for_bit() {
        if lacks(ConvPath::Int8) {
            return;
        }
        let (cin, cout, g) = (6, 21, geometry(false));
        let (x, w, b) = case(cin, cout, &g, 2, 2.0);
        let (ho, wo) = g.out_hw();
        let residual = crate::fastconv::reference::values(cout * ho * wo, 9, 1.5);
        let act_scale = 2.0 / 127.0;
        let team = Some(std::sync::Arc::new(crate::fastconv::team::Team::new(2).unwrap()));
        for choice in table::all_runnable(ConvPath::Int8) {
            let plain = ConvKernel::new(
                choice,
                &w,
                &b,
                cin,
                cout,
                g,
                Activation::Identity,
                Precision::Int8 { act_scale },
                None,
            )
            .unwrap();
            let conv = plain.run(&x, None).unwrap();
            let want: Vec<f32> = f32s(&conv).iter().zip(&residual).map(|(c, r)| (c + r).max(0.0)).collect();
            for t in [None, team.clone()] {
                let fused =
                    ConvKernel::new(choice, &w, &b, cin, cout, g, Activation::Relu, Precision::Int8 { act_scale }, t)
                        .unwrap();
                let got = fused.run(&x, Some(&residual)).unwrap();
                for (i, (a, e)) in f32s(&got).iter().zip(&want).enumerate() {
                    assert_eq!(a.to_bits(), e.to_bits(), "{} at {i}: {a} vs {e}", choice.name);
                }
            }
        }
    }

    #[test]
    fn weights_quantise_per_channel_within_half_a_step() {
        let w = [0.5f32, -1.0, 0.25, 0.0, 0.0, 0.0, 3.0, 1.5, -3.0];
        let (q, s) = quantize_weights(&w, 3, 3);
        assert_eq!(s, vec![1.0 / 127.0, 1.0, 3.0 / 127.0]);
        assert_eq!(&q[..3], &[64, -127, 32]);
        assert_eq!(&q[3..6], &[0, 0, 0]);
        assert_eq!(&q[6..], &[127, 64, -127]);
        for (i, (&v, &qi)) in w.iter().zip(&q).enumerate() {
            assert!((qi as f32 * s[i / 3] - v).abs() <= s[i / 3] / 2.0);
        }
    }
}
