//! Summaries of latency samples (median, p99, max, nearest rank), as `ppgeo listen --summary` and
//! the bench report them.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stats {
    pub n: usize,
    pub median: f64,
    pub p99: f64,
    pub max: f64,
}

/// The finite samples of `v` summarised; None without any.
pub fn stats(v: &[f64]) -> Option<Stats> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize];
    (!s.is_empty()).then(|| Stats { n: s.len(), median: s[s.len() / 2], p99: at(0.99), max: s[s.len() - 1] })
}

#[cfg(test)]
mod tests {
    #[test]
    fn nearest_rank_over_finite_samples() {
        let v: Vec<f64> = (1..=100).map(f64::from).chain([f64::NAN]).collect();
        let s = super::stats(&v).unwrap();
        assert_eq!((s.n, s.median, s.p99, s.max), (100, 51.0, 99.0, 100.0));
        assert_eq!(super::stats(&[f64::NAN]), None);
    }
}
