//! Which instruction-set tiers our own kernels may use: what the CPU has, capped by the
//! `PPGEO_ISA` environment variable so that one machine can run (and test) every lower tier.
//! The x86-64 tiers, lowest first:
//! - `avx2`: AVX2 + FMA (fp32 FMA kernel; int8 on our 256-bit VPMADDUBSW kernel, without an
//!   8-bit dot product; the resize takes its scalar pass), as on AMD Zen 2/3 or an older Intel Core;
//! - `avxvnni`: also AVX-VNNI (int8 on 256-bit VPDPBUSD), as on Intel Alder Lake and later cores;
//! - `avx512`: also AVX-512 F/BW, and AVX-512 VNNI where the CPU has it (fp32 and int8 on 512-bit
//!   kernels; without VNNI, int8 on our 512-bit VPMADDUBSW kernel), as on AMD Zen 4 or Intel Ice
//!   Lake (with VNNI) and Intel Skylake-SP (without);
//! - `amx` (or unset, or `native`): also AMX (int8 and bf16 tiles), as on Intel Sapphire Rapids.
//!
//! The cap only removes tiers; it never claims a feature the CPU lacks. On other architectures
//! every query here answers "no" and the networks run on tract's own lowering.

use std::sync::OnceLock;

/// A tier: everything below it is allowed too.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Tier {
    Avx2,
    AvxVnni,
    Avx512,
    Amx,
}

impl Tier {
    pub const ALL: [Tier; 4] = [Tier::Avx2, Tier::AvxVnni, Tier::Avx512, Tier::Amx];

    /// The name `PPGEO_ISA` takes.
    pub fn name(self) -> &'static str {
        match self {
            Tier::Avx2 => "avx2",
            Tier::AvxVnni => "avxvnni",
            Tier::Avx512 => "avx512",
            Tier::Amx => "amx",
        }
    }
}

/// The `PPGEO_ISA` cap (the highest tier when unset).
pub fn cap() -> Tier {
    static CAP: OnceLock<Tier> = OnceLock::new();
    *CAP.get_or_init(|| match std::env::var("PPGEO_ISA").as_deref() {
        Err(_) | Ok("" | "native") => Tier::Amx,
        Ok(name) => match Tier::ALL.into_iter().find(|t| t.name() == name) {
            Some(t) => t,
            None => {
                // A typo must not silently run the full tier: take the lowest.
                let msg = format!("PPGEO_ISA={name:?} is not one of avx2, avxvnni, avx512, amx, native: using avx2");
                log::error!("{msg}");
                eprintln!("ppgeo: {msg}");
                Tier::Avx2
            }
        },
    })
}

/// The CPU has `feature` and the cap allows `tier`, the tier the feature belongs to.
#[cfg(target_arch = "x86_64")]
macro_rules! allowed {
    ($tier:expr, $($feature:tt),+) => {
        cap() >= $tier $(&& std::arch::is_x86_feature_detected!($feature))+
    };
}

/// AVX2 and FMA (the base of our x86 kernels).
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return allowed!(Tier::Avx2, "avx2", "fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// AVX-VNNI (256-bit VPDPBUSD in its VEX encoding), within the cap.
pub fn avx_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx2() && allowed!(Tier::AvxVnni, "avxvnni");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// AVX-512 F and BW, within the cap.
pub fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx2() && allowed!(Tier::Avx512, "avx512f", "avx512bw");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// AVX-512 VNNI, within the cap.
pub fn avx512_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx512() && allowed!(Tier::Avx512, "avx512vnni");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// AMX int8 tiles (with the kernel's permission from Linux), within the cap.
pub fn amx_int8() -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx512() && cap() >= Tier::Amx && tract_linalg::x86_64::amx::has_amx_int8();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// AMX bf16 tiles and the AVX-512 bf16 conversions our packing uses, within the cap.
pub fn amx_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx512() && allowed!(Tier::Amx, "avx512bf16") && tract_linalg::x86_64::amx_bf16::has_amx_bf16();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The ISA features our kernels may use here, for reports ("avx2 fma avx512f ..."), within the cap.
pub fn features() -> String {
    type Query = fn() -> bool;
    let all: [(&str, Query); 6] = [
        ("avx2+fma", avx2),
        ("avx-vnni", avx_vnni),
        ("avx512f+bw", avx512),
        ("avx512-vnni", avx512_vnni),
        ("amx-int8", amx_int8),
        ("amx-bf16", amx_bf16),
    ];
    let names: Vec<&str> = all.iter().filter(|(_, has)| has()).map(|(n, _)| *n).collect();
    if names.is_empty() {
        "none".into()
    } else {
        names.join(" ")
    }
}

/// The CPU's model name (`/proc/cpuinfo`), for reports.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|m| m.trim().into())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.into())
}
