//! Figures from the live run (live.rs): the per-tick split of capture -> control received into
//! stages, the soak summary (deadline misses, lateness, drops, failsafe ticks, missing messages,
//! RSS growth), their tables and JSON, and the two plots.

use serde_json::{json, Value};

use crate::live::{Live, Rss};
use crate::report::{stats_row, Table};
use crate::{stats_json, svg};

/// One soak tick with both its control and its health message (and health latency), in ms.
struct TickTimes {
    t_s: f64,
    policy: bool,
    frame_age: f64,
    preprocess: f64,
    inference: f64,
    tick: f64,
    total: Option<f64>,
    zenoh: f64,
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn soak_ticks(live: &Live) -> Vec<TickTimes> {
    live.controls
        .range(live.first_tick..)
        .filter_map(|(tick, (rx_ns, c))| {
            let h = live.health.get(tick)?;
            let lat = h.get("latency").filter(|l| l.is_object())?;
            Some(TickTimes {
                t_s: rx_ns.saturating_sub(live.start_ns) as f64 / 1e9,
                policy: c["failsafe"] == false,
                frame_age: f(&h["frame_age_ms"]),
                preprocess: f(&lat["preprocess_ms"]),
                inference: f(&lat["inference_ms"]),
                tick: f(&lat["tick_ms"]),
                total: c["capture_ns"].as_u64().map(|cap| rx_ns.saturating_sub(cap) as f64 / 1e6),
                zenoh: c["publish_ns"].as_u64().map_or(f64::NAN, |p| rx_ns.saturating_sub(p) as f64 / 1e6),
            })
        })
        .collect()
}

/// One stage of capture -> control received: its JSON key, its table label, ms per policy tick.
pub struct Stage {
    pub key: &'static str,
    pub label: &'static str,
    pub ms: Vec<f64>,
}

/// Per policy tick of the soak, by stage (in table order).
pub fn split(live: &Live) -> Vec<Stage> {
    let ticks: Vec<TickTimes> = soak_ticks(live).into_iter().filter(|t| t.policy && t.total.is_some()).collect();
    let stage = |key, label, g: &dyn Fn(&TickTimes) -> f64| Stage { key, label, ms: ticks.iter().map(g).collect() };
    vec![
        stage("frame_wait_handoff", "frame wait + hand-off (frame age at tick start)", &|t| t.frame_age),
        stage("preprocess", "preprocessing", &|t| t.preprocess),
        stage("inference", "inference", &|t| t.inference),
        stage("rest_of_tick", "rest of the tick", &|t| t.tick - t.preprocess - t.inference),
        stage("zenoh_publish_to_receive", "zenoh publish -> receive", &|t| t.zenoh),
        stage("capture_to_control_received", "capture -> control received", &|t| t.total.unwrap()),
        stage("overhead_outside_inference", "overhead outside inference", &|t| t.total.unwrap() - t.inference),
    ]
}

pub fn split_table(split: &[Stage]) -> Table {
    Table {
        title: "End to end over iceoryx2 and zenoh, per policy tick of the soak (ms)".into(),
        header: ["stage", "n", "median", "p99", "max"].map(String::from).to_vec(),
        rows: split.iter().map(|s| stats_row(s.label, &s.ms, 1.0, 3)).collect(),
        note: "ppgeo camera (30 Hz) -> ppgeo run -> zenoh -> this process; frame age includes the wait for the tick"
            .into(),
    }
}

pub fn split_json(split: &[Stage]) -> Value {
    Value::Object(split.iter().map(|s| (s.key.to_string(), stats_json(&s.ms))).collect())
}

/// The soak's figures.
pub struct Soak {
    pub secs: f64,
    pub period_ms: f64,
    pub ticks: u64,
    pub overruns: u64,
    pub overrun_ticks: u64,
    /// Of the overrun ticks, those whose own run took longer than the period (the tick cannot
    /// fit), and those that fit but started late (the host woke the loop late: a stall).
    pub overruns_tick_too_long: u64,
    pub overruns_woke_late: u64,
    pub max_lateness_ms: f64,
    pub max_tick_ms: f64,
    pub frame_drops: u64,
    pub superseded: u64,
    pub failsafe_ticks: u64,
    pub health_missing: u64,
    pub controls_missing: u64,
    /// The first memory sample after the warm-up, and the last.
    pub rss_start: Option<Rss>,
    pub rss_end: Option<Rss>,
    pub exit: String,
}

impl Soak {
    pub fn deadline_misses(&self) -> u64 {
        self.overruns.max(self.overrun_ticks)
    }

    /// Growth from the sample after the warm-up to the last, KiB, of `field` (vm, anon, shmem).
    pub fn growth_kib(&self, field: fn(&Rss) -> u64) -> Option<i64> {
        Some(field(&self.rss_end?) as i64 - field(&self.rss_start?) as i64)
    }
}

pub fn soak(live: &Live, period_ms: f64, soak_secs: u64) -> Soak {
    let last = live.health.keys().next_back().copied().filter(|&t| t >= live.first_tick);
    let range = live.first_tick..=last.unwrap_or(0);
    let ticks = last.map_or(0, |l| l - live.first_tick + 1);
    let in_soak: Vec<&Value> = live.health.range(range.clone()).map(|(_, h)| h).collect();
    let counter = |h: Option<&Value>, k: &str| h.and_then(|h| h["counters"][k].as_u64()).unwrap_or(0);
    let base = live.health.range(..live.first_tick).next_back().map(|(_, h)| h);
    let end = in_soak.last().copied();
    let delta = |k: &str| counter(end, k).saturating_sub(counter(base, k));
    let max_of = |k: &str| in_soak.iter().filter_map(|h| h["latency"][k].as_f64()).fold(f64::NAN, f64::max);
    let warm_up = (0.2 * soak_secs as f64).min(10.0);
    let (too_long, woke_late) = attribute_overruns(&in_soak, period_ms);
    Soak {
        secs: soak_secs as f64,
        period_ms,
        ticks,
        overruns: delta("overruns"),
        overrun_ticks: too_long + woke_late,
        overruns_tick_too_long: too_long,
        overruns_woke_late: woke_late,
        max_lateness_ms: max_of("lateness_ms"),
        max_tick_ms: max_of("tick_ms"),
        frame_drops: delta("frame_drops"),
        superseded: delta("frames_superseded"),
        failsafe_ticks: delta("failsafe_ticks"),
        health_missing: ticks - in_soak.len() as u64,
        controls_missing: ticks - live.controls.range(range).count() as u64,
        rss_start: live.rss.iter().find(|r| r.t_s >= warm_up).copied(),
        rss_end: live.rss.last().copied(),
        exit: live.exit.clone(),
    }
}

/// The ticks with reason deadline_overrun, split by cause: (the tick's own run was longer than
/// the period, it fit but started late). The daemon flags a tick whose end passed the next slot,
/// so a late wake-up with a short tick is the host's stall, not the networks'.
fn attribute_overruns(health: &[&Value], period_ms: f64) -> (u64, u64) {
    let overran = health.iter().filter(|h| h["reason"] == "deadline_overrun");
    let (mut too_long, mut woke_late) = (0, 0);
    for h in overran {
        if h["latency"]["tick_ms"].as_f64().is_some_and(|t| t > period_ms) {
            too_long += 1;
        } else {
            woke_late += 1;
        }
    }
    (too_long, woke_late)
}

pub fn soak_table(s: &Soak) -> Table {
    let rss = |r: Option<Rss>| {
        r.map_or("-".into(), |r| {
            format!("{} KiB at {:.0} s (private {}, shared memory {})", r.vm, r.t_s, r.anon, r.shmem)
        })
    };
    let growth = |f: fn(&Rss) -> u64| s.growth_kib(f).map_or("-".into(), |g| format!("{g:+}"));
    let rows: Vec<[String; 2]> = vec![
        ["duration".into(), format!("{:.0} s at period {:.1} ms", s.secs, s.period_ms)],
        ["ticks".into(), s.ticks.to_string()],
        ["deadline misses (counters.overruns)".into(), s.overruns.to_string()],
        ["ticks with reason deadline_overrun".into(), s.overrun_ticks.to_string()],
        [
            "... of which the tick ran longer than the period / started late (host stall)".into(),
            format!("{} / {}", s.overruns_tick_too_long, s.overruns_woke_late),
        ],
        ["max wake-up lateness (latency.lateness_ms)".into(), format!("{:.2} ms", s.max_lateness_ms)],
        [
            "max tick_ms vs period".into(),
            format!("{:.1} ms of {:.1} ms ({:.0} %)", s.max_tick_ms, s.period_ms, 100.0 * s.max_tick_ms / s.period_ms),
        ],
        ["frame drops (counters.frame_drops)".into(), s.frame_drops.to_string()],
        ["frames superseded".into(), s.superseded.to_string()],
        ["failsafe ticks".into(), s.failsafe_ticks.to_string()],
        ["health messages missing".into(), s.health_missing.to_string()],
        ["control messages missing".into(), s.controls_missing.to_string()],
        ["daemon VmRSS after warm-up".into(), rss(s.rss_start)],
        ["daemon VmRSS at end".into(), rss(s.rss_end)],
        [
            "VmRSS growth".into(),
            format!("{} KiB (private {}, shared memory {})", growth(|r| r.vm), growth(|r| r.anon), growth(|r| r.shmem)),
        ],
        ["exit after SIGTERM".into(), if s.exit.is_empty() { "-".into() } else { s.exit.clone() }],
    ];
    Table {
        title: "Soak at the configured rate".into(),
        header: vec!["figure".into(), "value".into()],
        rows: rows.into_iter().map(Vec::from).collect(),
        note: "counters are differences between the last health message before the soak and the last one in it".into(),
    }
}

pub fn soak_json(s: &Soak, live: &Live) -> Value {
    let rss = |r: &Rss| json!({"t_s": r.t_s, "vm_rss_kib": r.vm, "rss_anon_kib": r.anon, "rss_shmem_kib": r.shmem});
    json!({"secs": s.secs, "period_ms": s.period_ms, "ticks": s.ticks, "overruns": s.overruns,
        "overrun_ticks": s.overrun_ticks, "overruns_tick_too_long": s.overruns_tick_too_long,
        "overruns_woke_late": s.overruns_woke_late, "deadline_misses": s.deadline_misses(), "max_lateness_ms": s.max_lateness_ms,
        "max_tick_ms": s.max_tick_ms, "frame_drops": s.frame_drops, "frames_superseded": s.superseded,
        "failsafe_ticks": s.failsafe_ticks, "health_missing": s.health_missing, "controls_missing": s.controls_missing,
        "rss_start": s.rss_start.as_ref().map(rss), "rss_end": s.rss_end.as_ref().map(rss),
        "vm_rss_growth_kib": s.growth_kib(|r| r.vm), "rss_anon_growth_kib": s.growth_kib(|r| r.anon),
        "rss_shmem_growth_kib": s.growth_kib(|r| r.shmem), "exit": s.exit,
        "rss_samples": live.rss.iter().map(rss).collect::<Vec<_>>()})
}

/// latency_hist.svg: histograms of capture -> control received and of inference, per policy tick.
pub fn latency_hist(split: &[Stage]) -> String {
    let get = |key: &str| split.iter().find(|s| s.key == key).map(|s| s.ms.clone()).unwrap_or_default();
    let (total, inference) = (get("capture_to_control_received"), get("inference"));
    let all = total.iter().chain(&inference).copied().filter(|v| v.is_finite());
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let (lo, hi) = if lo < hi { (lo, hi) } else { (0.0, 1.0) };
    let (bt, bi) = (svg::histogram(&total, lo, hi, 40), svg::histogram(&inference, lo, hi, 40));
    svg::chart(
        "Per policy tick of the soak",
        "ms",
        "ticks",
        &[
            svg::Mark::Bars { label: "inference", color: "#1f77b4", bars: &bi },
            svg::Mark::Bars { label: "capture -> control received", color: "#d62728", bars: &bt },
        ],
    )
}

/// tick_latency.svg: tick_ms and capture -> control received over the soak, with the period.
pub fn tick_latency(live: &Live, period_ms: f64) -> String {
    let ticks = soak_ticks(live);
    let tick_ms: Vec<(f64, f64)> = ticks.iter().map(|t| (t.t_s, t.tick)).collect();
    let total: Vec<(f64, f64)> = ticks.iter().filter(|t| t.policy).filter_map(|t| Some((t.t_s, t.total?))).collect();
    svg::chart(
        "Per tick over the soak",
        "seconds since the soak start",
        "ms",
        &[
            svg::Mark::Line { label: "tick_ms", color: "#1f77b4", points: &tick_ms },
            svg::Mark::Line { label: "capture -> control received (policy ticks)", color: "#d62728", points: &total },
            svg::Mark::HLine { label: "period", color: "#2ca02c", y: period_ms },
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overruns_are_attributed_to_the_tick_or_to_a_late_wake_up() {
        let h = |reason: &str, tick_ms: f64, lateness_ms: f64| json!({"reason": reason, "latency": {"tick_ms": tick_ms, "lateness_ms": lateness_ms}});
        let ticks = [
            h("none", 40.0, 0.1),              // fits
            h("deadline_overrun", 61.0, 0.2),  // the tick alone is past a 50 ms period
            h("deadline_overrun", 30.0, 35.0), // 30 ms fits, but it woke 35 ms late
            h("deadline_overrun", 50.0, 9.0),  // exactly the period: fits, the lateness made it miss
        ];
        let refs: Vec<&Value> = ticks.iter().collect();
        assert_eq!(attribute_overruns(&refs, 50.0), (1, 2));
        assert_eq!(attribute_overruns(&refs[..1], 50.0), (0, 0));
    }
}
