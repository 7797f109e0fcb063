//! The photometric check against its torch reference (export/ppgeo_export/photometric.py) on the
//! synthetic sequence with known K, depth and motion (export/ppgeo_export/synthetic.py).
//! scripts/test.sh generates both into target-models/synthetic (PPGEO_TEST_SYNTHETIC).
//! Tolerances are the ones the reference states per file (1e-4, 2e-4 for SSIM-based maps on smooth
//! regions, where float32's E[x^2] - mu^2 loses digits).

use std::path::PathBuf;

use nalgebra::Matrix4;
use ppgeo_runtime::geometry::Intrinsics;
use ppgeo_runtime::photometric::*;
use serde_json::Value;

fn dir() -> PathBuf {
    let d = std::env::var_os("PPGEO_TEST_SYNTHETIC")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target-models/synthetic"));
    assert!(
        d.join("reference/index.json").is_file(),
        "no synthetic sequence at {}: run bash scripts/test.sh (python -m ppgeo_export.photometric_fixtures)",
        d.display()
    );
    d
}

fn read_f32(path: PathBuf) -> Vec<f32> {
    let b = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

fn json(path: PathBuf) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn reference(name: &str) -> (Vec<f32>, f32) {
    let index = json(dir().join("reference/index.json"));
    let entry = index["files"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["name"] == name)
        .unwrap_or_else(|| panic!("{name} not in index"));
    (read_f32(dir().join("reference").join(name)), entry["tolerance_abs"].as_f64().unwrap() as f32)
}

fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let (i, d) = got.iter().zip(want).map(|(a, b)| (a - b).abs()).enumerate().fold((0, 0.0f32), |m, (i, d)| {
        if d > m.1 {
            (i, d)
        } else {
            m
        }
    });
    eprintln!("{what}: max |rust - torch| = {d:.2e} (tolerance {tol:.0e})");
    assert!(d <= tol, "{what}: max difference {d} at {i} (rust {}, torch {})", got[i], want[i]);
}

fn intrinsics(k: &Value) -> Intrinsics {
    let f = |r: usize, c: usize| k[r][c].as_f64().unwrap() as f32;
    Intrinsics { fx: f(0, 0), fy: f(1, 1), cx: f(0, 2), cy: f(1, 2) }
}

fn matrix(t: &Value) -> Matrix4<f32> {
    Matrix4::from_fn(|r, c| t[r][c].as_f64().unwrap() as f32)
}

struct Sequence {
    w: usize,
    h: usize,
    k: Intrinsics,
    frames: Vec<Vec<f32>>,
    depth: Vec<f32>,
    t: [Matrix4<f32>; 2], // target -> frame 0, target -> frame 2
}

fn sequence() -> Sequence {
    let d = dir();
    let s = json(d.join("sequence.json"));
    let frames = s["frames"].as_array().unwrap().iter().map(|f| read_f32(d.join(f["raw"].as_str().unwrap()))).collect();
    Sequence {
        w: s["width"].as_u64().unwrap() as usize,
        h: s["height"].as_u64().unwrap() as usize,
        k: intrinsics(&s["K"]),
        frames,
        depth: read_f32(d.join(s["depth"].as_str().unwrap())),
        t: [matrix(&s["T"]["0"]), matrix(&s["T"]["2"])],
    }
}

#[test]
fn bilinear_border_sampler_matches_grid_sample() {
    let (image, _) = reference("sampler_image.f32");
    let (grid, _) = reference("sampler_grid.f32");
    let (want, tol) = reference("sampler_out.f32");
    let grid: Vec<[f32; 2]> = grid.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    let mut out = vec![0.0; want.len()];
    sample_bilinear_border(&image, 64, 40, &grid, &mut out);
    assert_close("sampler", &out, &want, tol);
}

#[test]
fn ssim_and_reprojection_error_match_monodepth2() {
    let (x, _) = reference("ssim_x.f32");
    let (y, _) = reference("ssim_y.f32");
    let (want_ssim, tol) = reference("ssim_map.f32");
    let (want_err, tol_err) = reference("ssim_reprojection.f32");
    let mut ssim = vec![0.0; x.len()];
    ssim_map(&x, &y, 40, 24, &mut ssim);
    assert_close("ssim map", &ssim, &want_ssim, tol);
    let mut err = vec![0.0; 40 * 24];
    reprojection_error(&x, &y, 40, 24, &mut vec![0.0; x.len()], &mut err);
    assert_close("reprojection error", &err, &want_err, tol_err);
}

#[test]
fn warp_of_the_synthetic_sequence_matches_torch() {
    let s = sequence();
    let mut grid = vec![[0.0; 2]; s.w * s.h];
    project_grid(&s.depth, &s.k, &s.t[0], s.w, s.h, &mut grid);
    let (want_grid, tol) = reference("grid.f32");
    assert_close("grid (pixels)", &grid.concat(), &want_grid, tol);
    let mut warped = vec![0.0; 3 * s.w * s.h];
    sample_bilinear_border(&s.frames[0], s.w, s.h, &grid, &mut warped);
    let (want, tol) = reference("warped.f32");
    assert_close("warped frame 0", &warped, &want, tol);
    let mut scratch = vec![0.0; 3 * s.w * s.h];
    let mut err = vec![0.0; s.w * s.h];
    reprojection_error(&warped, &s.frames[1], s.w, s.h, &mut scratch, &mut err);
    let (want, tol) = reference("reprojection_0.f32");
    assert_close("reprojection error frame 0", &err, &want, tol);
    reprojection_error(&s.frames[0], &s.frames[1], s.w, s.h, &mut scratch, &mut err);
    let (want, tol) = reference("identity_0.f32");
    assert_close("identity error frame 0", &err, &want, tol);
}

#[test]
fn true_geometry_is_near_zero_and_a_wrong_k_is_clearly_worse() {
    let s = sequence();
    let index = json(dir().join("reference/index.json"));
    let cases = &index["automask"]["cases"];
    let mut check = PhotometricCheck::new(s.w, s.h);
    let mut run = |k: &Intrinsics| {
        check.run(
            &s.frames[1],
            &s.depth,
            k,
            &[
                Source { image: &s.frames[0], t_target_to_source: s.t[0] },
                Source { image: &s.frames[2], t_target_to_source: s.t[1] },
            ],
        )
    };
    let mut reports = vec![];
    for name in ["true", "k_focal_x1.2", "k_all_x1.2"] {
        let case = &cases[name];
        let r = run(&intrinsics(&case["K"]));
        eprintln!("{name}: {r:?}");
        let want = |key: &str| case[key].as_f64().unwrap() as f32;
        assert!(
            (r.min_error - want("min_error_mean")).abs() <= 1e-4,
            "{name}: min error {} vs torch {}",
            r.min_error,
            want("min_error_mean")
        );
        assert!(
            (r.identity - want("identity_mean")).abs() <= 1e-4,
            "{name}: identity {} vs torch {}",
            r.identity,
            want("identity_mean")
        );
        // The keep decision is float noise on `near_ties` pixels (the reference counts them).
        let ties = case["near_ties"].as_f64().unwrap() as f32 / (s.w * s.h) as f32;
        assert!(
            (r.automask_fraction - want("automask_fraction")).abs() <= ties + 1e-6,
            "{name}: automask {} vs torch {}",
            r.automask_fraction,
            want("automask_fraction")
        );
        reports.push(r);
    }
    let (truth, focal, all) = (reports[0], reports[1], reports[2]);
    assert!(truth.min_error < 0.01 * truth.identity, "true geometry: {truth:?}");
    assert!(
        focal.min_error > 10.0 * truth.min_error && all.min_error > 10.0 * truth.min_error,
        "K off by 20 %: {focal:?} {all:?}"
    );
    // The in-house PhotometricCheck also agrees with the reference's per-pixel minimum map.
    let (want, tol) = reference("automask_min_true.f32");
    let mut check = PhotometricCheck::new(s.w, s.h);
    check.run(
        &s.frames[1],
        &s.depth,
        &s.k,
        &[
            Source { image: &s.frames[0], t_target_to_source: s.t[0] },
            Source { image: &s.frames[2], t_target_to_source: s.t[1] },
        ],
    );
    let min_map: Vec<f32> =
        check.min_identity.iter().zip(&check.min_reprojection).map(|(i, r)| r.min(i + IDENTITY_TIE_BREAK)).collect();
    assert_close("auto-masked minimum map", &min_map, &want, tol);
}
