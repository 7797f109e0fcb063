//! `ppgeo camera`: a camera driver for tests and demos. Publishes an image folder or a synthetic
//! pattern into iceoryx2 at a fixed rate, optionally with a vehicle state over zenoh, and can
//! inject faults (bad headers, short payloads, a stall) for the fault tests.

use std::path::PathBuf;

use ppgeo_runtime::camera::{CameraHeader, CameraPublisher, MAGIC};
use ppgeo_runtime::clock::{monotonic_ns, sleep_until_ns};
use ppgeo_runtime::config::Config;
use ppgeo_runtime::messages::VehicleStateMsg;
use ppgeo_runtime::Command as NavCommand;
use zenoh::Wait;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Fault {
    BadMagic,
    BadVersion,
    BadFormat,
    ShortPayload,
    HugeDims,
}

#[derive(clap::Args)]
pub struct Args {
    /// Folder of .jpg/.png frames (cycled); default: a synthetic moving pattern.
    #[arg(long)]
    frames: Option<PathBuf>,
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Stop after this many frames (default: until SIGINT/SIGTERM).
    #[arg(long)]
    count: Option<u64>,
    /// Synthetic frame size.
    #[arg(long, default_value_t = 640)]
    width: u32,
    #[arg(long, default_value_t = 360)]
    height: u32,
    /// Publish as BGR8 instead of RGB8.
    #[arg(long)]
    bgr: bool,
    /// Also publish `<prefix>/vehicle_state` with this speed (m/s) at the frame rate.
    #[arg(long)]
    speed: Option<f32>,
    #[arg(long, default_value = "LANE_FOLLOW", value_parser = crate::parse_command)]
    command: NavCommand,
    /// Inject a fault into frames from --fault-after on, for --fault-count frames.
    #[arg(long, value_enum)]
    fault: Option<Fault>,
    #[arg(long, default_value_t = 0)]
    fault_after: u64,
    #[arg(long, default_value_t = u64::MAX)]
    fault_count: u64,
    /// Stop publishing frames after this many (the process stays alive: a stalled camera).
    #[arg(long)]
    stall_after: Option<u64>,
    /// First sequence number.
    #[arg(long, default_value_t = 0)]
    start_seq: u64,
}

fn synthetic(width: u32, height: u32, t: u32) -> Vec<u8> {
    let mut v = vec![0u8; (width * height * 3) as usize];
    for y in 0..height {
        for x in 0..width {
            let o = ((y * width + x) * 3) as usize;
            let checker = (((x + 4 * t) / 16 + y / 16) % 2) as u8;
            v[o] = (x * 255 / width.max(1)) as u8;
            v[o + 1] = (y * 255 / height.max(1)) as u8;
            v[o + 2] = 60 + checker * 120;
        }
    }
    v
}

fn load_frames(args: &Args) -> Result<Vec<(u32, u32, Vec<u8>)>, String> {
    match &args.frames {
        None => Ok((0..8).map(|t| (args.width, args.height, synthetic(args.width, args.height, t))).collect()),
        Some(dir) => Ok(ppgeo_runtime::replay::frames_from_dir(dir, 1)?
            .into_iter()
            .map(|(h, p)| (h.width, h.height, p))
            .collect()),
    }
}

pub fn run(config: &Config, args: Args) -> Result<(), String> {
    let mut frames = load_frames(&args)?;
    if args.bgr {
        for (_, _, p) in &mut frames {
            p.chunks_exact_mut(3).for_each(|px| px.swap(0, 2));
        }
    }
    let max = frames.iter().map(|f| f.2.len()).max().unwrap_or(0);
    let publisher =
        CameraPublisher::open(&config.camera.iceoryx_prefix, &config.camera.service, max).map_err(|e| e.to_string())?;
    let session = match args.speed {
        Some(_) => Some(ppgeo_runtime::bus::open_peer_of(&config.zenoh).map_err(|e| e.to_string())?),
        None => None,
    };
    let vehicle_key = format!("{}/vehicle_state", config.zenoh.prefix);
    log::info!(
        "camera: {} frame(s) {}x{} at {} Hz into {:?}{}",
        frames.len(),
        frames[0].0,
        frames[0].1,
        args.rate,
        config.camera.service,
        if session.is_some() { " (+ vehicle_state)" } else { "" }
    );
    let period = (1e9 / args.rate) as u64;
    let start = monotonic_ns();
    let mut i = 0u64;
    while args.count.is_none_or(|c| i < c) && !ppgeo_runtime::daemon::stop_requested() {
        sleep_until_ns(start + i * period);
        if let (Some(s), Some(speed)) = (&session, args.speed) {
            let msg = VehicleStateMsg { speed_mps: speed, command: args.command, timestamp_ns: monotonic_ns() };
            let _ = s.put(&vehicle_key, serde_json::to_vec(&msg).expect("serialise")).wait();
        }
        if args.stall_after.is_some_and(|n| i >= n) {
            i += 1;
            continue;
        }
        let (w, h, pixels) = &frames[(i % frames.len() as u64) as usize];
        let mut header = CameraHeader {
            magic: MAGIC,
            version: 1,
            format: args.bgr as u16,
            width: *w,
            height: *h,
            stride: w * 3,
            reserved: 0,
            sequence: args.start_seq + i,
            timestamp_ns: monotonic_ns(),
        };
        let mut payload: &[u8] = pixels;
        if let Some(f) = args.fault.filter(|_| i >= args.fault_after && i - args.fault_after < args.fault_count) {
            match f {
                Fault::BadMagic => header.magic = 0xdead_beef,
                Fault::BadVersion => header.version = 9,
                Fault::BadFormat => header.format = 7,
                Fault::ShortPayload => payload = &pixels[..pixels.len() / 2],
                Fault::HugeDims => {
                    header.width = 1 << 20;
                    header.height = 1 << 20;
                    header.stride = 3 << 20;
                }
            }
        }
        publisher.publish(&header, payload).map_err(|e| e.to_string())?;
        i += 1;
    }
    log::info!("camera: published {i} frame(s)");
    Ok(())
}
