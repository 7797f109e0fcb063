#!/usr/bin/env bash
# PPGeo from the simulator's camera to a policy ppgeo-rt deploys (docs/training.md):
#   expert episodes -> stage 1 -> stage 2 -> behaviour cloning (PPGeo-pretrained encoder, and a
#   randomly initialised one at the same budget) -> export (fp32, int8) -> int8 accuracy on the trained
#   weights -> closed loop on held-out maps
#
#   bash scripts/train.sh [cpu|gpu|smoke] [OUT]      (default: cpu into runs/train-<recipe>)
#
# cpu: sized for a 2-core machine (training about two hours, the closed loop about one more), gpu:
# the full recipe (torchrun over every GPU), smoke: every step at toy size (under ten minutes). Run it again after an interruption:
# finished steps are skipped and a training stage resumes from its state.pt. Progress on stderr.
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"

# One function, so that bash has read the whole script before it runs a step: editing this file
# while a run goes on does not change that run.
main() {
cd "$REPO"
recipe="${1:-cpu}"
out="${2:-runs/train-$recipe}"
train=("$PY" -m ppgeo_train)
case "$recipe" in
    smoke)
        episodes=2; ep_steps=60; heldout=1; size=(--size 64x128); interval=1
        s1=(--max-steps 6 --batch-size 2); s2=(--max-steps 6 --batch-size 2); bc=(--max-steps 6 --batch-size 4)
        eval_episodes=1; eval_steps=20; eval_rate=5; calib_count=4 ;;
    cpu)
        episodes=12; ep_steps=300; heldout=10; size=(); interval=3
        s1=(--size 128x256 --epochs 1 --batch-size 4 --lr-cycle-steps 400)
        s2=(--epochs 1 --batch-size 4 --max-steps 600 --lr-cycle-steps 300)
        bc=(--epochs 2 --batch-size 8 --lr-cycle-steps 400)
        # lockstep waits for a tick that ran on time; the renderer is idle meanwhile, so the daemon
        # has both cores: at 5 Hz an fp32 or int8 tick fits on a 2-core Xeon or EPYC
        eval_episodes=10; eval_steps=300; eval_rate=5; calib_count=48 ;;
    gpu)
        episodes=200; ep_steps=600; heldout=10; size=(); interval=3
        s1=(--epochs 20 --batch-size 32 --workers 4); s2=(--epochs 20 --batch-size 32 --workers 4)
        bc=(--epochs 20 --batch-size 64 --workers 4)
        eval_episodes=10; eval_steps=600; eval_rate=10; calib_count=64
        train=(torchrun --standalone --nproc_per_node "$(nvidia-smi -L | wc -l)" -m ppgeo_train) ;;
    *)
        echo "usage: bash scripts/train.sh [cpu|gpu|smoke] [OUT]" >&2; exit 2 ;;
esac
setup_python
setup_sim || { log "the simulator's environment is needed for the data and the closed loop"; exit 1; }
build_rust
mkdir -p "$out"
data="$out/data"

log "[1/8] expert episodes: $episodes maps from seed 0 (training), $heldout from seed 1000 (held out)"
"$SIM_PY" -m ppgeo_sim collect --episodes "$episodes" --max-steps "$ep_steps" --out "$data"
"$SIM_PY" -m ppgeo_sim collect --episodes "$heldout" --seed-start 1000 --max-steps "$ep_steps" --out "$out/data-heldout"

log "[2/8] stage 1: DepthNet + PoseNet with the intrinsics heads"
"${train[@]}" stage1 --data "$data" --out "$out/stage1" --interval "$interval" "${s1[@]}" "${size[@]}"
for which in untrained trained; do
    [[ -f "$out/geometry-$which.json" ]] && continue
    ck=(); [[ $which == trained ]] && ck=(--stage1 "$out/stage1/stage1.ckpt")
    "$PY" -m ppgeo_train eval-geometry --data "$out/data-heldout" --interval "$interval" "${ck[@]}" "${size[@]}" \
        --out "$out/geometry-$which.json" >/dev/null
done

log "[3/8] stage 2: the visual encoder's ego-motion through the frozen stage 1"
"${train[@]}" stage2 --data "$data" --stage1 "$out/stage1/stage1.ckpt" --out "$out/stage2" \
    --interval "$interval" "${s2[@]}" "${size[@]}"

log "[4/8] behaviour cloning: CILRS + planner on the PPGeo encoder, and on a random one"
"${train[@]}" bc --data "$data" --encoder "$out/stage2/stage2.ckpt" --out "$out/bc-ppgeo" "${bc[@]}" "${size[@]}"
"${train[@]}" bc --data "$data" --random-encoder --out "$out/bc-random" "${bc[@]}" "${size[@]}"
for init in ppgeo random; do  # open loop on the held-out maps, against the best constant
    [[ -f "$out/policy-$init.json" ]] && continue
    "$PY" -m ppgeo_train eval-policy --data "$out/data-heldout" --cilrs "$out/bc-$init/cilrs.ckpt" \
        --planner "$out/bc-$init/planner.ckpt" --out "$out/policy-$init.json"
done

log "[5/8] export (fp32 and int8: calibrated on the training episodes, checked on a held-out map)"
# int8's scales are measured on frames spread over every training episode (one folder of links,
# named by episode), and checked on the first held-out map: the check then sees a map the
# calibration did not. The bench judges again on the second held-out map (step 7).
calib="$out/calibration-frames"
if [[ ! -d $calib ]]; then
    mkdir -p "$calib.tmp"
    for ep in "$data"/episode_*/native; do
        e="$(basename "$(dirname "$ep")")"
        for f in "$ep"/*; do ln -s "$(realpath "$f")" "$calib.tmp/${e}_$(basename "$f")"; done
    done
    mv "$calib.tmp" "$calib"
fi
check="$(ls -d "$out"/data-heldout/episode_*/native | head -1)"
for init in ppgeo random untrained; do
    if [[ -f "$out/models-$init/manifest.json" ]]; then continue; fi
    weights=(--untrained --seed 0)
    [[ $init != untrained ]] && weights=(-c "$out/stage2/stage2.ckpt" -c "$out/bc-$init/cilrs.ckpt" -c "$out/bc-$init/planner.ckpt")
    "$PY" -m ppgeo_export --out "$out/models-$init" "${weights[@]}" --calibration-frames "$calib" \
        --calibration-count "$calib_count" --check-frames "$check"
done

log "[6/8] intrinsics from the trained PoseNet: ppgeo calib estimate on held-out frames"
"$PPGEO" --models "$out/models-ppgeo" calib estimate --frames "$(dirname "$check")/ppgeo" \
    --out "$out/calib-estimate.toml"

log "[7/8] each reduced-precision path against fp32 on the trained weights (ppgeo-bench accuracy)"
# The frames: the held-out episode the int8 calibration did not see (the bench skips the calibration's).
frames="$(ls -d "$out"/data-heldout/episode_*/native | tail -1)"
for init in ppgeo random; do
    [[ -f "$out/bench-$init/report.json" ]] && continue
    "$PPGEO_BENCH" --networks-only --short --models "$out/models-$init" --accuracy-frames "$frames" \
        --out "$out/bench-$init" >/dev/null
done

log "[8/8] closed loop on $eval_episodes held-out maps (seeds from 1000): torch, then ppgeo-rt fp32 and int8"
# Lockstep: the results do not depend on the machine's speed, and ppgeo-rt's outputs do not depend on
# its thread count, so the daemon takes both cores while the simulator waits for its control.
# Most telling first: the torch references of the two trained policies (did pre-training beat
# random initialisation?), then ppgeo-rt fp32 and int8 on them, then the untrained policy, which
# mostly stands still until the timeout and so costs the most.
# int8 is named: "auto" takes it only where the export found it within the accuracy bound, and
# falls back to fp32 otherwise; the closed loop shows what int8 does to the driving either way.
for cell in ppgeo:torch random:torch ppgeo:fp32 random:fp32 ppgeo:int8 random:int8 \
            untrained:torch untrained:fp32 untrained:int8; do
    init="${cell%:*}" path="${cell#*:}"
    [[ -f "$out/eval-$init-$path/summary.json" ]] && continue
    ck=()
    [[ $init != untrained ]] && ck=(--checkpoint "$out/stage2/stage2.ckpt" --checkpoint "$out/bc-$init/cilrs.ckpt"
                                    --checkpoint "$out/bc-$init/planner.ckpt")
    driver=(--driver daemon --conv "$path" --rate-hz "$eval_rate" --threads 2)
    [[ $path == torch ]] && driver=(--driver torch)
    "$SIM_PY" -m ppgeo_sim eval "${driver[@]}" --models "$out/models-$init" "${ck[@]}" \
        --episodes "$eval_episodes" --seed-start 1000 --max-steps "$eval_steps" --out "$out/eval-$init-$path" >/dev/null
done
"$PY" - "$out" <<'EOF'
import json, os, sys
out = sys.argv[1]
for which in ("untrained", "trained"):
    g = json.load(open(os.path.join(out, f"geometry-{which}.json")))
    print(f"stage 1 {which}: fx {g['fx']:.1f} fy {g['fy']:.1f} cx {g['cx']:.1f} cy {g['cy']:.1f} (true "
          f"{g['true']['fx']:.1f} {g['true']['fy']:.1f} {g['true']['cx']:.1f} {g['true']['cy']:.1f}); rotation "
          f"{g['rotation_error_deg']:.3f} deg, translation direction {g['translation_direction_error_deg']:.2f} deg")
EOF
evals=()
for init in ppgeo random untrained; do
    for path in torch fp32 int8; do evals+=(--eval "$init=$out/eval-$init-$path"); done
done
"$SIM_PY" -m ppgeo_sim compare "${evals[@]}" --title "closed loop, $eval_episodes held-out maps, $recipe recipe" \
    --out "$out"
log "done: $out (closed_loop.md, closed_loop.png)"
}

main "$@"
