"""Reference fixtures for the Rust photometric check, computed with the torch reference in
`photometric` on the synthetic sequence of `synthetic`.

`python -m ppgeo_export.photometric_fixtures --out DIR [--seed N]` reads DIR/sequence.json (and
writes it first, with `synthetic.write_sequence`, when it is absent), then writes DIR/reference/:
every array a raw little-endian float32 file, and index.json naming each file's shape, what it is,
the scalar summaries and the tolerance. Inputs are read back from the .f32 files and the JSON
(K and T rounded to float32), as the Rust side reads them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from . import photometric as P
from . import synthetic

TOLERANCE_ABS = 1e-4
# SSIM maps of the smooth synthetic frames: sigma = E[x^2] - mu^2 cancels in float32 where the 3x3
# variance is far below C2, so two float32 implementations (or f32 vs f64) differ by up to ~9e-5
# per pixel in the reprojection loss (measured); the random SSIM case stays within ~4e-6.
SSIM_TOLERANCE_ABS = 2e-4
SAMPLER_SHAPE = (3, 40, 64)
SSIM_SHAPE = (3, 24, 40)
SAMPLER_MARGIN = 5.0
WRONG_K_SCALE = 1.2


def scaled_K(K: np.ndarray, focal: float, principal: float) -> np.ndarray:
    K = K.astype(np.float32)
    K[0, 0] *= focal
    K[1, 1] *= focal
    K[0, 2] *= principal
    K[1, 2] *= principal
    return K


def write_reference(directory: str, seed: int = 0) -> dict:
    if not os.path.exists(os.path.join(directory, "sequence.json")):
        synthetic.write_sequence(directory, seed)
    seq = synthetic.load_sequence(directory)
    out = os.path.join(directory, "reference")
    os.makedirs(out, exist_ok=True)
    h, w = seq["height"], seq["width"]
    tgt = seq["target"]
    images, depth, K, Ts = seq["images"], seq["depth_map"], seq["K_f32"], seq["T_f32"]
    sources = sorted(Ts)
    files = []

    def put(name: str, a, what: str, tolerance: float = TOLERANCE_ABS) -> None:
        a = np.asarray(a, np.float32)
        synthetic.write_f32(os.path.join(out, name), a)
        files.append({"name": name, "shape": list(a.shape), "dtype": "f32", "what": what,
                      "tolerance_abs": tolerance})

    # 1. Warp of source 0 into the target with the true depth, T["0"] and K.
    target, src0 = P.as_f32(images[tgt]), P.as_f32(images[0])
    warped, grid = P.warp(src0, P.as_f32(depth), P.as_f32(K), P.as_f32(Ts[0]))
    put("warped.f32", warped, "frame_0 warped into the target view (grid_sample of frame_0 at grid.f32), CHW")
    put("grid.f32", grid, "source-0 pixel coordinates (x, y) of each target pixel, HxWx2, before "
        "normalisation: Project3D's xy / (z + 1e-7); x in 0..W-1 units")
    put("reprojection_0.f32", P.compute_reprojection_loss(warped, target),
        "compute_reprojection_loss(warped, target), HxW", SSIM_TOLERANCE_ABS)
    put("identity_0.f32", P.compute_reprojection_loss(src0, target),
        "compute_reprojection_loss(frame_0, target), HxW, without the +1e-5", SSIM_TOLERANCE_ABS)

    # 2. Sampler: a random image and a random pixel grid reaching past the borders.
    rng = np.random.default_rng(seq["seed"] + 1000)
    c, sh, sw = SAMPLER_SHAPE
    img = rng.uniform(0, 1, SAMPLER_SHAPE).astype(np.float32)
    pix = np.stack([rng.uniform(-SAMPLER_MARGIN, sw - 1 + SAMPLER_MARGIN, (sh, sw)),
                    rng.uniform(-SAMPLER_MARGIN, sh - 1 + SAMPLER_MARGIN, (sh, sw))], -1).astype(np.float32)
    put("sampler_image.f32", img, "random image, CHW")
    put("sampler_grid.f32", pix, "random pixel coordinates (x, y), HxWx2, x in [-5, W-1+5], y in [-5, H-1+5]")
    put("sampler_out.f32", P.sample(P.as_f32(img), P.as_f32(pix)),
        "grid_sample(bilinear, border, align_corners=True) of sampler_image at sampler_grid "
        "normalised as Project3D does (v / (size-1) - 0.5) * 2, CHW")

    # 3. SSIM: a random image and a correlated one (so the map is not clamped).
    x = rng.uniform(0, 1, SSIM_SHAPE).astype(np.float32)
    y = np.clip(0.6 * x + 0.4 * rng.uniform(0, 1, SSIM_SHAPE), 0, 1).astype(np.float32)
    put("ssim_x.f32", x, "random image (pred), CHW")
    put("ssim_y.f32", y, "0.6 ssim_x + 0.4 noise (target), CHW")
    put("ssim_map.f32", P.SSIM()(P.as_f32(x), P.as_f32(y)), "SSIM(ssim_x, ssim_y) map, CHW")
    put("ssim_reprojection.f32", P.compute_reprojection_loss(P.as_f32(x), P.as_f32(y)),
        "compute_reprojection_loss(pred=ssim_x, target=ssim_y), HxW")

    # 4. The full auto-masked check over sources 0 and 2.
    cases = {
        "true": (K, [Ts[s] for s in sources]),
        "k_focal_x1.2": (scaled_K(K, WRONG_K_SCALE, 1.0), [Ts[s] for s in sources]),
        "k_all_x1.2": (scaled_K(K, WRONG_K_SCALE, WRONG_K_SCALE), [Ts[s] for s in sources]),
    }
    summary = {}
    for name, (Kc, Tc) in cases.items():
        r = P.photometric_check(images[tgt], [images[s] for s in sources], depth, Kc, Tc)
        m = r["maps"]
        gap = (m["identity"].min(0).values + P.IDENTITY_TIE_BREAK) - m["reprojection"].min(0).values
        summary[name] = {"K": Kc.tolist(), "T": {str(s): t.tolist() for s, t in zip(sources, Tc)},
                         **{k: r[k] for k in ("min_error_mean", "identity_mean", "automask_fraction")},
                         "near_ties": int((gap.abs() < SSIM_TOLERANCE_ABS).sum())}
        if name == "true":
            put("automask_min_true.f32", r["maps"]["min"], "case 'true': per-pixel min over "
                "[identity_0 + 1e-5, identity_2 + 1e-5, reprojection_0, reprojection_2], HxW",
                SSIM_TOLERANCE_ABS)

    index = {
        "sequence": "../sequence.json", "dtype": "f32", "byte_order": "little",
        "tolerance_abs": TOLERANCE_ABS, "tolerance_note": "per file in files[].tolerance_abs; "
        "scalars in automask.cases to tolerance_abs (automask_fraction: see near_ties)",
        "files": files,
        "automask": {
            "sources": sources,
            "cases": summary,
            "definitions": {
                "min_error_mean": "mean over pixels of the per-pixel min over [identity losses + 1e-5 "
                                  "(sources in order), reprojection losses (same order)]",
                "identity_mean": "mean over pixels of the per-pixel min over the identity losses "
                                 "(no +1e-5): the static-camera baseline",
                "automask_fraction": "fraction of pixels whose min is a reprojection loss (kept by the "
                                     "auto-mask; monodepth2's identity_selection)",
                "k_focal_x1.2": "fx, fy x1.2, cx, cy unchanged; used for both K^-1 and K",
                "k_all_x1.2": "fx, fy, cx, cy all x1.2",
                "near_ties": "pixels where the best identity loss + 1e-5 and the best reprojection "
                             f"loss differ by less than {SSIM_TOLERANCE_ABS:g}: the keep decision there "
                             "is float noise, so automask_fraction may differ by up to near_ties / (H W)",
            },
        },
        "conventions": P.__doc__.strip(),
        "inputs": "K and T from sequence.json rounded to float32; K^-1 inverted in float64 then "
                  "rounded; frames and depth from the .f32 files",
    }
    with open(os.path.join(out, "index.json"), "w") as f:
        json.dump(index, f, indent=1)
    return index


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ppgeo_export.photometric_fixtures",
                                description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder with sequence.json (written when absent)")
    p.add_argument("--seed", type=int, default=0, help="texture seed of a new sequence (default 0); the random cases use the sequence's seed")
    args = p.parse_args(argv)
    index = write_reference(args.out, args.seed)
    for name, c in index["automask"]["cases"].items():
        print(f"{name}: min {c['min_error_mean']:.6g} identity {c['identity_mean']:.6g} "
              f"kept {c['automask_fraction']:.6g}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
