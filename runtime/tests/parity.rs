//! tract vs onnxruntime on the export's golden fixtures, and Rust preprocessing vs the Python
//! reference (PIL), for 1 and 2 threads.

mod common;

use ppgeo_runtime::golden::{Index, TensorFile};
use ppgeo_runtime::model::{as_f32, InputTensor};
use ppgeo_runtime::{Command, Compute, ConvPath, FrameView, Manifest, Network, PixelFormat, Preprocessor, Threads};
use std::collections::BTreeMap;
use tract_onnx::prelude::{TValue, TVec};

struct In<'a> {
    name: &'a str,
    data: Vec<f32>,
    shape: Vec<usize>,
}

fn from_file<'a>(index: &Index, name: &'a str, t: &TensorFile) -> In<'a> {
    In { name, data: index.read_f32(t).unwrap(), shape: t.shape.clone() }
}

/// Runs `file` on named inputs and checks every output against the golden file.
fn check_network(
    m: &Manifest,
    index: &Index,
    file: &str,
    threads: Compute,
    inputs: Vec<In>,
    outputs: &BTreeMap<String, TensorFile>,
) -> Vec<Vec<f32>> {
    let mut net = Network::load(m, file, threads).unwrap();
    let mut args: Vec<Option<TValue>> = vec![None; inputs.len()];
    for i in &inputs {
        let mut t = InputTensor::zeros(&i.shape);
        t.as_mut_slice().copy_from_slice(&i.data);
        args[net.input_index(i.name).unwrap()] = Some(t.value());
    }
    let out = net.run(args.into_iter().map(Option::unwrap).collect::<TVec<_>>()).unwrap();
    let tol = index.tolerance.outputs_vs_onnxruntime;
    let mut all = vec![];
    for (name, want) in outputs {
        let got = as_f32(file, &out[net.output_index(name).unwrap()]).unwrap().to_vec();
        let want = index.read_f32(want).unwrap();
        let d = common::max_rel_diff(&got, &want);
        assert!(d <= tol, "{file} {name}: tract vs onnxruntime {d:e} > {tol:e} ({threads:?})");
        all.push(got);
    }
    all
}

fn run_all(threads: Compute) -> Vec<Vec<f32>> {
    let dir = common::models_dir();
    let m = Manifest::load(&dir).unwrap();
    let index = Index::load(&dir).unwrap();
    let mut results = vec![];
    for fx in &index.fixtures {
        let o = &fx.outputs;
        let enc = &o["encoder"];
        let image = || from_file(&index, "image", &fx.input);
        results.extend(check_network(&m, &index, "encoder.onnx", threads, vec![image()], enc));
        results.extend(check_network(
            &m,
            &index,
            "motion.onnx",
            threads,
            vec![from_file(&index, "feature_map", &enc["feature_map"])],
            &o["motion"],
        ));
        results.extend(check_network(
            &m,
            &index,
            "planner.onnx",
            threads,
            vec![from_file(&index, "feature", &enc["feature"])],
            &o["planner"],
        ));
        results.extend(check_network(&m, &index, "depth.onnx", threads, vec![image()], &o["depth"]));
        let cmd = Command::from_name(&fx.cilrs_inputs.command).unwrap();
        results.extend(check_network(
            &m,
            &index,
            "cilrs.onnx",
            threads,
            vec![
                from_file(&index, "feature", &enc["feature"]),
                In { name: "speed", data: vec![fx.cilrs_inputs.speed], shape: vec![1, 1] },
                In { name: "command", data: cmd.one_hot().to_vec(), shape: vec![1, 4] },
            ],
            &o["cilrs"],
        ));
    }
    for pair in &index.pairs {
        let mut data = index.read_f32(&index.fixture(&pair.prev).unwrap().input).unwrap();
        data.extend(index.read_f32(&index.fixture(&pair.cur).unwrap().input).unwrap());
        results.extend(check_network(
            &m,
            &index,
            "pose.onnx",
            threads,
            vec![In { name: "image_pair", data, shape: vec![1, 6, 160, 320] }],
            &pair.outputs["pose"],
        ));
    }
    results
}

#[test]
fn tract_matches_onnxruntime_and_threads_agree_bitwise() {
    let one = run_all(Threads(1).into());
    let two = run_all(Threads(2).into());
    assert_eq!(one.len(), two.len());
    for (a, b) in one.iter().zip(&two) {
        assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "1 and 2 threads differ");
    }
}

/// Our f32 convolutions are held to the same bound as tract's, and agree bitwise across threads.
/// On a CPU without them, asking for them gives exactly tract's outputs.
#[test]
fn our_fp32_convolutions_match_onnxruntime_and_threads_agree_bitwise() {
    if common::lacks(ConvPath::Fp32) {
        let asked = run_all(Compute { threads: Threads(1), conv: ConvPath::Fp32 });
        assert!(
            common::bitwise_equal(&asked, &run_all(Threads(1).into())),
            "fp32 asked for without AVX-512: not tract's outputs"
        );
        return;
    }
    let one = run_all(Compute { threads: Threads(1), conv: ConvPath::Fp32 });
    let two = run_all(Compute { threads: Threads(2), conv: ConvPath::Fp32 });
    for (a, b) in one.iter().zip(&two) {
        assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "1 and 2 threads differ");
    }
}

#[test]
fn preprocessing_matches_the_python_reference() {
    let dir = common::models_dir();
    let m = Manifest::load(&dir).unwrap();
    let index = Index::load(&dir).unwrap();
    let mut pre = Preprocessor::new(&m.preprocessing);
    let mut out = vec![0f32; pre.output_len()];
    let tol = index.tolerance.preprocessing;
    let mut worst = 0f32;
    for fx in &index.fixtures {
        let rgb = index.read_frame(&fx.frame).unwrap();
        let frame = FrameView::new(&rgb, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Rgb8);
        match frame.and_then(|f| pre.run(&f, &mut out).map(|_| f)) {
            Ok(_) => {}
            Err(ppgeo_runtime::FrameError::TooSmall { .. }) => continue, // odd-size fixture below 320x180
            Err(e) => panic!("{}: {e}", fx.name),
        }
        let want = index.read_f32(&fx.input).unwrap();
        let d = out.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        worst = worst.max(d);
        // The resampler follows PIL's fixed-point algorithm, so we hold it to bit-exactness, far
        // inside the index's stated tolerance.
        assert!(d <= tol, "{}: preprocessing differs from PIL by {} (> {tol})", fx.name, d);
        assert_eq!(d, 0.0, "{}: preprocessing is no longer bit-exact with PIL", fx.name);
        // BGR frames give the same tensor.
        let bgr: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
        let f = FrameView::new(&bgr, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Bgr8).unwrap();
        let mut out2 = vec![0f32; pre.output_len()];
        pre.run(&f, &mut out2).unwrap();
        assert_eq!(out, out2, "{}: BGR path", fx.name);
    }
    eprintln!("preprocessing: worst |rust - PIL| = {worst} (tolerance {tol})");
}

/// Every ONNX convolution of every network runs on our lowering, on each of our paths the CPU
/// has: none is left to tract as a matrix product, whichever way tract's declutter moved a batch
/// axis of one around a 1x1 convolution (the motion head's first and last). Counted against the
/// ONNX graph's own Conv nodes.
#[test]
fn every_convolution_runs_on_our_lowering() {
    use tract_onnx::prelude::Framework;
    let dir = common::models_dir();
    let m = Manifest::load(&dir).unwrap();
    for conv in [ConvPath::Fp32, ConvPath::Int8] {
        if common::lacks(conv) {
            continue;
        }
        for (file, shape) in [
            ("encoder.onnx", [1, 3, 160, 320]),
            ("motion.onnx", [1, 512, 5, 10]),
            ("depth.onnx", [1, 3, 160, 320]),
            ("pose.onnx", [1, 6, 160, 320]),
        ] {
            let proto = tract_onnx::onnx().proto_model_for_path(dir.join(file)).unwrap();
            let convs = proto.graph.as_ref().unwrap().node.iter().filter(|n| n.op_type == "Conv").count();
            let mut net = Network::load(&m, file, Compute { threads: Threads(1), conv }).unwrap();
            let ours = net
                .profile(std::iter::once(InputTensor::zeros(&shape).value()).collect())
                .unwrap()
                .iter()
                .filter(|(_, op, _)| op.starts_with("PpgeoConv"))
                .count();
            assert_eq!(ours, convs, "{file} on {conv:?}: {ours} of its {convs} convolutions lowered");
        }
    }
}
