//! Our lowering of the networks' 2-D convolutions onto tract-linalg's matrix kernels.
//!
//! Why: tract's own lowering leaves its fast kernels idle (single-threaded im2col into a generic
//! packing; its AMX kernels cannot be fed by its im2col). Here, per convolution:
//! - weights [O, I*KH*KW] are packed once at load with the chosen kernel's own A packer;
//! - per run, the input is padded once (zeros, or a mirror of itself where a reflect Pad fed the
//!   convolution: that Pad is absorbed), and im2col is written *directly* into the kernel's
//!   packed-B panel layout, in L2-sized chunks that the kernel consumes at once;
//! - the kernel runs with bias and ReLU fused, storing straight into the output (int8: the
//!   requantisation also adds a ResNet block's skip connection, where the add follows the conv);
//!   DepthNet's ELU runs over each block the kernel has just written (`activation`);
//! - the 1x1 convolutions that tract's declutter turns into matrix products (ResNet's
//!   downsample, after a Downsample of each axis) are taken back as strided convolutions, and
//!   max pools and the input normalisation run on the same team;
//! - work is split by output columns (or rows, when there are few columns) over the network's
//!   worker [`Team`](team::Team). Each output element is one kernel dot product over the full K in a fixed
//!   order, whatever the split, so results are bit-identical for any thread count.
//!
//! Precision (the kernel per CPU tier is `table`'s): `Fp32` runs tract's f32 kernels (AVX-512 or
//! FMA, the same arithmetic as tract's; on FMA the 3x3 stride-1 convolutions as Winograd, see
//! `winograd`, and those with few output channels directly, see `narrow`); `Bf16` rounds weights and im2col values to bf16 (round to
//! nearest even) and accumulates in f32 on AMX; `Int8` quantises weights per output channel and
//! the input with the export's calibrated per-tensor scale (symmetric, [-127, 127]), accumulates
//! exact i32 sums (AMX, AVX-512 VNNI (ours), AVX-VNNI, or our VPMADDUBSW kernel at 512 or 256 bits: the
//! same sums on every tier) and turns the i32 block into f32 with scale, bias and ReLU in one pass while it is
//! in cache. tract stays the graph engine and loader:
//! [`lower_convolutions`] is a model transform on its typed graph, and every convolution it cannot
//! take (groups, dilation, asymmetric padding, another CPU) stays tract's.
//!
//! Files, one job each:
//! - `rewrite`: the model transform that finds the convolutions we can take and replaces them
//! - `packing`: input padding, im2col into the kernels' B panels, weight (A) packing
//! - `table`: the kernels per path and ISA tier, best first (tract-linalg's, and ours)
//! - `maddubs`: our int8 kernels: VPMADDUBSW for x86 CPUs without an 8-bit dot product, and
//!   VPDPBUSD on AVX-512 VNNI
//! - `direct`: int8 convolutions on our VNNI and AVX2 kernels read the quantised input itself,
//!   four channels interleaved per pixel, instead of im2col panels (at any stride on channel
//!   lanes, at stride 1 on pixel lanes)
//! - `avx512`, `avx2`: the SIMD of packing and requantisation at each vector width
//! - `kernel`: one convolution's packed weights and its run, split over the team
//! - `winograd`: the fp32 path's 3x3 stride-1 convolutions as Winograd F(2x2, 3x3), where the
//!   kernel table asks for it
//! - `narrow`: the fp32 path's stride-1 convolutions with few output channels, computed directly
//!   (on FMA, where the kernel table asks for it)
//! - `activation`: the ELU pass over a written block (ReLU is fused in the kernels)
//! - `quant`: int8 quantisation (weights per channel, activations per tensor) and requantisation
//! - `op`: [`FastConv`], the tract op standing in for a lowered convolution
//! - `pool`: [`FastMaxPool`], max pooling over the same team (tract's runs on one thread)
//! - `normalize`: [`FastNormalize`], the input normalisation over the same team
//! - [`team`]: the worker threads a network's convolutions are split over
//! - `tract_op`: the tract plumbing the three ops share

#[macro_use]
mod tract_op;

mod activation;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod direct;
mod kernel;
#[cfg(target_arch = "x86_64")]
mod maddubs;
mod narrow;
mod normalize;
mod op;
mod packing;
mod pool;
mod quant;
mod rewrite;
mod table;
pub mod team;
mod winograd;

#[cfg(test)]
mod proptest;
#[cfg(test)]
mod reference;

pub use kernel::ConvKernel;
pub use normalize::FastNormalize;
pub use op::FastConv;
pub use pool::FastMaxPool;
pub use rewrite::lower_convolutions;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::ensure;

/// Which arithmetic the lowered convolutions use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvPath {
    /// tract's own lowering (the reference).
    #[default]
    Tract,
    /// Ours, f32 (AVX-512 or AVX2 FMA).
    Fp32,
    /// Ours, bf16 inputs and weights with f32 accumulation on AMX.
    Bf16,
    /// Ours, int8 (AMX, AVX-512 VNNI, AVX-VNNI, or VPMADDUBSW on AVX-512 BW / AVX2): per-output-channel symmetric weights, per-tensor symmetric activations
    /// with the scale calibrated at export (the manifest's int8 table). A convolution without a
    /// calibrated scale runs on bf16 (or fp32 where bf16 is not available).
    Int8,
}

impl ConvPath {
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "tract" => Some(ConvPath::Tract),
            "fp32" => Some(ConvPath::Fp32),
            "bf16" => Some(ConvPath::Bf16),
            "int8" => Some(ConvPath::Int8),
            _ => None,
        }
    }

    /// The path's name in the config (`models.conv`): the inverse of [`from_name`](Self::from_name).
    pub fn name(self) -> &'static str {
        match self {
            ConvPath::Tract => "tract",
            ConvPath::Fp32 => "fp32",
            ConvPath::Bf16 => "bf16",
            ConvPath::Int8 => "int8",
        }
    }

    /// What the CPU needs for the path, for messages; empty for tract's, which runs anywhere.
    pub fn requirement(self) -> &'static str {
        match self {
            ConvPath::Tract => "",
            ConvPath::Fp32 => "AVX2 + FMA",
            ConvPath::Bf16 => "AMX bf16",
            ConvPath::Int8 => "AVX2 + FMA",
        }
    }

    /// Why the path is not available here, for messages ("this CPU has no ...", or the cap).
    pub fn unavailable_reason(self) -> String {
        let cap = crate::inference::isa::cap();
        if cap == crate::inference::isa::Tier::Amx {
            format!("this CPU has no {}", self.requirement())
        } else {
            format!("this CPU within PPGEO_ISA={} has no {}", cap.name(), self.requirement())
        }
    }

    /// Whether this CPU can run the path, within the `PPGEO_ISA` cap (tract's is always available).
    pub fn available(self) -> bool {
        self == ConvPath::Tract || table::choose(self).is_some()
    }

    /// tract-linalg's matrix kernel the path runs on here (None for tract's own lowering, or a
    /// path the CPU lacks).
    pub fn kernel(self) -> Option<&'static str> {
        table::choose(self).map(|k| k.name)
    }

    /// The float path an int8 model uses for its uncalibrated convolutions.
    fn float_fallback() -> Self {
        if ConvPath::Bf16.available() {
            ConvPath::Bf16
        } else {
            ConvPath::Fp32
        }
    }
}

/// Per-tensor activation scales for the int8 path, by ONNX convolution node name: the input of
/// convolution `name` is quantised as round(x / scale), clamped to [-127, 127].
pub type ActivationScales = std::collections::BTreeMap<String, f32>;

/// What follows a lowered convolution's bias, applied in the pass that writes its output.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Activation {
    Identity,
    /// max(x, 0): ResNet's.
    Relu,
    /// x where x > 0, else exp(x) - 1: DepthNet's decoder's (ELU, alpha 1), with tract's exp.
    Elu,
}

impl Activation {
    /// As the op's description writes it.
    fn suffix(self) -> &'static str {
        match self {
            Activation::Identity => "",
            Activation::Relu => " +relu",
            Activation::Elu => " +elu",
        }
    }
}

/// The shape of one lowered convolution: the unpadded input (h, w), the kernel, one stride and
/// one padding for both axes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Geometry {
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    /// NCHW with N = 1 (else CHW).
    batched: bool,
    /// The padding mirrors the input (ONNX Pad mode reflect) instead of zeros.
    reflect: bool,
}

impl Geometry {
    fn out_hw(&self) -> (usize, usize) {
        ((self.h + 2 * self.pad - self.kh) / self.stride + 1, (self.w + 2 * self.pad - self.kw) / self.stride + 1)
    }

    /// A lowered convolution's input, [1, cin, h, w], has the values its kernels will read.
    fn check_input(&self, input: &[f32], cin: usize) -> TractResult<()> {
        let expected = cin * self.h * self.w;
        ensure!(input.len() == expected, "conv input has {} values, expected {expected}", input.len());
        Ok(())
    }

    fn out_shape(&self, cout: usize) -> TVec<usize> {
        let (ho, wo) = self.out_hw();
        if self.batched {
            tvec![1, cout, ho, wo]
        } else {
            tvec![cout, ho, wo]
        }
    }
}
