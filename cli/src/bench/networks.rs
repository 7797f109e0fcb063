//! Part 1 of `ppgeo bench`: per-network latency of tract at 1 and 2 threads, on the convolution path
//! the config resolves to on this CPU (`models.conv`, as the daemon loads it) and on every other
//! path the CPU has (tract's own, the reference, last), and of onnxruntime on the same ONNX files and golden inputs
//! measured in the same run (scripts/ort_bench.py), as ratios.

use std::path::Path;
use std::time::Instant;

use ppgeo_runtime::golden::Index;
use ppgeo_runtime::model::InputTensor;
use ppgeo_runtime::config::Config;
use ppgeo_runtime::{Command as NavCommand, Compute, ConvPath, Manifest, Network, Policy, Threads};
use serde_json::{json, Value};
use tract_onnx::prelude::{TVec, TValue};

use super::report::{ms, Table};
use super::stats;

const NETWORKS: [&str; 6] = ["encoder.onnx", "cilrs.onnx", "planner.onnx", "motion.onnx", "depth.onnx", "pose.onnx"];

/// One network at one thread count and convolution path: (median, p99) ms of tract and of onnxruntime.
pub struct Row {
    pub network: String,
    pub threads: usize,
    pub conv: String,
    pub tract: (f64, f64),
    pub ort: (f64, f64),
}

/// The config's name of a convolution path (models.conv).
pub fn conv_name(p: ConvPath) -> String {
    format!("{p:?}").to_lowercase()
}

impl Row {
    pub fn ratio(&self) -> f64 {
        self.tract.0 / self.ort.0
    }
}

/// Golden inputs for `file`, by input name.
fn inputs(index: &Index, file: &str) -> Result<Vec<(String, Vec<usize>, Vec<f32>)>, String> {
    let fx = &index.fixtures[0];
    let e = |x: ppgeo_runtime::Error| x.to_string();
    let enc = &fx.outputs["encoder"];
    Ok(match file {
        "encoder.onnx" | "depth.onnx" => vec![("image".into(), fx.input.shape.clone(), index.read_f32(&fx.input).map_err(e)?)],
        "motion.onnx" => vec![("feature_map".into(), enc["feature_map"].shape.clone(), index.read_f32(&enc["feature_map"]).map_err(e)?)],
        "planner.onnx" => vec![("feature".into(), vec![1, 512], index.read_f32(&enc["feature"]).map_err(e)?)],
        "cilrs.onnx" => vec![("feature".into(), vec![1, 512], index.read_f32(&enc["feature"]).map_err(e)?),
                             ("speed".into(), vec![1, 1], vec![5.0]), ("command".into(), vec![1, 4], vec![0.0, 0.0, 0.0, 1.0])],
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

fn ort(python: &Path, models: &Path, runs: usize) -> Result<Value, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/ort_bench.py");
    let out = std::process::Command::new(python)
        .arg(&script).arg("--models").arg(models).arg("--runs").arg(runs.to_string())
        .output().map_err(|e| format!("cannot run {} (needed for the onnxruntime figures): {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!("onnxruntime bench failed: {}", String::from_utf8_lossy(&out.stderr)));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("onnxruntime bench output: {e}"))
}

/// Measure onnxruntime (a Python child), then tract, one network at a time.
pub fn measure(config: &Config, m: &Manifest, models: &Path, runs: usize, python: &Path) -> Result<Vec<Row>, String> {
    let index = Index::load(models).map_err(|e| e.to_string())?;
    let ort = ort(python, models, runs)?;
    let ort_of = |key: &str, threads: usize| -> Result<(f64, f64), String> {
        let o = &ort[key][threads.to_string()];
        match (o["median_ms"].as_f64(), o["p99_ms"].as_f64()) {
            (Some(med), Some(p99)) => Ok((med, p99)),
            _ => Err(format!("onnxruntime bench output has no {key} at {threads} threads")),
        }
    };
    // The path the daemon runs first, then every other one this CPU has (tract's own last).
    let configured = config.compute(1).conv;
    let mut paths = vec![configured];
    paths.extend([ConvPath::Bf16, ConvPath::Fp32, ConvPath::Tract].into_iter().filter(|p| *p != configured && p.available()));
    let mut rows = vec![];
    for conv in paths {
        let name = conv_name(conv);
        for threads in [1, 2] {
            let compute = Compute { threads: Threads(threads), conv };
            let row = |network: &str, tract, ort| Row { network: network.into(), threads, conv: name.clone(), tract, ort };
            for file in NETWORKS {
                log::info!("tract {file}, {threads} thread(s), conv {name}");
                rows.push(row(file, time_tract(m, &index, file, compute, runs)?, ort_of(file, threads)?));
            }
            rows.push(row("policy tick", time_policy(m, &index, compute, runs)?, ort_of("policy", threads)?));
        }
    }
    Ok(rows)
}

pub fn table(rows: &[Row], runs: usize) -> Table {
    Table {
        title: format!("Per network ({runs} timed runs each, ms)"),
        header: ["network", "threads", "conv", "tract median", "tract p99", "ort median", "ort p99", "tract/ort"].map(String::from).to_vec(),
        rows: rows.iter().map(|r| vec![r.network.clone(), r.threads.to_string(), r.conv.clone(), ms(r.tract.0), ms(r.tract.1),
                                       ms(r.ort.0), ms(r.ort.1), format!("{:.2}", r.ratio())]).collect(),
        note: "policy tick = encoder + cilrs + planner + motion (one encoder pass); conv = the convolution path \
               (models.conv as resolved on this CPU first, then the others); tract/ort = ratio of medians".into(),
    }
}

pub fn json(rows: &[Row], runs: usize) -> Value {
    json!({"runs": runs, "rows": rows.iter().map(|r| json!({"network": r.network, "threads": r.threads, "conv": r.conv,
        "tract_median_ms": r.tract.0, "tract_p99_ms": r.tract.1, "ort_median_ms": r.ort.0, "ort_p99_ms": r.ort.1,
        "ratio_tract_over_ort": r.ratio()})).collect::<Vec<_>>()})
}
