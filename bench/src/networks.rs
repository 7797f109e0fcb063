//! Part 1 of `ppgeo-bench`: per-network latency of tract at 1 and 2 threads, on the convolution path
//! the config resolves to on this CPU (`models.conv`, as the daemon loads it) and on every other
//! path the CPU has (tract's own, the reference, last), and of onnxruntime on the same ONNX files
//! and golden inputs (scripts/ort_bench.py, in batches alternating with tract's on the configured
//! path), as ratios: against onnxruntime fp32, and against onnxruntime int8 (the export's u8s8 QDQ
//! copies, onnxruntime's fast int8 layout) where the network has one, each at the faster of
//! onnxruntime's two thread-pool settings (spinning on, its default, and off). Also the accuracy
//! of each reduced-precision path against fp32 (runtime/src/inference/accuracy.rs).

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Stdio};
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

/// Batches each side's runs are split into, alternating between onnxruntime and tract: on a
/// shared VM whose speed moves by up to 2x from one minute to the next, both sides then see the
/// same moments, and their ratio holds where separate passes could differ by a third.
const BATCHES: usize = 5;

/// One network (or the policy tick) loaded on tract, with its inputs: one call, one run. Warmed
/// up with 3 runs.
type TractRun = Box<dyn FnMut() -> Result<(), String>>;

fn tract_run(m: &Manifest, index: &Index, file: &str, compute: Compute) -> Result<TractRun, String> {
    let mut run: TractRun = if file == "policy" {
        let mut p = Policy::load(m, compute).map_err(|e| e.to_string())?;
        p.image_mut().copy_from_slice(&index.read_f32(&index.fixtures[0].input).map_err(|e| e.to_string())?);
        Box::new(move || p.run(5.0, NavCommand::LaneFollow).map(|_| ()).map_err(|e| e.to_string()))
    } else {
        let mut net = Network::load(m, file, compute).map_err(|e| e.to_string())?;
        let ins = inputs(index, file)?;
        let mut tensors: Vec<Option<TValue>> = vec![None; ins.len()];
        for (name, shape, data) in &ins {
            let mut t = InputTensor::zeros(shape);
            t.as_mut_slice().copy_from_slice(data);
            tensors[net.input_index(name).map_err(|e| e.to_string())?] = Some(t.value());
        }
        Box::new(move || {
            let args = tensors.iter().map(|t| t.clone().expect("every input set")).collect::<TVec<_>>();
            net.run(args).map(|_| ()).map_err(|e| e.to_string())
        })
    };
    for _ in 0..3 {
        run()?;
    }
    Ok(run)
}

/// ms of `runs` timed calls of `run`.
fn timed(runs: usize, run: &mut TractRun) -> Result<Vec<f64>, String> {
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            run()?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })
        .collect()
}

/// (median, p99) of `ms`.
fn summary(ms: &[f64]) -> Result<(f64, f64), String> {
    let s = stats(ms).ok_or("--runs must be at least 1")?;
    Ok((s.median, s.p99))
}

/// onnxruntime in a Python child (scripts/ort_bench.py) that times what it is asked, one batch at
/// a time.
struct Ort {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Ort {
    fn spawn(python: &Path, script: &Path, models: &Path) -> Result<Self, String> {
        let mut child = std::process::Command::new(python)
            .arg(script)
            .arg("--models")
            .arg(models)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot run {} (needed for the onnxruntime figures): {e}", python.display()))?;
        let (stdin, stdout) = (child.stdin.take().expect("piped"), child.stdout.take().expect("piped"));
        Ok(Ort { child, stdin, stdout: BufReader::new(stdout) })
    }

    /// ms of `runs` runs of `key` (a model file, or "policy" / "policy.u8s8").
    fn time(&mut self, key: &str, threads: usize, spin: bool, runs: usize) -> Result<Vec<f64>, String> {
        let failed = |e: String| format!("onnxruntime bench: {e}");
        writeln!(self.stdin, "time {key} {threads} {} {runs}", u8::from(spin)).map_err(|e| failed(e.to_string()))?;
        let mut line = String::new();
        if self.stdout.read_line(&mut line).map_err(|e| failed(e.to_string()))? == 0 {
            return Err(failed("its process ended (its error is above)".into()));
        }
        let reply: Value = serde_json::from_str(&line).map_err(|e| failed(format!("{e} in {line:?}")))?;
        if let Some(e) = reply["error"].as_str() {
            return Err(failed(e.into()));
        }
        reply["ms"]
            .as_array()
            .and_then(|v| v.iter().map(Value::as_f64).collect())
            .ok_or_else(|| failed(format!("no timings in {line:?}")))
    }
}

impl Drop for Ort {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.child.wait();
    }
}

/// Measure tract and onnxruntime one network at a time: on `configured` (the path the config
/// resolves to) first, in batches alternating with onnxruntime's fp32 and u8s8 copies (each at
/// both spin settings), then tract alone on every other path the CPU has, against those
/// onnxruntime figures.
pub fn measure(
    configured: ConvPath,
    m: &Manifest,
    models: &Path,
    runs: usize,
    python: &Path,
    ort_script: &Path,
) -> Result<Vec<Row>, String> {
    let index = Index::load(models).map_err(|e| e.to_string())?;
    let mut ort = Ort::spawn(python, ort_script, models)?;
    // `runs` in all on each side, batch b taking its share (fewer batches than 5 for fewer runs).
    let batches = BATCHES.min(runs.max(1));
    let batch = |b: usize| runs * (b + 1) / batches - runs * b / batches;
    // (network, key of its file or of the policy tick), in table order.
    let networks: Vec<(&str, &str)> = NETWORKS.iter().map(|f| (*f, *f)).chain([("policy tick", "policy")]).collect();
    let u8s8_key =
        |key: &str| key.strip_suffix(".onnx").map_or(format!("{key}.u8s8"), |stem| format!("{stem}.u8s8.onnx"));
    let has_u8s8 = |key: &str| {
        let file = if key == "policy" { "encoder.u8s8.onnx".to_string() } else { u8s8_key(key) };
        models.join(file).is_file()
    };
    // The path the daemon runs first, then every other one this CPU has (tract's own last).
    let mut paths = vec![configured];
    paths.extend(
        [ConvPath::Int8, ConvPath::Bf16, ConvPath::Fp32, ConvPath::Tract]
            .into_iter()
            .filter(|p| *p != configured && p.available()),
    );
    let mut peers: HashMap<(&str, usize), (Peer, Option<Peer>)> = HashMap::new();
    let mut rows = vec![];
    for conv in paths {
        let name = conv.name().to_string();
        for threads in [1, 2] {
            let compute = Compute { threads: Threads(threads), conv };
            for &(network, key) in &networks {
                log::info!("tract {network}, {threads} thread(s), conv {name}");
                let mut run = tract_run(m, &index, key, compute)?;
                let mut tract = vec![];
                if conv == configured {
                    let keys: Vec<String> =
                        [key.to_string()].into_iter().chain(has_u8s8(key).then(|| u8s8_key(key))).collect();
                    let mut theirs: HashMap<(usize, bool), Vec<f64>> = HashMap::new();
                    for b in 0..batches {
                        tract.extend(timed(batch(b), &mut run)?);
                        for (i, k) in keys.iter().enumerate() {
                            for spin in [true, false] {
                                theirs.entry((i, spin)).or_default().extend(ort.time(k, threads, spin, batch(b))?);
                            }
                        }
                    }
                    let peer = |i: usize| -> Result<Option<Peer>, String> {
                        match (theirs.get(&(i, true)), theirs.get(&(i, false))) {
                            (Some(spin), Some(nospin)) => {
                                Ok(Some(Peer { spin: summary(spin)?, nospin: summary(nospin)? }))
                            }
                            _ => Ok(None),
                        }
                    };
                    peers.insert((key, threads), (peer(0)?.expect("fp32 measured"), peer(1)?));
                } else {
                    tract = timed(runs, &mut run)?;
                }
                let (ort, ort_u8s8) = peers[&(key, threads)];
                rows.push(Row {
                    network: network.into(),
                    threads,
                    conv: name.clone(),
                    kernel: conv.kernel().unwrap_or("-").into(),
                    tract: summary(&tract)?,
                    ort,
                    ort_u8s8,
                });
            }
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
             weights (policy tick: the u8s8 encoder and motion head)",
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
            "motion head max abs diff",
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
                    format!("{:.2e}", a.motion_head),
                    if a.within(b) { "yes" } else { "NO" }.into(),
                ]
            })
            .collect(),
        note: format!(
            "bound: control {}, waypoints {} m, depth {} median relative (the motions are reported, not \
                       bounded); frames = the --accuracy-frames images the int8 calibration did not see (without \
                       them, the golden frames)",
            b.control, b.waypoints_m, b.depth_median_rel
        ),
    }
}

pub fn accuracy_json(rows: &[(String, Accuracy)], b: &Bound) -> Value {
    json!({"bound": b, "paths": rows.iter().map(|(name, a)| json!({"conv": name, "accuracy": a, "within_bound": a.within(b)}))
        .collect::<Vec<_>>()})
}
