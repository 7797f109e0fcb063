//! Shared by the runtime's integration tests: where the exported models are.
#![allow(dead_code)]

use std::path::PathBuf;

use ppgeo_runtime::ConvPath;

/// The models the tests run on: $PPGEO_TEST_MODELS (scripts/test.sh exports untrained ones there),
/// else <repo>/models. Missing models are a test failure with instructions, never a skip.
pub fn models_dir() -> PathBuf {
    let dir = std::env::var_os("PPGEO_TEST_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models"));
    assert!(
        dir.join("manifest.json").is_file(),
        "no exported models at {} - run `bash scripts/test.sh`, or export with \
         `python -m ppgeo_export --untrained --out {}`",
        dir.display(),
        dir.display()
    );
    dir
}

/// Whether this CPU lacks convolution path `path`; if so, says so on stderr. The test then checks
/// only what the path's absence means (asking for it gives tract's convolutions, or a fallback).
pub fn lacks(path: ConvPath) -> bool {
    if path.available() {
        return false;
    }
    eprintln!("SKIPPED: {} path: {}", path.name(), path.unavailable_reason());
    true
}

/// Whether two runs' outputs are bit-identical.
pub fn bitwise_equal(a: &[Vec<f32>], b: &[Vec<f32>]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()))
}

/// max |got - want| / max(1, |want|): the export step's parity metric.
pub fn max_rel_diff(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "tensor lengths");
    got.iter().zip(want).map(|(g, w)| (g - w).abs() / w.abs().max(1.0)).fold(0.0, f32::max)
}
