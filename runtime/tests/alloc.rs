//! Heap allocations per tick, with a counting global allocator. Our code (preprocessing, input
//! filling, decoding) must allocate nothing after warm-up; tract allocates its op outputs, and
//! that figure is printed for the record.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use ppgeo_runtime::golden::Index;
use ppgeo_runtime::outputs::{decode_control, decode_motion, decode_trajectory, MotionSource};
use ppgeo_runtime::{Command, FrameView, Manifest, Pipeline, PipelineOptions, PixelFormat, Preprocessor, Threads};

struct Counting;

thread_local! {
    /// Per thread, so that the test harness (and other tests) allocating on their own threads
    /// never show up in a measurement. Const-initialised: no allocation, no destructor.
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn bump() {
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        bump();
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        bump();
        System.realloc(p, l, n)
    }
}

#[global_allocator]
static A: Counting = Counting;

/// Allocations made by this thread while `f` runs (every measured path runs single-threaded).
fn count<R>(f: impl FnOnce() -> R) -> (usize, R) {
    let before = ALLOCS.with(Cell::get);
    let r = f();
    (ALLOCS.with(Cell::get) - before, r)
}

#[test]
fn our_code_allocates_nothing_per_tick() {
    let dir = common::models_dir();
    let index = Index::load(&dir).unwrap();
    let m = Manifest::load(&dir).unwrap();
    let fx = &index.fixtures[0];
    let rgb = index.read_frame(&fx.frame).unwrap();
    let frame = FrameView::new(&rgb, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Rgb8).unwrap();

    // Preprocessing, after one warm-up call.
    let mut pre = Preprocessor::new(&m.preprocessing);
    let mut out = vec![0f32; pre.output_len()];
    pre.run(&frame, &mut out).unwrap();
    let (n, _) = count(|| pre.run(&frame, &mut out).unwrap());
    assert_eq!(n, 0, "preprocessing allocated {n} times");

    // Decoding.
    let (n, _) = count(|| {
        decode_control(&[0.5, 0.5, 0.1], &[1.0], Command::Left).unwrap();
        decode_trajectory(&[0.0; 12]).unwrap();
        decode_motion(&[0.0; 6], &[0.0; 6], MotionSource::MotionHead).unwrap();
    });
    assert_eq!(n, 0, "decoding allocated {n} times");

    // Whole tick vs tract's own runs: the difference is ours and must be zero.
    let mut p =
        Pipeline::load(&dir, PipelineOptions { threads: Some(Threads(1)), geometry_lane: true, ..Default::default() })
            .unwrap();
    for _ in 0..3 {
        p.tick(&frame, 5.0, Command::LaneFollow).unwrap();
    }
    let (tick, _) = count(|| p.tick(&frame, 5.0, Command::LaneFollow).unwrap());
    let (tick2, _) = count(|| p.tick(&frame, 5.0, Command::LaneFollow).unwrap());
    assert_eq!(tick, tick2, "allocation count per tick is not steady");
    let tract = tract_allocations(&dir, &frame, true);
    eprintln!("allocations per tick (policy + geometry lane): {tick}, of which tract: {tract}, ours: {}", tick - tract);
    assert_eq!(tick, tract, "our code allocated {} times in a tick", tick as isize - tract as isize);
}

/// The daemon's tick path: the tick driver (the engine's decision, counters, finish), and the
/// encoding of every message it publishes into the fixed buffer. Only tract's own run allocations
/// remain.
#[test]
fn the_daemons_tick_path_allocates_only_inside_tract() {
    use ppgeo_runtime::camera::Drained;
    use ppgeo_runtime::config::Config;
    use ppgeo_runtime::driver::{Driver, TickInput};
    use ppgeo_runtime::engine::{Engine, FrameInput, VehicleInput};
    use ppgeo_runtime::lane::InlineLane;
    use ppgeo_runtime::messages::{encode, json_name, MAX_MESSAGE_BYTES};
    use ppgeo_runtime::notify::Notifier;
    use ppgeo_runtime::ros2::messages as ros2;
    use ppgeo_runtime::Policy;
    let dir = common::models_dir();
    let index = Index::load(&dir).unwrap();
    let m = Manifest::load(&dir).unwrap();
    let fx = &index.fixtures[0];
    let rgb = index.read_frame(&fx.frame).unwrap();
    let frame =
        || FrameView::new(&rgb, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Rgb8).unwrap();
    let config = Config::embedded_default();
    let engine = Engine::new(&config, &m, Policy::load(&m, Threads(1)).unwrap());
    let mut driver: Driver<InlineLane> = Driver::new(engine, None, 0);
    let mut buf = [0u8; MAX_MESSAGE_BYTES];
    let clock = || 0u64;
    // The service manager's socket, as under systemd: the watchdog ping and the status line go
    // out every tick here (the daemon sends STATUS only on a change).
    let socket_path = std::env::temp_dir().join(format!("ppgeo-alloc-notify-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&socket_path);
    let server = std::os::unix::net::UnixDatagram::bind(&socket_path).unwrap();
    let mut notifier = Notifier::connect(socket_path.as_os_str(), Some(std::time::Duration::from_secs(2))).unwrap();
    // The ROS 2 twins, as `[ros2] enabled = true` publishes them.
    let mut cdr = [0u8; ros2::MAX_CDR_BYTES];
    let ros2_config = config.ros2.clone();
    let mut tick = |driver: &mut Driver<InlineLane>, i: u64| {
        let input = TickInput {
            now_ns: 1_000 * i,
            frame: FrameInput::Frame { view: frame(), sequence: i, capture_ns: 1_000 * i },
            camera: Drained { received: true, superseded: 1, drops: 0 },
            vehicle: Some(VehicleInput { speed_mps: 5.0, command: Command::LaneFollow, received_ns: 1_000 * i }),
            vehicle_malformed: 0,
        };
        let mut msgs = driver.tick(input, &clock);
        assert!(msgs.policy_ran && !msgs.control.failsafe);
        driver.finish(&mut msgs, None, 0);
        let mut n = encode(&msgs.control, &mut buf).len();
        n += msgs.trajectory.as_ref().map_or(0, |t| encode(t, &mut buf).len());
        n += msgs.ego_motion.as_ref().map_or(0, |e| encode(e, &mut buf).len());
        let stamp = ros2::ros_time_ns(1_000 * i, 1_700_000_000_000_000_000);
        n += ros2::ackermann(&mut cdr, &msgs.control, stamp, &ros2_config).expect("fits").len();
        n += ros2::autoware_control(&mut cdr, &msgs.control, stamp, &ros2_config).expect("fits").len();
        n += ros2::path(&mut cdr, msgs.trajectory.as_ref().expect("policy ran"), stamp, &ros2_config)
            .expect("fits")
            .len();
        n += ros2::twist(&mut cdr, msgs.ego_motion.as_ref().expect("policy ran"), stamp, &ros2_config)
            .expect("fits")
            .len();
        n += ros2::diagnostics(&mut cdr, &msgs.health, stamp, &ros2_config).expect("fits").len();
        notifier.watchdog_ping();
        let (mut a, mut b) = ([0; 32], [0; 32]);
        let (state, reason) = (json_name(&msgs.health.state, &mut a), json_name(&msgs.health.reason, &mut b));
        notifier.status(format_args!("{state} ({reason}), models {}", msgs.health.models));
        n + encode(&msgs.health, &mut buf).len()
    };
    for i in 0..3 {
        tick(&mut driver, i);
    }
    let (total, bytes) = count(|| tick(&mut driver, 3));
    assert!(bytes > 200);
    let mut got = [0u8; 256];
    let mut datagrams = 0;
    server.set_nonblocking(true).unwrap();
    while let Ok(n) = server.recv(&mut got) {
        datagrams += 1;
        assert!(got[..n].starts_with(b"WATCHDOG=1") || got[..n].starts_with(b"STATUS=OK (none), models "));
    }
    assert_eq!(datagrams, 8, "two notify datagrams a tick");
    let _ = std::fs::remove_file(&socket_path);
    let tract = tract_allocations(&dir, &frame(), false);
    eprintln!(
        "allocations per daemon tick (driver + JSON and CDR encoding + notify): {total}, of which tract: {tract}, ours: {}",
        total - tract
    );
    assert_eq!(total, tract, "our tick path allocated {} times", total as isize - tract as isize);
}

/// The lane's photometric check: buffers made once, nothing allocated per run.
#[test]
fn the_photometric_check_allocates_nothing() {
    use ppgeo_runtime::geometry::Intrinsics;
    use ppgeo_runtime::photometric::{PhotometricCheck, Source};
    let (w, h) = (320, 160);
    let a: Vec<f32> = (0..3 * w * h).map(|i| (i % 251) as f32 / 251.0).collect();
    let b: Vec<f32> = (0..3 * w * h).map(|i| (i % 241) as f32 / 241.0).collect();
    let depth = vec![10.0f32; w * h];
    let k = Intrinsics { fx: 200.0, fy: 200.0, cx: 160.0, cy: 80.0 };
    let mut check = PhotometricCheck::new(w, h);
    let t = nalgebra::Matrix4::new_translation(&nalgebra::Vector3::new(0.0, 0.0, -1.0));
    let sources = [Source { image: &a, t_target_to_source: t }];
    check.run(&b, &depth, &k, &sources);
    let (n, r) = count(|| check.run(&b, &depth, &k, &sources));
    assert!(r.identity > 0.0);
    assert_eq!(n, 0, "the photometric check allocated {n} times");
}

/// tract's allocations for the same runs a tick makes, measured on bare networks.
fn tract_allocations(dir: &std::path::Path, frame: &FrameView, lane: bool) -> usize {
    use ppgeo_runtime::model::InputTensor;
    use ppgeo_runtime::Network;
    use tract_onnx::prelude::tvec;
    let m = Manifest::load(dir).unwrap();
    let t = Threads(1);
    let mut nets: Vec<Network> =
        ["encoder.onnx", "motion.onnx", "cilrs.onnx", "planner.onnx", "pose.onnx", "depth.onnx"]
            .iter()
            .map(|f| Network::load(&m, f, t).unwrap())
            .collect();
    let mut pre = Preprocessor::new(&m.preprocessing);
    let mut image = InputTensor::zeros(&[1, 3, 160, 320]);
    pre.run(frame, image.as_mut_slice()).unwrap();
    let pair = InputTensor::zeros(&[1, 6, 160, 320]);
    let speed = InputTensor::zeros(&[1, 1]);
    let command = InputTensor::zeros(&[1, 4]);
    let mut total = 0;
    for round in 0..4 {
        let (n, _) = count(|| {
            let enc = nets[0].run(tvec![image.value()]).unwrap();
            let fi = nets[0].output_index("feature").unwrap();
            let fm = nets[0].output_index("feature_map").unwrap();
            let f = enc[fi].clone();
            let mut a = [None, None, None];
            a[nets[2].input_index("feature").unwrap()] = Some(f.clone());
            a[nets[2].input_index("speed").unwrap()] = Some(speed.value());
            a[nets[2].input_index("command").unwrap()] = Some(command.value());
            let [x, y, z] = a;
            drop(nets[2].run(tvec![x.unwrap(), y.unwrap(), z.unwrap()]).unwrap());
            drop(nets[3].run(tvec![f]).unwrap());
            drop(nets[1].run(tvec![enc[fm].clone()]).unwrap());
            if lane {
                drop(nets[4].run(tvec![pair.value()]).unwrap());
                drop(nets[5].run(tvec![image.value()]).unwrap());
            }
        });
        if round == 3 {
            total = n;
        }
    }
    total
}
