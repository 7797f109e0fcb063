//! Which instruction-set tiers our own kernels may use: what the CPU has, capped by the
//! `PPGEO_ISA` environment variable so that one machine can run (and test) every lower tier:
//! - `avx2`: no AVX-512 and no AMX (our convolution paths are off: tract's own lowering; the
//!   resize takes its scalar pass), as on an AVX2-only CPU;
//! - `avx512`: AVX-512 without AMX (fp32 only);
//! - unset or `native`: everything the CPU has.
//!
//! The cap only removes tiers; it never claims one the CPU lacks.

use std::sync::OnceLock;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Tier {
    Avx2,
    Avx512,
    Native,
}

fn cap() -> Tier {
    static CAP: OnceLock<Tier> = OnceLock::new();
    *CAP.get_or_init(|| match std::env::var("PPGEO_ISA").as_deref() {
        Err(_) | Ok("" | "native") => Tier::Native,
        Ok("avx512") => Tier::Avx512,
        Ok("avx2") => Tier::Avx2,
        Ok(other) => {
            // A typo must not silently run the full tier: take the lowest.
            log::error!("PPGEO_ISA={other:?} is not one of avx2, avx512, native: using avx2");
            eprintln!("ppgeo: PPGEO_ISA={other:?} is not one of avx2, avx512, native: using avx2");
            Tier::Avx2
        }
    })
}

/// AVX-512 F and BW, if the cap allows it.
pub fn avx512() -> bool {
    cap() >= Tier::Avx512
        && std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
}

/// AMX may be used (the caller checks the AMX features it needs).
pub fn amx_allowed() -> bool {
    cap() >= Tier::Native && avx512()
}
