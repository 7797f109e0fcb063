//! `ppgeo bench`: per-network latency of tract at 1 and 2 threads, and of onnxruntime on the
//! same ONNX files and golden inputs measured in the same run (scripts/ort_bench.py), as ratios.

use std::path::{Path, PathBuf};
use std::time::Instant;

use ppgeo_runtime::config::Config;
use ppgeo_runtime::golden::Index;
use ppgeo_runtime::model::InputTensor;
use ppgeo_runtime::{Command as NavCommand, Manifest, Network, Policy, Threads};
use tract_onnx::prelude::{TVec, TValue};

#[derive(clap::Args)]
pub struct Args {
    /// Timed runs per network and thread count (after 3 warm-up runs).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Python with onnxruntime (default: $PPGEO_VENV/bin/python or .venv/bin/python).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Write the figures as JSON here too.
    #[arg(long)]
    json: Option<PathBuf>,
}

const NETWORKS: [&str; 6] = ["encoder.onnx", "cilrs.onnx", "planner.onnx", "motion.onnx", "depth.onnx", "pose.onnx"];

fn stats(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(|a, b| a.total_cmp(b));
    (ms[ms.len() / 2], ms[((ms.len() - 1) as f64 * 0.99).round() as usize])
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

fn time_tract(m: &Manifest, index: &Index, file: &str, threads: usize, runs: usize) -> Result<(f64, f64), String> {
    let mut net = Network::load(m, file, Threads(threads)).map_err(|e| e.to_string())?;
    let ins = inputs(index, file)?;
    let mut tensors: Vec<Option<TValue>> = vec![None; ins.len()];
    for (name, shape, data) in &ins {
        let mut t = InputTensor::zeros(shape);
        t.as_mut_slice().copy_from_slice(data);
        tensors[net.input_index(name).map_err(|e| e.to_string())?] = Some(t.value());
    }
    let args = || tensors.iter().map(|t| t.clone().unwrap()).collect::<TVec<_>>();
    for _ in 0..3 {
        net.run(args()).map_err(|e| e.to_string())?;
    }
    let ms = (0..runs).map(|_| {
        let t = Instant::now();
        let _ = net.run(args());
        t.elapsed().as_secs_f64() * 1e3
    }).collect();
    Ok(stats(ms))
}

fn time_policy(m: &Manifest, index: &Index, threads: usize, runs: usize) -> Result<(f64, f64), String> {
    let mut p = Policy::load(m, Threads(threads)).map_err(|e| e.to_string())?;
    p.image_mut().copy_from_slice(&index.read_f32(&index.fixtures[0].input).map_err(|e| e.to_string())?);
    for _ in 0..3 {
        p.run(5.0, NavCommand::LaneFollow).map_err(|e| e.to_string())?;
    }
    let ms = (0..runs).map(|_| {
        let t = Instant::now();
        let _ = p.run(5.0, NavCommand::LaneFollow);
        t.elapsed().as_secs_f64() * 1e3
    }).collect();
    Ok(stats(ms))
}

fn python(args: &Args) -> PathBuf {
    args.python.clone()
        .or_else(|| std::env::var_os("PPGEO_VENV").map(|v| PathBuf::from(v).join("bin/python")))
        .unwrap_or_else(|| PathBuf::from(".venv/bin/python"))
}

fn ort(args: &Args, models: &Path) -> Result<serde_json::Value, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/ort_bench.py");
    let py = python(args);
    let out = std::process::Command::new(&py)
        .arg(&script).arg("--models").arg(models).arg("--runs").arg(args.runs.to_string())
        .output().map_err(|e| format!("cannot run {} (needed for the onnxruntime figures): {e}", py.display()))?;
    if !out.status.success() {
        return Err(format!("onnxruntime bench failed: {}", String::from_utf8_lossy(&out.stderr)));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("onnxruntime bench output: {e}"))
}

pub fn run(config: &Config, args: Args) -> Result<(), String> {
    let dir = Path::new(&config.models.dir);
    let m = Manifest::load(dir).map_err(|e| e.to_string())?;
    let index = Index::load(dir).map_err(|e| e.to_string())?;
    log::info!("measuring onnxruntime ({} runs per network and thread count)", args.runs);
    let ort = ort(&args, dir)?;
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_default();
    println!("ppgeo bench: {} ({} CPUs), models {}{}", cpu, std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
             dir.display(), if m.untrained { " (untrained weights)" } else { "" });
    println!("{:<16} {:>7} {:>12} {:>12} {:>12} {:>12} {:>8}", "network", "threads", "tract med", "tract p99", "ort med", "ort p99", "ratio");
    let mut rows = vec![];
    let mut row = |name: &str, threads: usize, tract: (f64, f64), ort_key: &str| {
        let o = &ort[ort_key][threads.to_string()];
        let (om, op) = (o["median_ms"].as_f64().unwrap_or(f64::NAN), o["p99_ms"].as_f64().unwrap_or(f64::NAN));
        println!("{:<16} {:>7} {:>10.2}ms {:>10.2}ms {:>10.2}ms {:>10.2}ms {:>8.2}", name, threads, tract.0, tract.1, om, op, tract.0 / om);
        rows.push(serde_json::json!({"network": name, "threads": threads, "tract_median_ms": tract.0, "tract_p99_ms": tract.1,
            "ort_median_ms": om, "ort_p99_ms": op, "ratio_tract_over_ort": tract.0 / om}));
    };
    for threads in [1, 2] {
        for file in NETWORKS {
            let t = time_tract(&m, &index, file, threads, args.runs)?;
            row(file, threads, t, file);
        }
        let t = time_policy(&m, &index, threads, args.runs)?;
        row("policy tick", threads, t, "policy");
    }
    if let Some(p) = &args.json {
        let doc = serde_json::json!({"cpu": cpu, "runs": args.runs, "untrained": m.untrained, "rows": rows});
        std::fs::write(p, serde_json::to_string_pretty(&doc).unwrap()).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    println!("policy tick = encoder + cilrs + planner + motion (one encoder pass); ratio = tract / onnxruntime median");
    Ok(())
}
