//! Robust aggregation of per-pair intrinsics: per-parameter median and MAD, rejection of pairs
//! with any parameter beyond 3 robust sigmas (1.4826 MAD, the normal-consistent scale), and the
//! median of the inliers with their robust spread.

use ppgeo_runtime::geometry::Intrinsics;

/// Normal-consistency constant: 1.4826 MAD estimates sigma for Gaussian data.
pub const MAD_TO_SIGMA: f32 = 1.4826;
/// A pair is an outlier when any parameter is further than this many sigmas from the median.
pub const REJECT_SIGMAS: f32 = 3.0;

pub fn median(values: &mut [f32]) -> f32 {
    assert!(!values.is_empty());
    values.sort_by(|a, b| a.total_cmp(b));
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

/// Median absolute deviation from `centre`.
pub fn mad(values: &[f32], centre: f32) -> f32 {
    let mut d: Vec<f32> = values.iter().map(|v| (v - centre).abs()).collect();
    median(&mut d)
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobustIntrinsics {
    pub k: Intrinsics,
    /// 1.4826 MAD of each parameter over the inliers (fx, fy, cx, cy).
    pub spread: [f32; 4],
    pub used: usize,
    pub total: usize,
}

fn params(k: &Intrinsics) -> [f32; 4] {
    [k.fx, k.fy, k.cx, k.cy]
}

pub fn robust_intrinsics(samples: &[Intrinsics]) -> Result<RobustIntrinsics, String> {
    let finite: Vec<&Intrinsics> = samples.iter().filter(|k| k.is_valid()).collect();
    if finite.is_empty() {
        return Err(format!("none of {} per-pair estimates is valid", samples.len()));
    }
    let column = |ks: &[&Intrinsics], p: usize| ks.iter().map(|k| params(k)[p]).collect::<Vec<f32>>();
    let mut centre = [0.0f32; 4];
    let mut sigma = [0.0f32; 4];
    for p in 0..4 {
        let mut c = column(&finite, p);
        centre[p] = median(&mut c);
        // A floor keeps identical estimates (MAD 0) from rejecting a last-bit difference.
        sigma[p] = (MAD_TO_SIGMA * mad(&c, centre[p])).max(1e-6 * centre[p].abs() + 1e-9);
    }
    let inliers: Vec<&Intrinsics> = finite
        .iter()
        .copied()
        .filter(|k| (0..4).all(|p| (params(k)[p] - centre[p]).abs() <= REJECT_SIGMAS * sigma[p]))
        .collect();
    let mut value = [0.0f32; 4];
    let mut spread = [0.0f32; 4];
    for p in 0..4 {
        let mut c = column(&inliers, p);
        value[p] = median(&mut c);
        spread[p] = MAD_TO_SIGMA * mad(&c, value[p]);
    }
    Ok(RobustIntrinsics {
        k: Intrinsics { fx: value[0], fy: value[1], cx: value[2], cy: value[3] },
        spread,
        used: inliers.len(),
        total: samples.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (SplitMix64), so the test needs no rand crate.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
        }
        /// Approximately normal (sum of 4 uniforms, variance 1).
        fn normal(&mut self) -> f32 {
            (self.next() + self.next() + self.next() + self.next() - 2.0) * 3f32.sqrt()
        }
    }

    #[test]
    fn median_and_mad_by_hand() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(mad(&[1.0, 2.0, 3.0, 4.0, 100.0], 3.0), 1.0);
    }

    #[test]
    fn recovers_a_known_k_with_30_percent_outliers() {
        let truth = Intrinsics { fx: 1000.0, fy: 990.0, cx: 640.0, cy: 360.0 };
        let mut rng = Rng(7);
        let mut samples = vec![];
        for i in 0..200 {
            if i % 10 < 3 {
                // Outliers: anywhere from a tenth to three times the truth, independently per parameter.
                let mut s = || 0.1 + 2.9 * rng.next();
                samples.push(Intrinsics {
                    fx: truth.fx * s(),
                    fy: truth.fy * s(),
                    cx: truth.cx * s(),
                    cy: truth.cy * s(),
                });
            } else {
                samples.push(Intrinsics {
                    fx: truth.fx + 8.0 * rng.normal(),
                    fy: truth.fy + 8.0 * rng.normal(),
                    cx: truth.cx + 4.0 * rng.normal(),
                    cy: truth.cy + 4.0 * rng.normal(),
                });
            }
        }
        samples.push(Intrinsics { fx: f32::NAN, ..truth });
        let r = robust_intrinsics(&samples).unwrap();
        let (got, want) = (params(&r.k), params(&truth));
        for p in 0..4 {
            assert!((got[p] - want[p]).abs() < 0.005 * want[p], "parameter {p}: {} vs {}", got[p], want[p]);
        }
        // Nearly all 140 inliers kept, nearly all 60 outliers (and the NaN) rejected.
        assert!(r.used >= 130 && r.used <= 145, "used {}", r.used);
        assert_eq!(r.total, 201);
        // The spread estimates the inlier noise (8 and 4 pixels) within a factor 1.5.
        assert!(r.spread[0] > 8.0 / 1.5 && r.spread[0] < 8.0 * 1.5, "{:?}", r.spread);
        assert!(r.spread[2] > 4.0 / 1.5 && r.spread[2] < 4.0 * 1.5, "{:?}", r.spread);
        // The plain mean would be far off: the test is not trivially passed.
        let mean_fx = samples[..200].iter().map(|k| k.fx).sum::<f32>() / 200.0;
        assert!((mean_fx - truth.fx).abs() > 0.1 * truth.fx);
    }

    #[test]
    fn no_valid_estimate_is_an_error() {
        assert!(robust_intrinsics(&[Intrinsics { fx: f32::NAN, fy: 1.0, cx: 0.0, cy: 0.0 }]).is_err());
    }
}
