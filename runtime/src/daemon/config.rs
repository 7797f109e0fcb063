//! Daemon configuration: TOML with every field known (`deny_unknown_fields`), the embedded default
//! from config/default.toml, and validation whose errors name the field.

use serde::{Deserialize, Serialize};

use crate::fastconv::ConvPath;
use crate::manifest::Manifest;
use crate::model::{Compute, Threads};

pub const DEFAULT_TOML: &str = include_str!("../../../config/default.toml");

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub models: ModelsConfig,
    pub camera: CameraConfig,
    pub vehicle: VehicleConfig,
    #[serde(rename = "loop")]
    pub rate: LoopConfig,
    pub zenoh: ZenohConfig,
    pub perception: PerceptionConfig,
    pub failsafe: FailsafeConfig,
    /// Absent in older config files: ROS 2 output off.
    #[serde(default)]
    pub ros2: Ros2Config,
}

/// ROS 2 (rmw_zenoh) twins of the outputs, on the same zenoh session (docs/ros2.md).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Ros2Config {
    pub enabled: bool,
    pub domain_id: u32,
    pub namespace: String,
    pub node_name: String,
    pub frame_id: String,
    pub control_topic: String,
    pub autoware_control_topic: String,
    pub max_steering_angle_rad: f32,
    pub trajectory_topic: String,
    pub ego_motion_topic: String,
    pub motion_interval_s: f32,
    pub health_topic: String,
    pub velocity_topic: String,
    pub command_topic: String,
}

impl Default for Ros2Config {
    /// The embedded default's section (off).
    fn default() -> Self {
        Config::embedded_default().ros2
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelsConfig {
    pub dir: String,
    pub threads: usize,
    pub conv: String,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub service: String,
    pub iceoryx_prefix: String,
    pub max_frame_age_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleConfig {
    pub max_state_age_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    pub rate_hz: f64,
    pub lane_every: u32,
    pub policy_cpu: i32,
    pub lane_cpu: i32,
    pub realtime_priority: i32,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohConfig {
    pub prefix: String,
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub config_file: String,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    pub calibration_file: String,
    pub photometric_every: u32,
    pub max_photometric_error: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FailsafeConfig {
    pub steer: f32,
    pub throttle: f32,
    pub brake: f32,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{source_name}: {msg}")]
    Parse { source_name: String, msg: String },
    #[error("{source_name}: {field}: {msg}")]
    Invalid { source_name: String, field: &'static str, msg: String },
}

impl Config {
    pub fn embedded_default() -> Self {
        Self::parse(DEFAULT_TOML, "embedded default config").expect("config/default.toml is valid")
    }

    pub fn load(path: &std::path::Path) -> Result<Self, ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::Parse { source_name: name.clone(), msg: format!("cannot read: {e}") })?;
        Self::parse(&text, &name)
    }

    /// The config as the tools take it: the file given (else the embedded default), with the
    /// models folder overridden when one is given.
    pub fn resolve(file: Option<&std::path::Path>, models: Option<&std::path::Path>) -> Result<Self, ConfigError> {
        let mut c = match file {
            Some(p) => Self::load(p)?,
            None => Self::embedded_default(),
        };
        if let Some(m) = models {
            c.models.dir = m.display().to_string();
        }
        Ok(c)
    }

    /// Parse and validate; `source_name` names the file in errors.
    pub fn parse(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let c: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            source_name: source_name.into(),
            msg: e.to_string().trim_end().replace('\n', " "),
        })?;
        c.validate().map_err(|(field, msg)| ConfigError::Invalid { source_name: source_name.into(), field, msg })?;
        Ok(c)
    }

    fn validate(&self) -> Result<(), (&'static str, String)> {
        let r = &self.rate;
        if !(r.rate_hz.is_finite() && r.rate_hz > 0.0 && r.rate_hz <= 1000.0) {
            return Err(("loop.rate_hz", format!("{} is not in (0, 1000]", r.rate_hz)));
        }
        if !(1..=64).contains(&self.models.threads) {
            return Err(("models.threads", format!("{} is not in 1..=64", self.models.threads)));
        }
        if self.models.conv != "auto" && ConvPath::from_name(&self.models.conv).is_none() {
            return Err(("models.conv", format!("{:?} is not one of auto, int8, bf16, fp32, tract", self.models.conv)));
        }
        if self.models.dir.is_empty() {
            return Err(("models.dir", "must not be empty".into()));
        }
        if self.camera.max_frame_age_ms == 0 || self.camera.max_frame_age_ms > 60_000 {
            return Err(("camera.max_frame_age_ms", format!("{} is not in 1..=60000", self.camera.max_frame_age_ms)));
        }
        if self.vehicle.max_state_age_ms == 0 || self.vehicle.max_state_age_ms > 60_000 {
            return Err(("vehicle.max_state_age_ms", format!("{} is not in 1..=60000", self.vehicle.max_state_age_ms)));
        }
        if self.camera.service.is_empty() || self.camera.service.len() > 200 {
            return Err(("camera.service", "must be 1..=200 characters".into()));
        }
        if self.camera.iceoryx_prefix.is_empty()
            || !self.camera.iceoryx_prefix.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return Err(("camera.iceoryx_prefix", "must be non-empty [A-Za-z0-9_-]".into()));
        }
        if self.zenoh.prefix.is_empty()
            || self.zenoh.prefix.contains(['*', '$', '?', '#'])
            || self.zenoh.prefix.ends_with('/')
        {
            return Err(("zenoh.prefix", format!("{:?} is not a plain key expression prefix", self.zenoh.prefix)));
        }
        if !matches!(self.zenoh.mode.as_str(), "peer" | "client" | "router") {
            return Err(("zenoh.mode", format!("{:?} is not one of peer, client, router", self.zenoh.mode)));
        }
        for e in self.zenoh.listen.iter().chain(&self.zenoh.connect) {
            if !e.contains('/') {
                return Err(("zenoh.listen/connect", format!("{e:?} is not a zenoh endpoint like tcp/127.0.0.1:7447")));
            }
        }
        if !(-1..=1023).contains(&r.policy_cpu) || !(-1..=1023).contains(&r.lane_cpu) {
            return Err(("loop.policy_cpu/lane_cpu", "must be -1 or a CPU index".into()));
        }
        if !(0..=99).contains(&r.realtime_priority) {
            return Err(("loop.realtime_priority", format!("{} is not in 0..=99", r.realtime_priority)));
        }
        let p = &self.perception;
        if !(p.max_photometric_error.is_finite() && p.max_photometric_error > 0.0 && p.max_photometric_error <= 1.0) {
            return Err(("perception.max_photometric_error", format!("{} is not in (0, 1]", p.max_photometric_error)));
        }
        if p.photometric_every > 10_000 {
            return Err(("perception.photometric_every", format!("{} is not in 0..=10000", p.photometric_every)));
        }
        let f = &self.failsafe;
        if !(f.steer.is_finite() && (-1.0..=1.0).contains(&f.steer)) {
            return Err(("failsafe.steer", format!("{} is not in [-1, 1]", f.steer)));
        }
        if !(f.throttle.is_finite() && (0.0..=1.0).contains(&f.throttle)) {
            return Err(("failsafe.throttle", format!("{} is not in [0, 1]", f.throttle)));
        }
        if !(f.brake.is_finite() && (0.0..=1.0).contains(&f.brake)) {
            return Err(("failsafe.brake", format!("{} is not in [0, 1]", f.brake)));
        }
        if f.throttle > 0.0 && f.brake > 0.0 {
            return Err(("failsafe", "throttle and brake cannot both be positive".into()));
        }
        self.ros2.validate()
    }

    /// The compute path for the networks of `manifest`: `models.conv` resolved for this CPU and
    /// these models. "auto" is the fastest path within the accuracy bound: int8 where the export
    /// calibrated it and found it within the bound (manifest `int8`) and the CPU has an int8
    /// kernel (AMX, VNNI, or ours on AVX-512 BW / AVX2), else bf16 on AMX, else fp32, else
    /// tract's own. A named path this CPU (or, for int8, the manifest) lacks falls back to the
    /// next slower one, with a warning.
    pub fn compute(&self, threads: usize, manifest: &Manifest) -> Compute {
        let order = [ConvPath::Int8, ConvPath::Bf16, ConvPath::Fp32, ConvPath::Tract];
        let auto = self.models.conv == "auto";
        let want = ConvPath::from_name(&self.models.conv).unwrap_or(ConvPath::Int8);
        let start = order.iter().position(|&p| p == want).unwrap_or(0);
        let usable = |p: ConvPath| {
            p.available()
                && (p != ConvPath::Int8
                    || (auto && manifest.int8_within_bound())
                    || (!auto && manifest.files.values().any(|e| e.int8.is_some())))
        };
        let conv = order[start..].iter().copied().find(|&p| usable(p)).unwrap_or(ConvPath::Tract);
        if conv == ConvPath::Int8 && !auto && !manifest.int8_within_bound() {
            log::warn!(
                "models.conv = \"int8\": the manifest's int8 check is not within the accuracy bound (or is missing); \
                        running int8 as configured, \"auto\" would not"
            );
        }
        if conv != want && !auto {
            log::warn!(
                "models.conv = {:?} is not available here (CPU without the kernels, or int8 without a calibration \
                        in the manifest: export with --calibration-frames): using {conv:?}",
                self.models.conv
            );
        }
        Compute { threads: Threads(threads), conv }
    }

    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate.rate_hz).round() as u64
    }
}

impl Ros2Config {
    fn validate(&self) -> Result<(), (&'static str, String)> {
        // ROS 2 names: [A-Za-z0-9_] tokens separated by '/', not starting with a digit.
        let name_ok = |s: &str, absolute_only: bool| {
            let body = s.strip_prefix('/').unwrap_or(s);
            (!absolute_only || s.starts_with('/'))
                && (body.is_empty() && absolute_only
                    || body.split('/').all(|t| {
                        !t.is_empty()
                            && !t.starts_with(|c: char| c.is_ascii_digit())
                            && t.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_')
                    }))
        };
        if self.domain_id > 232 {
            return Err(("ros2.domain_id", format!("{} is not in 0..=232", self.domain_id)));
        }
        if !name_ok(&self.namespace, true) {
            return Err((
                "ros2.namespace",
                format!("{:?} is not an absolute ROS name like /ppgeo (or /)", self.namespace),
            ));
        }
        if self.node_name.contains('/') || !name_ok(&self.node_name, false) {
            return Err((
                "ros2.node_name",
                format!("{:?} is not a ROS node name ([A-Za-z_][A-Za-z0-9_]*)", self.node_name),
            ));
        }
        if self.frame_id.is_empty() || self.frame_id.len() > 64 {
            return Err(("ros2.frame_id", "must be 1..=64 characters".into()));
        }
        for (field, topic) in [
            ("ros2.control_topic", &self.control_topic),
            ("ros2.trajectory_topic", &self.trajectory_topic),
            ("ros2.ego_motion_topic", &self.ego_motion_topic),
            ("ros2.health_topic", &self.health_topic),
            ("ros2.autoware_control_topic", &self.autoware_control_topic),
            ("ros2.velocity_topic", &self.velocity_topic),
            ("ros2.command_topic", &self.command_topic),
        ] {
            if !name_ok(topic, false) {
                return Err((field, format!("{topic:?} is not a ROS topic name")));
            }
        }
        if !(self.max_steering_angle_rad.is_finite()
            && self.max_steering_angle_rad > 0.0
            && self.max_steering_angle_rad < 1.6)
        {
            return Err(("ros2.max_steering_angle_rad", format!("{} is not in (0, 1.6)", self.max_steering_angle_rad)));
        }
        if !(self.motion_interval_s.is_finite() && self.motion_interval_s > 0.0 && self.motion_interval_s <= 10.0) {
            return Err(("ros2.motion_interval_s", format!("{} is not in (0, 10]", self.motion_interval_s)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A manifest with the three convolution networks, calibrated or not, and the export's check.
    fn manifest(calibrated: bool, within_bound: Option<bool>) -> Manifest {
        let int8 =
            if calibrated { r#", "int8": {"calibration_frames": ["a"], "activation_scales": {"c": 0.1}}"# } else { "" };
        let file = |name: &str| {
            format!(
                r#""{name}": {{"sha256": "{}", "inputs": [], "outputs": [], "weights": {{"trained": false}}{int8}}}"#,
                "0".repeat(64)
            )
        };
        let check =
            within_bound.map_or(String::new(), |w| format!(r#", "int8": {{"frames": ["b"], "within_bound": {w}}}"#));
        Manifest::parse(&format!(r#"{{"schema": 1, "untrained": true, "input": {{"height": 160, "width": 320}},
            "preprocessing": {{"resize": {{"width": 320, "height": 180}}, "crop": {{"top": 10, "left": 0, "height": 160, "width": 320}}}},
            "files": {{{}, {}, {}}}{check}}}"#, file("encoder.onnx"), file("depth.onnx"), file("pose.onnx"))).unwrap()
    }

    #[test]
    fn auto_takes_int8_only_when_the_export_found_it_within_the_bound() {
        let c = Config::embedded_default();
        let float = [ConvPath::Bf16, ConvPath::Fp32, ConvPath::Tract].into_iter().find(|p| p.available()).unwrap();
        let best = if ConvPath::Int8.available() { ConvPath::Int8 } else { float };
        let named_int8 = best;
        assert_eq!(c.compute(1, &manifest(true, Some(true))).conv, best);
        assert_eq!(c.compute(1, &manifest(true, Some(false))).conv, float);
        assert_eq!(c.compute(1, &manifest(true, None)).conv, float);
        assert_eq!(c.compute(1, &manifest(false, None)).conv, float);
        // Named explicitly, int8 runs wherever a calibration exists (with a warning if unchecked).
        let mut named = c.clone();
        named.models.conv = "int8".into();
        assert_eq!(named.compute(1, &manifest(true, Some(false))).conv, named_int8);
        assert_eq!(named.compute(1, &manifest(false, None)).conv, float);
    }

    #[test]
    fn embedded_default_is_valid() {
        let c = Config::embedded_default();
        assert_eq!(c.camera.service, "ppgeo/camera/front");
        assert_eq!(c.zenoh.prefix, "ppgeo/ego");
        assert_eq!(c.failsafe.brake, 1.0);
    }

    fn with(key: &str, value: &str) -> String {
        // Replace one `key = ...` line of the default.
        DEFAULT_TOML
            .lines()
            .map(|l| if l.starts_with(&format!("{key} =")) { format!("{key} = {value}") } else { l.to_string() })
            .collect::<Vec<_>>()
            .join("\n")
    }

    #[test]
    fn errors_name_the_field() {
        for (key, value, field) in [
            ("rate_hz", "0.0", "loop.rate_hz"),
            ("rate_hz", "nan", "loop.rate_hz"),
            ("threads", "0", "models.threads"),
            ("max_frame_age_ms", "0", "camera.max_frame_age_ms"),
            ("prefix", "\"a/*\"", "zenoh.prefix"),
            ("brake", "2.0", "failsafe.brake"),
            ("mode", "\"bogus\"", "zenoh.mode"),
            ("realtime_priority", "120", "loop.realtime_priority"),
            ("max_photometric_error", "0.0", "perception.max_photometric_error"),
            ("conv", "\"int4\"", "models.conv"),
        ] {
            let err = Config::parse(&with(key, value), "test.toml").unwrap_err().to_string();
            assert!(err.contains(field), "{key}={value}: {err}");
        }
    }

    #[test]
    fn unknown_and_mistyped_keys_are_errors() {
        let err = Config::parse(&format!("{DEFAULT_TOML}\n[extra]\nx = 1\n"), "t.toml").unwrap_err().to_string();
        assert!(err.contains("extra"), "{err}");
        let err = Config::parse(&with("rate_hz", "\"fast\""), "t.toml").unwrap_err().to_string();
        assert!(err.contains("rate_hz"), "{err}");
        let err = Config::parse(&DEFAULT_TOML.replace("threads = 1\n", ""), "t.toml").unwrap_err().to_string();
        assert!(err.contains("threads"), "{err}");
    }
}
