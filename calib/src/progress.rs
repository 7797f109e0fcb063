//! A progress line on stderr: redrawn in place on a terminal, every 10 % otherwise (logs).

use std::io::{IsTerminal, Write};

pub struct Progress {
    what: &'static str,
    total: usize,
    done: usize,
    tty: bool,
}

impl Progress {
    pub fn new(what: &'static str, total: usize) -> Self {
        Progress { what, total, done: 0, tty: std::io::stderr().is_terminal() }
    }

    pub fn step(&mut self) {
        self.done += 1;
        let (d, t) = (self.done, self.total.max(1));
        if self.tty {
            let filled = d * 30 / t;
            eprint!("\r{} [{}{}] {d}/{t}", self.what, "=".repeat(filled), " ".repeat(30 - filled.min(30)));
            if d >= t {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else if d * 10 / t != (d - 1) * 10 / t || d == t {
            eprintln!("{}: {d}/{t}", self.what);
        }
    }
}
