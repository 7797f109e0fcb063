//! The same frame sequence through two fresh pipelines gives bit-identical outputs, on every
//! convolution path this CPU has, for 1 and 2 threads. A path it lacks gives tract's outputs.

mod common;

use ppgeo_runtime::golden::Index;
use ppgeo_runtime::{Command, ConvPath, FrameView, Pipeline, PipelineOptions, PixelFormat, Threads, TickOutput};

fn run(threads: usize, conv: ConvPath) -> Vec<String> {
    let dir = common::models_dir();
    let index = Index::load(&dir).unwrap();
    let mut p =
        Pipeline::load(&dir, PipelineOptions { threads: Some(Threads(threads)), geometry_lane: true, conv }).unwrap();
    let mut out = vec![];
    for (i, fx) in index.fixtures.iter().enumerate() {
        let rgb = index.read_frame(&fx.frame).unwrap();
        let f = FrameView::new(&rgb, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Rgb8).unwrap();
        let t: TickOutput = p.tick(&f, i as f32, Command::ALL[i % 4]).unwrap();
        // Debug formatting of f32 is exact (shortest round-trip), so string equality is bit equality.
        out.push(format!("{t:?}"));
    }
    out
}

#[test]
fn two_runs_are_bit_identical_and_thread_count_does_not_matter() {
    let tract = run(1, ConvPath::Tract);
    for conv in [ConvPath::Tract, ConvPath::Fp32, ConvPath::Bf16, ConvPath::Int8] {
        if common::lacks(conv) {
            assert_eq!(run(1, conv), tract, "{conv:?} asked for on a CPU without it: not tract's outputs");
            continue;
        }
        let a = if conv == ConvPath::Tract { tract.clone() } else { run(1, conv) };
        assert_eq!(a, run(1, conv), "{conv:?}: two runs differ");
        assert_eq!(a, run(2, conv), "{conv:?}: 1 and 2 threads differ");
        assert!(a[1].contains("lane: Some"), "the geometry lane ran from the second frame on");
    }
}

/// A head whose optimised graph no longer reads some inputs (here CILRS with its control folded
/// to a constant, so `speed` and `command` are unused: tract keeps such inputs after a run) still
/// runs tick after tick, with its inputs rewritten each time.
#[test]
fn a_head_that_ignores_its_inputs_runs_every_tick() {
    let dir = std::env::var_os("PPGEO_TEST_STEER_RIGHT_MODELS").map(std::path::PathBuf::from).expect(
        "PPGEO_TEST_STEER_RIGHT_MODELS is not set: run `bash scripts/test.sh` (it makes the constant-steer \
         models with tests/fixtures/nan_models.py --factor 0 --offset 0.75,0.6,0)",
    );
    let index = Index::load(&common::models_dir()).unwrap();
    let mut p =
        Pipeline::load(&dir, PipelineOptions { threads: None, geometry_lane: false, conv: ConvPath::Tract }).unwrap();
    for (i, fx) in index.fixtures.iter().take(3).enumerate() {
        let rgb = index.read_frame(&fx.frame).unwrap();
        let f = FrameView::new(&rgb, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Rgb8).unwrap();
        let t = p.tick(&f, i as f32, Command::ALL[i % 4]).unwrap();
        let c = t.policy.control.unwrap();
        assert_eq!((c.steer, c.throttle, c.brake), (0.5, 0.6, 0.0), "tick {i}");
    }
}
