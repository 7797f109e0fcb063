//! Part 1 of `ppgeo-bench`: per-network latency of tract at 1 and 2 threads, on the convolution path
//! the config resolves to on this CPU (`models.conv`, as the daemon loads it) and on every other
//! path the CPU has (tract's own, the reference, last), and of onnxruntime on the same ONNX files and golden inputs
//! measured in the same run (scripts/ort_bench.py), as ratios: against onnxruntime fp32, and against
//! onnxruntime int8 (the export's u8s8 QDQ copies, onnxruntime's fast int8 layout) where the network
//! has one, each at the faster of onnxruntime's two thread-pool settings (spinning on, its
//! default, and off). Also the accuracy of each reduced-precision path against fp32
//! (runtime/src/inference/accuracy.rs).

use std::path::Path;
use std::time::Instant;

use ppgeo_runtime::accuracy::{compare, evaluation_frames, Accuracy, Bound};
use ppgeo_runtime::golden::Index;
use ppgeo_runtime::model::InputTensor;
use ppgeo_runtime::{Command as NavCommand, Compute, ConvPath, Manifest, Network, Policy, Threads};
use serde_json::{json, Value};
use tract_onnx::prelude::{TValue, TVec};

use crate::report::{ms, Table};
use crate::stats;

const NETWORKS: [&str; 6] = ["encoder.onnx", "cilrs.onnx", "planner.onnx", "motion.onnx", "depth.onnx", "pose.onnx"];

/// onnxruntime's (median, p99) ms with its pool threads spinning between runs (its default) and not.
#[derive(Clone, Copy, Debug)]
pub struct Peer {
    pub spin: (f64, f64),
    pub nospin: (f64, f64),
}

impl Peer {
    /// The faster median of the two: the setting a user tuning onnxruntime would keep.
    pub fn best(&self) -> f64 {
        self.spin.0.min(self.nospin.0)
    }
}

/// One network at one thread count and convolution path: (median, p99) ms of tract and of onnxruntime.
pub struct Row {
    pub network: String,
    pub threads: usize,
    pub conv: String,
    /// tract-linalg's matrix kernel of the path here ("-" for tract's own lowering).
    pub kernel: String,
    pub tract: (f64, f64),
    pub ort: Peer,
    /// onnxruntime on the network's u8s8 QDQ copy, if the export calibrated one.
    pub ort_u8s8: Option<Peer>,
}

impl Row {
    pub fn ratio(&self) -> f64 {
        self.tract.0 / self.ort.best()
    }

    pub fn ratio_u8s8(&self) -> Option<f64> {
        self.ort_u8s8.map(|o| self.tract.0 / o.best())
    }
}

/// Golden inputs for `file`, by input name.
/// A network input: its name, shape and values.
type NamedInput = (String, Vec<usize>, Vec<f32>);

fn inputs(index: &Index, file: &str) -> Result<Vec<NamedInput>, String> {
    let fx = &index.fixtures[0];
    let e = |x: ppgeo_runtime::Error| x.to_string();
    let enc = &fx.outputs["encoder"];
    Ok(match file {
        "encoder.onnx" | "depth.onnx" => {
            vec![("image".into(), fx.input.shape.clone(), index.read_f32(&fx.input).map_err(e)?)]
        }
        "motion.onnx" => vec![(
            "feature_map".into(),
            enc["feature_map"].shape.clone(),
            index.read_f32(&enc["feature_map"]).map_err(e)?,
        )],
        "planner.onnx" => vec![("feature".into(), vec![1, 512], index.read_f32(&enc["feature"]).map_err(e)?)],
        "cilrs.onnx" => vec![
            ("feature".into(), vec![1, 512], index.read_f32(&enc["feature"]).map_err(e)?),
            ("speed".into(), vec![1, 1], vec![5.0]),
            ("command".into(), vec![1, 4], vec![0.0, 0.0, 0.0, 1.0]),
        ],
        "pose.onnx" => {
            let mut d = index.read_f32(&fx.input).map_err(e)?;
            d.extend(index.read_f32(&index.fixtures[1].input).map_err(e)?);
            vec![("image_pair".into(), vec![1, 6, 160, 320], d)]
        }
        _ => unreachable!(),
    })
}

/// (median, p99) ms of `f` over `runs` timed calls after 3 warm-up calls.
fn timed(runs: usize, mut f: impl FnMut() -> Result<(), String>) -> Result<(f64, f64), String> {
    for _ in 0..3 {
        f()?;
    }
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let s = stats(&ms).ok_or("--runs must be at least 1")?;
    Ok((s.median, s.p99))
}

fn time_tract(m: &Manifest, index: &Index, file: &str, compute: Compute, runs: usize) -> Result<(f64, f64), String> {
    let mut net = Network::load(m, file, compute).map_err(|e| e.to_string())?;
    let ins = inputs(index, file)?;
    let mut tensors: Vec<Option<TValue>> = vec![None; ins.len()];
    for (name, shape, data) in &ins {
        let mut t = InputTensor::zeros(shape);
        t.as_mut_slice().copy_from_slice(data);
        tensors[net.input_index(name).map_err(|e| e.to_string())?] = Some(t.value());
    }
    timed(runs, || {
        let args = tensors.iter().map(|t| t.clone().expect("every input set")).collect::<TVec<_>>();
        net.run(args).map(|_| ()).map_err(|e| e.to_string())
    })
}

fn time_policy(m: &Manifest, index: &Index, compute: Compute, runs: usize) -> Result<(f64, f64), String> {
    let mut p = Policy::load(m, compute).map_err(|e| e.to_string())?;
    p.image_mut().copy_from_slice(&index.read_f32(&index.fixtures[0].input).map_err(|e| e.to_string())?);
    timed(runs, || p.run(5.0, NavCommand::LaneFollow).map(|_| ()).map_err(|e| e.to_string()))
}

fn ort(python: &Path, script: &Path, models: &Path, runs: usize) -> Result<Value, String> {
    let out = std::process::Command::new(python)
        .arg(script)
        .arg("--models")
        .arg(models)
        .arg("--runs")
        .arg(runs.to_string())
        .output()
        .map_err(|e| format!("cannot run {} (needed for the onnxruntime figures): {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!("onnxruntime bench failed: {}", String::from_utf8_lossy(&out.stderr)));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("onnxruntime bench output: {e}"))
}

/// Measure onnxruntime (a Python child), then tract, one network at a time: on `configured` (the
/// path the config resolves to) first.
pub fn measure(
    configured: ConvPath,
    m: &Manifest,
    models: &Path,
    runs: usize,
    python: &Path,
    ort_script: &Path,
) -> Result<Vec<Row>, String> {
    let index = Index::load(models).map_err(|e| e.to_string())?;
    let ort = ort(python, ort_script, models, runs)?;
    let ort_of = |key: &str, threads: usize| -> Option<Peer> {
        let at = |mode: &str| {
            let o = &ort[mode][key][threads.to_string()];
            Some((o["median_ms"].as_f64()?, o["p99_ms"].as_f64()?))
        };
        Some(Peer { spin: at("spin")?, nospin: at("nospin")? })
    };
    let ort_fp32 = |key: &str, threads: usize| {
        ort_of(key, threads).ok_or_else(|| format!("onnxruntime bench output has no {key} at {threads} threads"))
    };
    let u8s8_key =
        |key: &str| key.strip_suffix(".onnx").map_or(format!("{key}.u8s8"), |stem| format!("{stem}.u8s8.onnx"));
    // The path the daemon runs first, then every other one this CPU has (tract's own last).
    let mut paths = vec![configured];
    paths.extend(
        [ConvPath::Int8, ConvPath::Bf16, ConvPath::Fp32, ConvPath::Tract]
            .into_iter()
            .filter(|p| *p != configured && p.available()),
    );
    let mut rows = vec![];
    for conv in paths {
        let name = conv.name().to_string();
        for threads in [1, 2] {
            let compute = Compute { threads: Threads(threads), conv };
            let row = |network: &str, key: &str, tract| -> Result<Row, String> {
                Ok(Row {
                    network: network.into(),
                    threads,
                    conv: name.clone(),
                    kernel: conv.kernel().unwrap_or("-").into(),
                    tract,
                    ort: ort_fp32(key, threads)?,
                    ort_u8s8: ort_of(&u8s8_key(key), threads),
                })
            };
            for file in NETWORKS {
                log::info!("tract {file}, {threads} thread(s), conv {name}");
                rows.push(row(file, file, time_tract(m, &index, file, compute, runs)?)?);
            }
            rows.push(row("policy tick", "policy", time_policy(m, &index, compute, runs)?)?);
        }
    }
    Ok(rows)
}

pub fn table(rows: &[Row], runs: usize) -> Table {
    let peer = |p: Option<Peer>| p.map_or(["-".into(), "-".into()], |p| [ms(p.spin.0), ms(p.nospin.0)]);
    Table {
        title: format!("Per network ({runs} timed runs each, ms)"),
        header: [
            "network",
            "threads",
            "conv",
            "tract median",
            "tract p99",
            "ort fp32 spin",
            "ort fp32 no spin",
            "tract/ort fp32",
            "ort u8s8 spin",
            "ort u8s8 no spin",
            "tract/ort u8s8",
        ]
        .map(String::from)
        .to_vec(),
        rows: rows
            .iter()
            .map(|r| {
                let [f_spin, f_nospin] = peer(Some(r.ort));
                let [q_spin, q_nospin] = peer(r.ort_u8s8);
                vec![
                    r.network.clone(),
                    r.threads.to_string(),
                    r.conv.clone(),
                    ms(r.tract.0),
                    ms(r.tract.1),
                    f_spin,
                    f_nospin,
                    format!("{:.2}", r.ratio()),
                    q_spin,
                    q_nospin,
                    r.ratio_u8s8().map_or("-".into(), |x| format!("{x:.2}")),
                ]
            })
            .collect(),
        note: format!(
            "policy tick = encoder + cilrs + planner + motion (one encoder pass); conv = the convolution path \
             (models.conv as resolved on this CPU first, then the others), on {}; medians; ort = onnxruntime \
             with its thread pool spinning (its default) and not; tract/ort = our median over the faster of the \
             two; ort u8s8 = onnxruntime on the export's QDQ copy with uint8 activations and int8 per-channel \
             weights (policy tick: u8s8 encoder)",
            kernels(rows)
        ),
    }
}

/// "int8 = avx512amx_mmm_i32_16x16, ..." for the paths of `rows`.
fn kernels(rows: &[Row]) -> String {
    let mut seen: Vec<String> = vec![];
    for r in rows {
        let k = format!("{} = {}", r.conv, r.kernel);
        if !seen.contains(&k) {
            seen.push(k);
        }
    }
    seen.join(", ")
}

pub fn json(rows: &[Row], runs: usize) -> Value {
    let peer = |p: &Peer| {
        json!({"spin_median_ms": p.spin.0, "spin_p99_ms": p.spin.1, "nospin_median_ms": p.nospin.0,
               "nospin_p99_ms": p.nospin.1})
    };
    json!({"runs": runs, "rows": rows.iter().map(|r| json!({"network": r.network, "threads": r.threads,
        "conv": r.conv, "kernel": r.kernel, "tract_median_ms": r.tract.0, "tract_p99_ms": r.tract.1,
        "ort_fp32": peer(&r.ort), "ratio_tract_over_ort_fp32": r.ratio(),
        "ort_u8s8": r.ort_u8s8.as_ref().map(peer), "ratio_tract_over_ort_u8s8": r.ratio_u8s8()}))
        .collect::<Vec<_>>()})
}

/// The accuracy of every reduced-precision path this CPU has against fp32, on the golden frames
/// and the images in `frames` (minus the int8 calibration's).
pub fn accuracy(m: &Manifest, frames: Option<&Path>) -> Result<Vec<(String, Accuracy)>, String> {
    let inputs: Vec<Vec<f32>> =
        evaluation_frames(m, frames).map_err(|e| e.to_string())?.into_iter().map(|(_, x)| x).collect();
    let paths: Vec<ConvPath> =
        [ConvPath::Int8, ConvPath::Bf16, ConvPath::Fp32].into_iter().filter(|p| p.available()).collect();
    log::info!("accuracy of conv {:?} against fp32 on {} frames", paths, inputs.len());
    let candidates: Vec<Compute> = paths.iter().map(|&conv| Compute { threads: Threads(1), conv }).collect();
    let acc = compare(m, &candidates, &inputs).map_err(|e| e.to_string())?;
    Ok(paths.into_iter().map(|p| p.name().to_string()).zip(acc).collect())
}

pub fn accuracy_table(rows: &[(String, Accuracy)], b: &Bound) -> Table {
    Table {
        title: "Accuracy against fp32 (tract's own convolutions)".into(),
        header: [
            "conv",
            "frames",
            "control max abs diff",
            "waypoints max abs diff m",
            "depth median rel",
            "PoseNet motion max abs diff",
            "within bound",
        ]
        .map(String::from)
        .to_vec(),
        rows: rows
            .iter()
            .map(|(name, a)| {
                vec![
                    name.clone(),
                    a.frames.to_string(),
                    format!("{:.2e}", a.control),
                    format!("{:.2e}", a.waypoints_m),
                    format!("{:.2e}", a.depth_median_rel),
                    format!("{:.2e}", a.motion),
                    if a.within(b) { "yes" } else { "NO" }.into(),
                ]
            })
            .collect(),
        note: format!(
            "bound: control {}, waypoints {} m, depth {} median relative; frames = the --accuracy-frames \
                       images the int8 calibration did not see (without them, the golden frames)",
            b.control, b.waypoints_m, b.depth_median_rel
        ),
    }
}

pub fn accuracy_json(rows: &[(String, Accuracy)], b: &Bound) -> Value {
    json!({"bound": b, "paths": rows.iter().map(|(name, a)| json!({"conv": name, "accuracy": a, "within_bound": a.within(b)}))
        .collect::<Vec<_>>()})
}
