//! Fuzz targets for the three parsers that take untrusted bytes: the camera frame header and
//! payload (from shared memory), the daemon config (TOML) and the model manifest (JSON).
//!
//! Why proptest and not cargo-fuzz: cargo-fuzz needs a nightly toolchain, and the build machines
//! (and CI) have only stable Rust. Each target draws inputs by mutating the seed corpus in
//! runtime/fuzz/corpus/<target>/ (bit flips, byte overwrites, inserts, deletes, truncation,
//! splices, edge-case numbers) plus structured values, and runs in batches until its time budget
//! is spent: `PPGEO_FUZZ_SECS` seconds per target (default 3; CI sets 60). Batch k uses seed k, so
//! a run is reproducible; a failure is shrunk by proptest and printed. The embedded default config
//! is always a seed too, so that corpus cannot fall behind the config format.
//!
//! Every target asserts "no panic" and, for accepted inputs, the invariants the rest of the
//! runtime relies on.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, RngAlgorithm, TestCaseError, TestRng, TestRunner};

use ppgeo_runtime::camera::header_from_bytes;
use ppgeo_runtime::camera::{frame_from, CameraHeader, MAGIC, VERSION};
use ppgeo_runtime::config::Config;
use ppgeo_runtime::preprocess::MAX_FRAME_SIDE;
use ppgeo_runtime::{Manifest, Preprocessor};

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let seeds: Vec<_> = files.iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert!(!seeds.is_empty(), "empty corpus {}", dir.display());
    seeds
}

#[derive(Clone, Debug)]
enum Mutation {
    FlipBit(usize, u8),
    Set(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Truncate(usize),
    Splice(usize, usize, usize), // copy [a, a+len) of the input over position b
    Number(usize, usize),        // replace the i-th run of digits with an edge-case number
}

/// Edge cases for integer and float fields: type limits, off-by-one around them, specials.
const NUMBERS: [&str; 14] = [
    "0",
    "1",
    "-1",
    "255",
    "65535",
    "2147483647",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "1e308",
    "-0.0",
    "nan",
    "inf",
];

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(i, b)| Mutation::FlipBit(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, v)| Mutation::Set(i, v)),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, v)| Mutation::Insert(i, v)),
        (any::<usize>(), 1usize..64).prop_map(|(i, n)| Mutation::Delete(i, n)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), any::<usize>(), 1usize..64).prop_map(|(a, b, n)| Mutation::Splice(a, b, n)),
        (any::<usize>(), 0..NUMBERS.len()).prop_map(|(i, k)| Mutation::Number(i, k)),
    ]
}

fn apply(mut data: Vec<u8>, muts: &[Mutation]) -> Vec<u8> {
    for m in muts {
        let n = data.len();
        if n == 0 {
            break;
        }
        match m {
            Mutation::FlipBit(i, b) => data[i % n] ^= 1 << b,
            Mutation::Set(i, v) => data[i % n] = *v,
            Mutation::Insert(i, v) => {
                let at = i % (n + 1);
                data.splice(at..at, v.iter().copied());
            }
            Mutation::Delete(i, k) => {
                let at = i % n;
                data.drain(at..(at + k).min(n));
            }
            Mutation::Truncate(i) => data.truncate(i % n),
            Mutation::Splice(a, b, k) => {
                let (a, b) = (a % n, b % n);
                let k = (*k).min(n - a).min(n - b);
                let chunk = data[a..a + k].to_vec();
                data[b..b + k].copy_from_slice(&chunk);
            }
            Mutation::Number(i, k) => {
                let runs: Vec<(usize, usize)> = digit_runs(&data);
                if !runs.is_empty() {
                    let (a, b) = runs[i % runs.len()];
                    data.splice(a..b, NUMBERS[*k].bytes());
                }
            }
        }
    }
    data
}

fn digit_runs(data: &[u8]) -> Vec<(usize, usize)> {
    let mut runs = vec![];
    let mut i = 0;
    while i < data.len() {
        if data[i].is_ascii_digit() {
            let start = i;
            while i < data.len() && (data[i].is_ascii_digit() || data[i] == b'.') {
                i += 1;
            }
            runs.push((start, i));
        } else {
            i += 1;
        }
    }
    runs
}

/// A seed from the corpus with 0..8 mutations.
fn mutated(seeds: Vec<Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    (0..seeds.len(), prop::collection::vec(mutation(), 0..8)).prop_map(move |(i, m)| apply(seeds[i].clone(), &m))
}

fn budget() -> Duration {
    let secs = std::env::var("PPGEO_FUZZ_SECS").ok().and_then(|s| s.parse::<f64>().ok()).unwrap_or(3.0);
    Duration::from_secs_f64(secs)
}

/// Run `check` on values of `strategy` in seeded batches of 256 until the budget is spent.
fn fuzz<S: Strategy>(name: &str, strategy: S, check: impl Fn(S::Value) -> Result<(), TestCaseError>)
where
    S::Value: std::fmt::Debug,
{
    let end = Instant::now() + budget();
    let mut cases = 0u64;
    let mut batch = 0u64;
    while batch == 0 || Instant::now() < end {
        let mut seed = [0u8; 32];
        seed[..8].copy_from_slice(&batch.to_le_bytes());
        seed[8..8 + name.len().min(24)].copy_from_slice(&name.as_bytes()[..name.len().min(24)]);
        let config = PtConfig { cases: 256, failure_persistence: None, ..PtConfig::default() };
        let mut runner = TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed));
        if let Err(e) = runner.run(&strategy, &check) {
            panic!("fuzz target {name}, batch {batch}: {e}");
        }
        cases += 256;
        batch += 1;
    }
    eprintln!("fuzz target {name}: {cases} cases in {batch} batches, no failure");
}

#[test]
fn fuzz_frame_header_and_payload() {
    // Header bytes from the mutated corpus, or structured near-valid headers; payload length near
    // what the header asks for, so both sides of every size check are reached.
    let from_corpus = mutated(corpus("frame_header")).prop_map(|mut b| {
        b.resize(40, 0);
        header_from_bytes(&b[..40].try_into().unwrap())
    });
    let structured = (
        prop_oneof![Just(MAGIC), any::<u32>()],
        prop_oneof![Just(VERSION), any::<u16>()],
        0u16..4,
        0u32..1400,
        0u32..800,
        0u32..4400,
    )
        .prop_map(|(magic, version, format, width, height, extra)| CameraHeader {
            magic,
            version,
            format,
            width,
            height,
            stride: width.saturating_mul(3).saturating_add(extra % 64),
            reserved: 0,
            sequence: 0,
            timestamp_ns: 0,
        });
    let headers = prop_oneof![from_corpus, structured];
    let pre = std::cell::RefCell::new(None::<Preprocessor>);
    fuzz("frame_header", (headers, -64i64..64), |(h, delta)| {
        let need = (h.stride as u64).saturating_mul(h.height as u64);
        let len = (need.min(4 << 20) as i64 + delta).max(0) as usize;
        let payload = vec![0x80u8; len];
        match frame_from(&h, &payload) {
            Err(_) => {}
            Ok(view) => {
                prop_assert_eq!(h.magic, MAGIC);
                prop_assert_eq!(h.version, VERSION);
                prop_assert!(h.width <= MAX_FRAME_SIDE && h.height <= MAX_FRAME_SIDE);
                prop_assert!(h.stride as u64 >= 3 * h.width as u64);
                prop_assert!(payload.len() as u64 >= need);
                // Every row the preprocessor may read is inside the payload, and it never panics.
                for y in [0, h.height.saturating_sub(1)] {
                    if y < h.height {
                        prop_assert_eq!(view.row(y).len(), 3 * h.width as usize);
                    }
                }
                let mut p = pre.borrow_mut();
                let p = p.get_or_insert_with(|| {
                    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/manifest/untrained.json");
                    let m = Manifest::parse(&std::fs::read_to_string(path).unwrap()).unwrap();
                    Preprocessor::new(&m.preprocessing)
                });
                let mut out = vec![0f32; p.output_len()];
                if p.run(&view, &mut out).is_ok() {
                    prop_assert!(out.iter().all(|v| (0.0..=1.0).contains(v)));
                }
            }
        }
        Ok(())
    });
}

#[test]
fn fuzz_config_parser() {
    // The embedded default is always a seed, so the corpus cannot fall behind the config format.
    let mut seeds = corpus("config");
    seeds.push(ppgeo_runtime::config::DEFAULT_TOML.as_bytes().to_vec());
    fuzz("config", mutated(seeds), |bytes| {
        let text = String::from_utf8_lossy(&bytes);
        match Config::parse(&text, "fuzz.toml") {
            Err(e) => prop_assert!(e.to_string().starts_with("fuzz.toml: "), "error does not name the source: {e}"),
            Ok(c) => {
                // Accepted configs are usable: a positive finite period, and they round-trip.
                prop_assert!(c.period_ns() > 0);
                let again = Config::parse(&toml::to_string(&c).unwrap(), "again.toml").unwrap();
                prop_assert_eq!(again, c);
            }
        }
        Ok(())
    });
}

#[test]
fn fuzz_manifest_parser() {
    fuzz("manifest", mutated(corpus("manifest")), |bytes| {
        let Ok(text) = std::str::from_utf8(&bytes) else { return Ok(()) };
        if let Ok(m) = Manifest::parse(text) {
            let (r, c) = (&m.preprocessing.resize, &m.preprocessing.crop);
            prop_assert!(c.left as u64 + c.width as u64 <= r.width as u64);
            prop_assert!(c.top as u64 + c.height as u64 <= r.height as u64);
            prop_assert_eq!((c.width, c.height), (m.input.width, m.input.height));
            for e in m.files.values() {
                prop_assert_eq!(e.sha256.len(), 64);
            }
        }
        Ok(())
    });
}
