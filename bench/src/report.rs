//! The bench's output forms: tables (aligned text for stdout, Markdown for report.md), number
//! formatting, the machine description, and writing the report folder.

use std::path::Path;

use serde_json::{json, Value};

use crate::stats;

pub struct Table {
    pub title: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
    pub note: String,
}

impl Table {
    /// Aligned columns: the first left, the others right.
    pub fn text(&self) -> String {
        let widths: Vec<usize> = (0..self.header.len())
            .map(|c| std::iter::once(&self.header).chain(&self.rows).map(|r| r[c].len()).max().unwrap_or(0))
            .collect();
        let line = |r: &[String]| {
            let cells: Vec<String> = r
                .iter()
                .zip(&widths)
                .enumerate()
                .map(|(c, (s, w))| if c == 0 { format!("{s:<w$}") } else { format!("{s:>w$}") })
                .collect();
            cells.join("  ") + "\n"
        };
        let mut s = format!("\n{}\n{}", self.title, line(&self.header));
        self.rows.iter().for_each(|r| s += &line(r));
        if !self.note.is_empty() {
            s += &format!("({})\n", self.note);
        }
        s
    }

    pub fn markdown(&self) -> String {
        let line = |r: &[String]| format!("| {} |\n", r.join(" | "));
        let align: Vec<String> =
            (0..self.header.len()).map(|c| if c == 0 { "---".into() } else { "---:".into() }).collect();
        let mut s = format!("### {}\n\n{}{}", self.title, line(&self.header), line(&align));
        self.rows.iter().for_each(|r| s += &line(r));
        if !self.note.is_empty() {
            s += &format!("\n{}\n", self.note);
        }
        s + "\n"
    }
}

/// Milliseconds with two decimals ("-" when not a number).
pub fn ms(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "-".into()
    }
}

/// A table row: name, n, then median, p99 and max of `v` times `scale` with `decimals` decimals.
pub fn stats_row(name: &str, v: &[f64], scale: f64, decimals: usize) -> Vec<String> {
    match stats(v) {
        Some(s) => {
            let mut r = vec![name.to_string(), s.n.to_string()];
            r.extend([s.median, s.p99, s.max].map(|x| format!("{:.decimals$}", x * scale)));
            r
        }
        None => vec![name.to_string(), "0".into(), "-".into(), "-".into(), "-".into()],
    }
}

fn first_value(path: &str, key: &str) -> String {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with(key)).and_then(|l| l.split(':').nth(1)).map(|v| v.trim().to_string())
        })
        .unwrap_or_default()
}

/// CPU model, CPU count, MemTotal and kernel release.
pub fn machine() -> Value {
    let mem_kib: u64 = first_value("/proc/meminfo", "MemTotal").trim_end_matches("kB").trim().parse().unwrap_or(0);
    json!({
        "cpu": first_value("/proc/cpuinfo", "model name"),
        "nproc": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "mem_total_kib": mem_kib,
        "kernel": std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default().trim(),
        "isa": ppgeo_runtime::isa::features(),
        "isa_cap": std::env::var("PPGEO_ISA").ok().filter(|v| !v.is_empty()),
    })
}

/// Write `files` (name, contents) into `dir`.
pub fn write(dir: &Path, files: &[(&str, String)]) -> Result<(), String> {
    for (name, text) in files {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(())
}
