//! `ppgeo listen`: subscribe to the daemon's outputs and print each message as a JSON line on
//! stdout; with --summary, a latency summary on stderr at the end.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use ppgeo_runtime::clock::monotonic_ns;
use ppgeo_runtime::config::Config;
use ppgeo_runtime::daemon::stats::stats;
use zenoh::Wait;

#[derive(clap::Args)]
pub struct Args {
    /// Topic under the prefix (control, trajectory, ego_motion, health) or "*" for all.
    #[arg(long, default_value = "*")]
    topic: String,
    /// Stop after this many control messages.
    #[arg(long)]
    count: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Print a latency summary on stderr at the end.
    #[arg(long)]
    summary: bool,
    /// Do not print the messages (only the summary).
    #[arg(long)]
    quiet: bool,
}

/// (median, p99 by nearest rank) of the finite values, as ppgeo-bench computes them; NaN without values.
fn median_p99(v: &[f64]) -> (f64, f64) {
    stats(v).map_or((f64::NAN, f64::NAN), |s| (s.median, s.p99))
}

pub fn run(config: &Config, args: Args) -> Result<(), String> {
    let session = ppgeo_runtime::bus::open_peer_of(&config.zenoh).map_err(|e| e.to_string())?;
    let (tx, rx) = mpsc::channel::<(u64, Vec<u8>)>();
    let key = format!("{}/{}", config.zenoh.prefix, args.topic);
    let _sub = session
        .declare_subscriber(&key)
        .callback(move |s| {
            let _ = tx.send((monotonic_ns(), s.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(|e| format!("subscribe {key}: {e}"))?;
    log::info!("listening on {key}");
    let end = args.duration.map(|d| Instant::now() + Duration::from_secs_f64(d));
    let (mut controls, mut failsafe) = (0u64, 0u64);
    let (mut capture_to_rx, mut publish_to_rx) = (vec![], vec![]);
    let mut last_health = None;
    let mut out = std::io::stdout().lock();
    loop {
        if ppgeo_runtime::daemon::stop_requested()
            || end.is_some_and(|e| Instant::now() >= e)
            || args.count.is_some_and(|c| controls >= c)
        {
            break;
        }
        let Ok((rx_ns, bytes)) = rx.recv_timeout(Duration::from_millis(50)) else { continue };
        if !args.quiet {
            use std::io::Write;
            let _ = out.write_all(&bytes).and_then(|_| out.write_all(b"\n")).and_then(|_| out.flush());
        }
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(&bytes) else { continue };
        match v["type"].as_str() {
            Some("control") => {
                controls += 1;
                if v["failsafe"].as_bool() == Some(true) {
                    failsafe += 1;
                } else if let Some(c) = v["capture_ns"].as_u64() {
                    capture_to_rx.push(rx_ns.saturating_sub(c) as f64 / 1e6);
                }
                if let Some(p) = v["publish_ns"].as_u64() {
                    publish_to_rx.push(rx_ns.saturating_sub(p) as f64 / 1e3);
                }
            }
            Some("health") => last_health = Some(v),
            _ => {}
        }
    }
    if args.summary {
        eprintln!("--- ppgeo listen summary ---");
        eprintln!("controls received: {controls} ({failsafe} failsafe)");
        let (median, p99) = median_p99(&capture_to_rx);
        eprintln!("frame capture -> control received: median {median:.1} ms, p99 {p99:.1} ms (policy controls)");
        let (median, p99) = median_p99(&publish_to_rx);
        eprintln!("zenoh publish -> received: median {median:.0} us, p99 {p99:.0} us");
        if let Some(h) = last_health {
            eprintln!(
                "last health: {} ({}), latency {}, counters {}",
                h["state"], h["reason"], h["latency"], h["counters"]
            );
        }
    }
    Ok(())
}
