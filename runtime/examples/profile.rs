//! Where one network's time goes: each node of its optimised plan, timed over a few runs on the
//! golden inputs, slowest first. For performance work on the convolution paths. Each node's time
//! is its median over the runs: a shared VM's stalls land on a few runs and leave the median alone.
//!
//!     cargo run --release -p ppgeo-runtime --example profile -- models pose.onnx int8 [threads [runs]]

use std::collections::BTreeMap;
use std::path::Path;

use ppgeo_runtime::golden::Index;
use ppgeo_runtime::model::InputTensor;
use ppgeo_runtime::{Compute, ConvPath, Manifest, Network, Threads};
use tract_onnx::prelude::tvec;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, models, file, conv, rest @ ..] = &args[..] else {
        return Err("usage: profile MODELS_DIR FILE CONV(tract|fp32|bf16|int8) [THREADS [RUNS]]".into());
    };
    let conv = ConvPath::from_name(conv).ok_or("CONV is one of tract, fp32, bf16, int8")?;
    let threads = Threads(rest.first().map(|t| t.parse()).transpose()?.unwrap_or(1));
    let m = Manifest::load(Path::new(models))?;
    let index = Index::load(Path::new(models))?;
    let mut net = Network::load(&m, file, Compute { threads, conv })?;
    let x = index.read_f32(&index.fixtures[0].input)?;
    let image = |channels: usize| {
        let mut t = InputTensor::zeros(&[1, channels, 160, 320]);
        t.as_mut_slice().chunks_mut(x.len()).for_each(|c| c.copy_from_slice(&x[..c.len()]));
        t.value()
    };
    let input = match net.input_names()[0].as_str() {
        "image_pair" => image(6),
        "image" => image(3),
        // The motion head reads the encoder's last feature map: any values do for timing.
        "feature_map" => {
            let mut t = InputTensor::zeros(&[1, 512, 5, 10]);
            t.as_mut_slice().iter_mut().zip(x.iter().cycle()).for_each(|(v, &x)| *v = x);
            t.value()
        }
        other => return Err(format!("{file}: input {other} is neither an image nor a feature map").into()),
    };
    let runs: usize = rest.get(1).map(|r| r.parse()).transpose()?.unwrap_or(5);
    let mut times: BTreeMap<(usize, String, String), Vec<f64>> = BTreeMap::new();
    net.profile(tvec![input.clone()])?; // warm-up
    for _ in 0..runs.max(1) {
        for (i, (name, op, ms)) in net.profile(tvec![input.clone()])?.into_iter().enumerate() {
            times.entry((i, name, op)).or_default().push(ms);
        }
    }
    let median = |mut t: Vec<f64>| {
        t.sort_by(f64::total_cmp);
        t[t.len() / 2]
    };
    // The sum of the nodes' fastest runs too: the figure least moved by other load, for comparing
    // two builds on a busy machine.
    let fastest: f64 = times.values().map(|t| t.iter().copied().fold(f64::INFINITY, f64::min)).sum();
    let mut rows: Vec<_> = times.into_iter().map(|(k, t)| (k, median(t))).collect();
    let sum: f64 = rows.iter().map(|r| r.1).sum();
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!(
        "{file} on {conv:?}, {} thread(s): {sum:.2} ms per run (sum of the nodes' medians over {runs} runs after a warm-up; of their fastest: {fastest:.2})",
        threads.0
    );
    for ((_, name, op), ms) in rows.iter().take(25) {
        println!("{ms:8.3} ms  {name}  {op}");
    }
    // And by kind of op: what the convolutions leave to tract's single thread.
    let mut by_op: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    for ((_, _, op), ms) in &rows {
        let e = by_op.entry(op.split(' ').next().unwrap_or("")).or_default();
        e.0 += ms;
        e.1 += 1;
    }
    let mut by_op: Vec<_> = by_op.into_iter().collect();
    by_op.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0));
    println!("by op:");
    for (op, (ms, n)) in by_op {
        println!("{ms:8.3} ms  {op} ({n} nodes)");
    }
    Ok(())
}
