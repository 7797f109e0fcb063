//! The kernel table: for each convolution path, tract-linalg's matrix kernels in order of
//! preference, each with the ISA it needs and the B (im2col) panel layout it reads. The first
//! entry the running CPU has (within the `PPGEO_ISA` cap) and tract-linalg was built with is the
//! one a convolution uses. This is the only place that names kernels or tiers; an architecture
//! without entries runs every convolution on tract's own lowering.

use std::sync::OnceLock;

#[cfg(target_arch = "x86_64")]
use super::maddubs::Width;
use super::ConvPath;
use crate::inference::isa;

/// How the kernel reads B, the panel of im2col columns our packing writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum BLayout {
    /// f32, for each k the panel's `nr` columns (tract's `PackedFormat` f32).
    F32,
    /// bf16, per pair of k the 16 columns' two values (`PackedBf16K2(16)`).
    Bf16K2,
    /// int8, per block of 4 k each column's 4 bytes (`PackedI8K4(nr)`).
    I8K4,
}

/// The vector width our packing and requantisation use beside the kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Simd {
    /// 512-bit (AVX-512 F/BW): panels up to 16 columns.
    Avx512,
    /// 256-bit (AVX2 + FMA): panels up to 8 columns.
    Avx2,
}

/// Whose matrix kernel an entry is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Engine {
    /// tract-linalg's, found by name.
    Tract,
    /// Ours (`maddubs`), for int8: VPMADDUBSW where the CPU has no 8-bit dot product, VPDPBUSD on
    /// AVX-512 VNNI.
    #[cfg(target_arch = "x86_64")]
    Maddubs(Width),
}

/// One kernel of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct KernelChoice {
    /// The kernel's name (tract-linalg's, or ours: `ppgeo_...`).
    pub name: &'static str,
    pub engine: Engine,
    /// Which of the kernel's packings (its `packings()` index) it runs with (tract's only).
    pub packing: usize,
    pub b: BLayout,
    pub simd: Simd,
    /// B panels hold K padded to a multiple of this, with zeros (the AMX tiles read 64 int8 or
    /// 32 bf16 values of K at once; the other kernels take their packer's own padding: 1).
    pub k_tile: usize,
    /// fp32: 3x3 stride-1 convolutions run as Winograd F(2x2, 3x3) on this kernel (`winograd`):
    /// where the kernel already runs near the core's sgemm rate and only fewer multiplies pay.
    pub winograd: bool,
    /// int8: convolutions read the quantised input itself where it pays, no im2col (`direct`).
    pub direct: bool,
    /// fp32: stride-1 convolutions with few output channels run directly, without this kernel
    /// (`narrow`): where its 16-row tile would compute mostly padding.
    pub narrow: bool,
}

const fn entry(name: &'static str, packing: usize, b: BLayout, simd: Simd, k_tile: usize) -> KernelChoice {
    KernelChoice {
        name,
        engine: Engine::Tract,
        packing,
        b,
        simd,
        k_tile,
        winograd: false,
        direct: false,
        narrow: false,
    }
}

impl KernelChoice {
    const fn with_winograd(self) -> Self {
        KernelChoice { winograd: true, ..self }
    }

    const fn with_direct(self) -> Self {
        KernelChoice { direct: true, ..self }
    }

    const fn with_narrow(self) -> Self {
        KernelChoice { narrow: true, ..self }
    }
}

/// Our VPMADDUBSW kernel at `width`, on the packer's K4 panels of that width.
#[cfg(target_arch = "x86_64")]
const fn maddubs(name: &'static str, width: Width, simd: Simd) -> KernelChoice {
    KernelChoice {
        name,
        engine: Engine::Maddubs(width),
        packing: 0,
        b: BLayout::I8K4,
        simd,
        k_tile: 1,
        winograd: false,
        direct: false,
        narrow: false,
    }
}

/// The kernels of `path`, best first, each with the ISA query that allows it.
#[cfg(target_arch = "x86_64")]
fn candidates(path: ConvPath) -> Vec<(fn() -> bool, KernelChoice)> {
    use BLayout::*;
    use Simd::*;
    // The zmm 16x16 VNNI tile pays only on cores with two 512-bit FMA ports (tract-linalg's
    // probe); elsewhere tract's ymm one.
    let dual_fma = || isa::avx512_vnni() && tract_linalg::x86_64::fma_width::has_dual_avx512_fma();
    match path {
        ConvPath::Tract => vec![],
        ConvPath::Fp32 => vec![
            (isa::avx512, entry("avx512_mmm_f32_16x12", 0, F32, Avx512, 1)),
            (isa::avx2, entry("fma_mmm_f32_16x6", 0, F32, Avx2, 1).with_winograd().with_narrow()),
        ],
        ConvPath::Bf16 => vec![(isa::amx_bf16, entry("avx512amx_mmm_f32_16x16", 1, Bf16K2, Avx512, 32))],
        ConvPath::Int8 => vec![
            (isa::amx_int8, entry("avx512amx_mmm_i32_16x16", 1, I8K4, Avx512, 64)),
            // Ours: one VPDPBUSD per row and 4 k, the activations' sign folded into the offsets
            // (`maddubs`); tract's 16x16 also sums each column for its offset and adds per row.
            // Most convolutions without im2col (`direct`, channel and pixel lanes).
            (dual_fma, maddubs("ppgeo_vnni_i32_8x32", Width::Vnni512, Avx512).with_direct()),
            (isa::avx512_vnni, entry("avx512vnni_mmm_i32_8x8", 1, I8K4, Avx2, 1)),
            (isa::avx_vnni, entry("avxvnni_mmm_i32_8x8", 1, I8K4, Avx2, 1)),
            // No 8-bit dot product: ours, on VPMADDUBSW (tract's AVX2 int8 kernel widens to 16
            // bits and is slower than its fp32 one).
            (isa::avx512, maddubs("ppgeo_maddubs_i32_8x16", Width::Avx512, Avx512)),
            (isa::avx2, maddubs("ppgeo_maddubs_i32_8x8", Width::Avx2, Avx2).with_direct()),
        ],
    }
}

/// No kernels of ours outside x86-64 yet (tract-linalg's NEON kernels would go here, with
/// packing of their own): every convolution stays tract's.
#[cfg(not(target_arch = "x86_64"))]
fn candidates(_: ConvPath) -> Vec<(fn() -> bool, KernelChoice)> {
    vec![]
}

/// The widest vectors the CPU has within `PPGEO_ISA`, for the passes outside the matrix kernels.
pub(super) fn widest_simd() -> Option<Simd> {
    if crate::inference::isa::avx512() {
        Some(Simd::Avx512)
    } else if crate::inference::isa::avx2() {
        Some(Simd::Avx2)
    } else {
        None
    }
}

/// The kernel `path` uses on this CPU, if it has one. The CPU and the cap do not change while
/// the process runs: the table is read once.
pub(super) fn choose(path: ConvPath) -> Option<KernelChoice> {
    static CHOSEN: OnceLock<Vec<(ConvPath, Option<KernelChoice>)>> = OnceLock::new();
    let first = |p| candidates(p).into_iter().find(|(allowed, k)| allowed() && runnable(k)).map(|(_, k)| k);
    let chosen = CHOSEN.get_or_init(|| {
        [ConvPath::Tract, ConvPath::Fp32, ConvPath::Bf16, ConvPath::Int8].into_iter().map(|p| (p, first(p))).collect()
    });
    chosen.iter().find(|(p, _)| *p == path).and_then(|(_, k)| *k)
}

/// Every kernel of `path`'s table this CPU runs, ignoring the `PPGEO_ISA` cap (for tests that
/// compare the tiers in one process).
#[cfg(test)]
pub(super) fn all_runnable(path: ConvPath) -> Vec<KernelChoice> {
    candidates(path).into_iter().map(|(_, k)| k).filter(runnable).collect()
}

/// This CPU runs the kernel (whatever the cap): tract-linalg has it and its runtime probe passes,
/// or it is ours and the CPU has its ISA.
fn runnable(k: &KernelChoice) -> bool {
    match k.engine {
        Engine::Tract => kernel(k.name).is_some(),
        #[cfg(target_arch = "x86_64")]
        Engine::Maddubs(Width::Avx2) => std::arch::is_x86_feature_detected!("avx2"),
        #[cfg(target_arch = "x86_64")]
        Engine::Maddubs(Width::Vnni512) => {
            std::arch::is_x86_feature_detected!("avx512bw") && std::arch::is_x86_feature_detected!("avx512vnni")
        }
        Engine::Maddubs(Width::Avx512) => {
            std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bw")
        }
    }
}

/// tract-linalg's kernel of that name, if it was built in and this CPU runs it.
pub(super) fn kernel(name: &str) -> Option<Box<dyn tract_linalg::mmm::MatMatMul>> {
    tract_linalg::mmm::MmmDispatch::native().runnable().iter().find(|k| k.name() == name).cloned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::kernel::{ConvKernel, Precision};
    use crate::fastconv::reference::{case, f32s, geometry, reference};
    use crate::fastconv::Activation::{Identity, Relu};
    use crate::inference::isa::Tier;

    /// What each path resolves to under the cap, from the CPU's own feature flags.
    #[test]
    fn each_path_takes_the_best_kernel_the_cpu_has_within_the_cap() {
        #[cfg(target_arch = "x86_64")]
        {
            let has = |f: &str| match f {
                "avx2" => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
                "avx512" => {
                    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bw")
                }
                "avx512vnni" => std::arch::is_x86_feature_detected!("avx512vnni"),
                "avxvnni" => std::arch::is_x86_feature_detected!("avxvnni"),
                "amx" => tract_linalg::x86_64::amx::has_amx_int8(),
                _ => unreachable!(),
            };
            let cap = isa::cap();
            let dual_fma = tract_linalg::x86_64::fma_width::has_dual_avx512_fma();
            let fp32 = choose(ConvPath::Fp32).map(|k| k.name);
            let int8 = choose(ConvPath::Int8).map(|k| k.name);
            eprintln!("PPGEO_ISA cap {}: fp32 {fp32:?}, int8 {int8:?}, bf16 {:?}", cap.name(), choose(ConvPath::Bf16));
            let want_fp32 = if cap >= Tier::Avx512 && has("avx512") {
                Some("avx512_mmm_f32_16x12")
            } else if has("avx2") {
                Some("fma_mmm_f32_16x6")
            } else {
                None
            };
            assert_eq!(fp32, want_fp32);
            let int8_tier = if cap >= Tier::Amx && has("amx") {
                "amx"
            } else if cap >= Tier::Avx512 && has("avx512") && has("avx512vnni") && dual_fma {
                "ppgeo_vnni_i32_8x32"
            } else if cap >= Tier::Avx512 && has("avx512") && has("avx512vnni") {
                "avx512vnni"
            } else if cap >= Tier::AvxVnni && has("avxvnni") {
                "avxvnni"
            } else if cap >= Tier::Avx512 && has("avx512") {
                "ppgeo_maddubs_i32_8x16"
            } else if has("avx2") {
                "ppgeo_maddubs_i32_8x8"
            } else {
                "none"
            };
            let prefix = int8.map(|n| {
                if n.starts_with("ppgeo_") {
                    n.to_string()
                } else {
                    n.split("_mmm").next().unwrap().replace("avx512amx", "amx")
                }
            });
            assert_eq!(prefix.as_deref().unwrap_or("none"), int8_tier);
            assert_eq!(choose(ConvPath::Bf16).is_some(), isa::amx_bf16());
        }
    }

    /// Every int8 kernel computes the same exact i32 sums, and the requantisation is the same at
    /// each width: the outputs agree bit for bit across tiers. The f32 kernels each match the
    /// reference.
    #[test]
    fn int8_is_bit_identical_across_kernels_and_fp32_matches_on_each() {
        let (cin, cout) = (7, 21);
        for reflect in [false, true] {
            let g = geometry(reflect);
            let (x, w, b) = case(cin, cout, &g, 3, 2.0);
            // A kernel that reads its inputs directly runs on im2col panels too.
            let int8: Vec<_> = all_runnable(ConvPath::Int8)
                .into_iter()
                .flat_map(|k| if k.direct { vec![k, KernelChoice { direct: false, ..k }] } else { vec![k] })
                .collect();
            if int8.is_empty() {
                eprintln!("SKIPPED: no int8 kernel on this CPU");
            }
            let mut first: Option<(&str, Vec<f32>)> = None;
            for k in int8 {
                let conv =
                    ConvKernel::new(k, &w, &b, cin, cout, g, Relu, Precision::Int8 { act_scale: 2.0 / 127.0 }, None)
                        .unwrap();
                let got = f32s(&conv.run(&x, None).unwrap()).to_vec();
                eprintln!("int8 kernel {}{} ran", k.name, if k.direct { " (direct)" } else { "" });
                match &first {
                    None => first = Some((k.name, got)),
                    Some((name, want)) => {
                        assert!(want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "{} vs {name}", k.name)
                    }
                }
            }
            let want = reference(&x, &w, &b, cin, cout, &g, Identity, |_, t| t.iter().map(|(a, b)| a * b).sum());
            for k in all_runnable(ConvPath::Fp32) {
                let conv =
                    ConvKernel::new(k, &w, &b, cin, cout, g, Identity, Precision::Float(ConvPath::Fp32), None).unwrap();
                let got = conv.run(&x, None).unwrap();
                for (a, e) in f32s(&got).iter().zip(&want) {
                    assert!((a - e).abs() <= 1e-5 * e.abs().max(1.0), "{}: {a} vs {e}", k.name);
                }
                eprintln!("fp32 kernel {} ran", k.name);
            }
        }
    }
}
