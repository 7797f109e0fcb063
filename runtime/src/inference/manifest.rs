//! `models/manifest.json`, written by the export step: which files exist, their sha256, tensor
//! names and shapes, the preprocessing, and where the weights came from.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

pub const SUPPORTED_SCHEMA: u32 = 1;

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub schema: u32,
    pub untrained: bool,
    pub input: InputSpec,
    pub preprocessing: Preprocessing,
    pub files: BTreeMap<String, FileEntry>,
    #[serde(default)]
    pub commands: Vec<String>,
    /// The export's check of its int8 copies against fp32 on held-out frames, if it calibrated.
    #[serde(default)]
    pub int8: Option<Int8Check>,
    /// The accuracy bound every reduced-precision path must meet against fp32 (written once, by
    /// the export).
    #[serde(default)]
    pub accuracy_bound: Option<crate::accuracy::Bound>,
    #[serde(skip)]
    pub dir: PathBuf,
    /// sha256 of manifest.json (hex): it names the files by their hashes, so it names the release.
    #[serde(skip)]
    pub sha256: String,
}

/// What the export measured of int8 (onnxruntime's copies, same scales) against fp32.
#[derive(Debug, Clone, Deserialize)]
pub struct Int8Check {
    pub frames: Vec<String>,
    pub within_bound: bool,
    #[serde(default)]
    pub worst: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct InputSpec {
    pub height: u32,
    pub width: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Preprocessing {
    pub resize: Resize,
    pub crop: Crop,
}

/// The export's preprocessing, for unit tests: 320x180, then rows 10..170.
#[cfg(test)]
impl Preprocessing {
    pub(crate) fn ppgeo() -> Self {
        Preprocessing {
            resize: Resize { width: 320, height: 180 },
            crop: Crop { top: 10, left: 0, height: 160, width: 320 },
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Resize {
    pub width: u32,
    pub height: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Crop {
    pub top: u32,
    pub left: u32,
    pub height: u32,
    pub width: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct FileEntry {
    pub sha256: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    /// "fp32" for the networks; "int8" and "u8s8" for onnxruntime's quantised copies (the int8
    /// reference, and the int8 peer of the bench).
    #[serde(default = "fp32")]
    pub precision: String,
    pub weights: Weights,
    /// The int8 calibration of this fp32 network, if the export was given calibration frames.
    #[serde(default)]
    pub int8: Option<Int8Calibration>,
}

/// Static int8 quantisation measured at export on real frames: one symmetric per-tensor scale
/// for the input of each convolution (by ONNX node name). Weights are quantised per output
/// channel at load, from the fp32 file itself.
#[derive(Debug, Clone, Deserialize)]
pub struct Int8Calibration {
    /// onnxruntime's QDQ copy quantised with these same scales (the int8 reference).
    #[serde(default)]
    pub reference: Option<String>,
    /// Names of the frames the scales were measured on (held out of accuracy checks).
    pub calibration_frames: Vec<String>,
    pub activation_scales: BTreeMap<String, f32>,
    /// Convolutions the export kept in float because int8 there would leave the accuracy bound
    /// (they have no scale, so the int8 path computes them in float).
    #[serde(default)]
    pub float_convolutions: Vec<String>,
}

fn fp32() -> String {
    "fp32".into()
}

#[derive(Debug, Clone, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Weights {
    pub trained: bool,
    #[serde(default)]
    pub untrained_seed: Option<i64>,
    #[serde(default)]
    pub checkpoint_sha256: Option<String>,
}

/// Which outputs come from untrained (seeded random) weights, each judged by the networks it is
/// computed from: a trained policy exported beside an untrained PoseNet publishes trained
/// controls and an untrained lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Untrained {
    /// The visual encoder or the CILRS head.
    pub control: bool,
    /// The visual encoder or the waypoint planner.
    pub trajectory: bool,
    /// The visual encoder or the stage-2 motion head (ego motion every tick).
    pub motion_head: bool,
    /// PoseNet or DepthNet (the lane's ego motion, intrinsics and depth).
    pub lane: bool,
    /// Any network of the release.
    pub release: bool,
}

impl Manifest {
    /// What [`Untrained`] says of this release. A network the manifest does not list counts as
    /// untrained when anything in the release is.
    pub fn untrained_outputs(&self) -> Untrained {
        let any =
            |files: &[&str]| files.iter().any(|f| self.files.get(*f).map_or(self.untrained, |e| !e.weights.trained));
        Untrained {
            control: any(&["encoder.onnx", "cilrs.onnx"]),
            trajectory: any(&["encoder.onnx", "planner.onnx"]),
            motion_head: any(&["encoder.onnx", "motion.onnx"]),
            lane: any(&["pose.onnx", "depth.onnx"]),
            release: self.untrained,
        }
    }

    /// The networks with untrained weights, by file name (onnxruntime's quantised copies of them
    /// left out).
    pub fn untrained_files(&self) -> Vec<String> {
        self.files.iter().filter(|(_, e)| !e.weights.trained && e.precision == "fp32").map(|(f, _)| f.clone()).collect()
    }

    /// Whether the int8 path may be chosen by "auto": every convolution network has a
    /// calibration and the export found its int8 copies within the accuracy bound.
    pub fn int8_within_bound(&self) -> bool {
        let calibrated = ["encoder.onnx", "depth.onnx", "pose.onnx"]
            .iter()
            .all(|f| self.files.get(*f).is_some_and(|e| e.int8.is_some()));
        calibrated && self.int8.as_ref().is_some_and(|c| c.within_bound)
    }

    /// The accuracy bound of reduced precision; an export too old to write it is refused.
    pub fn accuracy_bound(&self) -> Result<crate::accuracy::Bound> {
        self.accuracy_bound.ok_or_else(|| Error::Manifest {
            path: self.dir.join("manifest.json"),
            msg: "no accuracy_bound (written by exports of this version)".into(),
        })
    }

    /// Parse `dir/manifest.json` and check it is internally consistent.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        let mut m = Self::parse(&text).map_err(|msg| Error::Manifest { path: path.clone(), msg })?;
        m.dir = dir.to_path_buf();
        m.sha256 = sha256_hex(text.as_bytes());
        Ok(m)
    }

    /// Parse and validate manifest text (no file access): the fuzzable half of `load`.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let m: Manifest = serde_json::from_str(text).map_err(|e| e.to_string())?;
        if m.schema != SUPPORTED_SCHEMA {
            return Err(format!("schema {} is not supported (this runtime reads schema {SUPPORTED_SCHEMA})", m.schema));
        }
        let (r, c) = (&m.preprocessing.resize, &m.preprocessing.crop);
        // u64: a hostile manifest must not wrap the sum past the check.
        if r.width == 0
            || r.height == 0
            || c.left as u64 + c.width as u64 > r.width as u64
            || c.top as u64 + c.height as u64 > r.height as u64
        {
            return Err(format!(
                "preprocessing: crop {}x{}+{}+{} does not fit the resize {}x{}",
                c.width, c.height, c.left, c.top, r.width, r.height
            ));
        }
        if (c.width, c.height) != (m.input.width, m.input.height) {
            return Err(format!(
                "preprocessing: crop {}x{} is not the network input {}x{}",
                c.width, c.height, m.input.width, m.input.height
            ));
        }
        for (file, e) in &m.files {
            if e.sha256.len() != 64 || !e.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(format!("files.{file}.sha256: not a sha256 hex digest"));
            }
            for t in e.inputs.iter().chain(&e.outputs) {
                if t.dtype != "f32" {
                    return Err(format!(
                        "files.{file}: tensor {} has dtype {}, only f32 is supported",
                        t.name, t.dtype
                    ));
                }
                if t.shape.is_empty()
                    || t.shape.contains(&0)
                    || t.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).is_none_or(|n| n > 1 << 26)
                {
                    return Err(format!("files.{file}: tensor {} has an unusable shape {:?}", t.name, t.shape));
                }
            }
        }
        Ok(m)
    }

    /// The release's short name: the first 16 hex digits of the manifest's sha256.
    pub fn release_id(&self) -> &str {
        &self.sha256[..self.sha256.len().min(16)]
    }

    pub fn entry(&self, file: &str) -> Result<&FileEntry> {
        self.files.get(file).ok_or_else(|| Error::NotInManifest { file: file.to_string() })
    }

    /// Check every file the manifest names (the int8 reference copies too, which the daemon does
    /// not load): present, and its sha256 as recorded.
    pub fn verify_files(&self) -> Result<()> {
        for file in self.files.keys() {
            self.read_verified(file)?;
        }
        Ok(())
    }

    /// Read a model file named by the manifest and check its sha256 before anything parses it.
    pub fn read_verified(&self, file: &str) -> Result<Vec<u8>> {
        let entry = self.entry(file)?;
        let path = self.dir.join(file);
        if !path.is_file() {
            return Err(Error::MissingModelFile { file: file.to_string(), path });
        }
        let bytes = std::fs::read(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        let actual = sha256_hex(&bytes);
        if !actual.eq_ignore_ascii_case(&entry.sha256) {
            return Err(Error::HashMismatch { file: file.to_string(), expected: entry.sha256.clone(), actual });
        }
        Ok(bytes)
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"{"schema":1,"untrained":true,"input":{"height":160,"width":320},
      "preprocessing":{"resize":{"width":320,"height":180},"crop":{"top":10,"left":0,"height":160,"width":320}},
      "files":{}}"#;

    #[test]
    fn minimal_manifest_parses() {
        let m = Manifest::parse(MINIMAL).unwrap();
        assert_eq!(m.preprocessing.crop.top, 10);
    }

    #[test]
    fn crop_outside_resize_is_rejected() {
        let bad = MINIMAL.replace(r#""top":10"#, r#""top":30"#);
        assert!(Manifest::parse(&bad).unwrap_err().contains("does not fit"));
    }

    #[test]
    fn unknown_schema_is_rejected() {
        let bad = MINIMAL.replace(r#""schema":1"#, r#""schema":7"#);
        assert!(Manifest::parse(&bad).unwrap_err().contains("schema 7"));
    }

    /// A release of `files` (name, trained), as the export writes its entries.
    fn release(files: &[(&str, bool)]) -> Manifest {
        let entries: Vec<String> = files
            .iter()
            .map(|(f, trained)| {
                format!(
                    r#""{f}":{{"sha256":"{}","inputs":[],"outputs":[],"weights":{{"trained":{trained}}}}}"#,
                    "0".repeat(64)
                )
            })
            .collect();
        let any_untrained = files.iter().any(|(_, t)| !t);
        let text = MINIMAL
            .replace(r#""untrained":true"#, &format!(r#""untrained":{any_untrained}"#))
            .replace(r#""files":{}"#, &format!(r#""files":{{{}}}"#, entries.join(",")));
        Manifest::parse(&text).unwrap()
    }

    #[test]
    fn each_output_is_untrained_only_through_its_own_networks() {
        // A trained policy exported without stage-1 weights: the lane and the motion head are
        // seeded random, the controls and waypoints are not.
        let policy_only = release(&[
            ("encoder.onnx", true),
            ("cilrs.onnx", true),
            ("planner.onnx", true),
            ("motion.onnx", false),
            ("depth.onnx", false),
            ("pose.onnx", false),
        ]);
        let u = policy_only.untrained_outputs();
        assert_eq!(u, Untrained { control: false, trajectory: false, motion_head: true, lane: true, release: true });
        assert_eq!(policy_only.untrained_files(), ["depth.onnx", "motion.onnx", "pose.onnx"]);
        // An untrained encoder spoils everything computed from it.
        let random_encoder =
            release(&[("encoder.onnx", false), ("cilrs.onnx", true), ("depth.onnx", true), ("pose.onnx", true)]);
        let u = random_encoder.untrained_outputs();
        assert!(u.control && u.trajectory && u.motion_head && u.release && !u.lane);
        // Every network trained: nothing is marked.
        let trained = release(&[
            ("encoder.onnx", true),
            ("cilrs.onnx", true),
            ("planner.onnx", true),
            ("motion.onnx", true),
            ("depth.onnx", true),
            ("pose.onnx", true),
        ]);
        assert_eq!(trained.untrained_outputs(), Untrained::default());
        assert!(trained.untrained_files().is_empty());
    }

    #[test]
    fn sha256_of_known_text() {
        // Independent value: `printf abc | sha256sum`.
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }
}
