//! Network outputs decoded into plain, fixed-size data. A value that is not finite or outside its
//! physical range becomes a `DecodeError` and is never passed on.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::geometry::{transformation_from_parameters, Intrinsics};

pub const NUM_WAYPOINTS: usize = 6;
pub const WAYPOINT_DT_S: f32 = 0.5;

/// CILRS navigation command, in the order of the one-hot input and the branches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Command {
    Left = 0,
    Right = 1,
    Straight = 2,
    #[default]
    LaneFollow = 3,
}

impl Command {
    pub const ALL: [Command; 4] = [Command::Left, Command::Right, Command::Straight, Command::LaneFollow];

    /// From the names used by the manifest and the vehicle-state messages.
    pub fn from_name(name: &str) -> Option<Command> {
        match name.to_ascii_uppercase().as_str() {
            "LEFT" => Some(Command::Left),
            "RIGHT" => Some(Command::Right),
            "STRAIGHT" => Some(Command::Straight),
            "LANEFOLLOW" | "LANE_FOLLOW" => Some(Command::LaneFollow),
            _ => None,
        }
    }

    pub fn one_hot(self) -> [f32; 4] {
        let mut v = [0.0; 4];
        v[self as usize] = 1.0;
        v
    }
}

/// Why an output was refused.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error, Serialize)]
pub enum DecodeError {
    #[error("{output}[{index}] is not finite")]
    NonFinite { output: &'static str, index: usize },
    #[error("{output}[{index}] = {value} is outside [{min}, {max}]")]
    OutOfRange { output: &'static str, index: usize, value: f32, min: f32, max: f32 },
}

fn check(output: &'static str, values: &[f32], min: f32, max: f32) -> Result<(), DecodeError> {
    for (index, &value) in values.iter().enumerate() {
        if !value.is_finite() {
            return Err(DecodeError::NonFinite { output, index });
        }
        if value < min || value > max {
            return Err(DecodeError::OutOfRange { output, index, value, min, max });
        }
    }
    Ok(())
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Control {
    /// [-1, 1], left negative as in CARLA: steer = 2 * o0 - 1.
    pub steer: f32,
    pub throttle: f32,
    pub brake: f32,
    /// CILRS speed head, m/s.
    pub pred_speed: f32,
    pub command: Command,
}

/// Plausible speeds for the speed head, m/s (a car, forwards or slowly backwards).
pub const SPEED_RANGE: (f32, f32) = (-20.0, 100.0);

pub fn decode_control(control: &[f32], pred_speed: &[f32], command: Command) -> Result<Control, DecodeError> {
    check("control", control, 0.0, 1.0)?;
    check("pred_speed", pred_speed, SPEED_RANGE.0, SPEED_RANGE.1)?;
    Ok(Control {
        steer: 2.0 * control[0] - 1.0,
        throttle: control[1],
        brake: control[2],
        pred_speed: pred_speed[0],
        command,
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Trajectory {
    /// Ego frame: x forward, y left, metres; point i is at (i + 1) * 0.5 s.
    pub waypoints: [[f32; 2]; NUM_WAYPOINTS],
}

/// Waypoints further than this in 3 s are not a car's.
pub const MAX_WAYPOINT_M: f32 = 200.0;

pub fn decode_trajectory(waypoints: &[f32]) -> Result<Trajectory, DecodeError> {
    check("waypoints", waypoints, -MAX_WAYPOINT_M, MAX_WAYPOINT_M)?;
    let mut t = Trajectory { waypoints: [[0.0; 2]; NUM_WAYPOINTS] };
    for (i, w) in t.waypoints.iter_mut().enumerate() {
        *w = [waypoints[2 * i], waypoints[2 * i + 1]];
    }
    Ok(t)
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum MotionSource {
    /// Stage-2 motion head on the single-frame visual encoder (every tick).
    MotionHead,
    /// PoseNet over [previous, current] (the slower lane).
    PoseNet,
}

/// Ego-motion to the next frame (motion head) or from the previous frame (PoseNet), as monodepth2's
/// `transformation_from_parameters` of the first predicted frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EgoMotion {
    pub source: MotionSource,
    pub axisangle: [f32; 3],
    pub translation: [f32; 3],
    /// Row-major 4x4.
    pub matrix: [[f32; 4]; 4],
}

/// One frame apart at <= 30 Hz: no more than ~57 degrees of rotation, 20 m of translation.
pub const MAX_ANGLE_RAD: f32 = 1.0;
pub const MAX_TRANSLATION_M: f32 = 20.0;

pub fn decode_motion(axisangle: &[f32], translation: &[f32], source: MotionSource) -> Result<EgoMotion, DecodeError> {
    // Outputs are [1, 2, 3]: frame 0 of the two predicted is the transform used by PPGeo.
    check("axisangle", &axisangle[..3], -MAX_ANGLE_RAD, MAX_ANGLE_RAD)?;
    check("translation", &translation[..3], -MAX_TRANSLATION_M, MAX_TRANSLATION_M)?;
    let aa = Vector3::new(axisangle[0], axisangle[1], axisangle[2]);
    let t = Vector3::new(translation[0], translation[1], translation[2]);
    if aa.norm() > MAX_ANGLE_RAD {
        return Err(DecodeError::OutOfRange {
            output: "axisangle",
            index: 0,
            value: aa.norm(),
            min: 0.0,
            max: MAX_ANGLE_RAD,
        });
    }
    let m = transformation_from_parameters(aa, t, false);
    let mut matrix = [[0.0; 4]; 4];
    for (r, row) in matrix.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    Ok(EgoMotion { source, axisangle: [aa.x, aa.y, aa.z], translation: [t.x, t.y, t.z], matrix })
}

/// PoseNet's intrinsics heads at the network input resolution.
pub fn decode_intrinsics(focal: &[f32], offset: &[f32], width: u32, height: u32) -> Result<Intrinsics, DecodeError> {
    check("focal", focal, 1e-3, 100.0)?;
    check("offset", offset, 0.0, 1.0)?;
    Ok(Intrinsics::from_heads([focal[0], focal[1]], [offset[0], offset[1]], width, height))
}

/// A few numbers that describe a depth map (metres), for health and logs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DepthSummary {
    pub min: f32,
    pub mean: f32,
    pub max: f32,
    /// Mean over the central 10 % of the image: the distance ahead.
    pub centre: f32,
}

pub fn summarise_depth(depth: &[f32], width: usize, height: usize) -> Result<DepthSummary, DecodeError> {
    check("depth", depth, crate::geometry::MIN_DEPTH * 0.999, crate::geometry::MAX_DEPTH * 1.001)?;
    let (mut min, mut max, mut sum) = (f32::INFINITY, 0.0f32, 0.0f64);
    for &d in depth {
        min = min.min(d);
        max = max.max(d);
        sum += d as f64;
    }
    let (cw, ch) = (width / 10, height / 10);
    let (x0, y0) = ((width - cw) / 2, (height - ch) / 2);
    let mut csum = 0.0f64;
    for y in y0..y0 + ch {
        for x in x0..x0 + cw {
            csum += depth[y * width + x] as f64;
        }
    }
    Ok(DepthSummary {
        min,
        max,
        mean: (sum / depth.len() as f64) as f32,
        centre: (csum / (cw * ch).max(1) as f64) as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_maps_steer_and_rejects_nan() {
        let c = decode_control(&[0.25, 0.5, 0.1], &[3.0], Command::Left).unwrap();
        assert_eq!((c.steer, c.throttle, c.brake, c.pred_speed), (-0.5, 0.5, 0.1, 3.0));
        assert_eq!(
            decode_control(&[f32::NAN, 0.5, 0.1], &[3.0], Command::Left).unwrap_err(),
            DecodeError::NonFinite { output: "control", index: 0 }
        );
        assert!(matches!(
            decode_control(&[0.5, 1.5, 0.1], &[3.0], Command::Left),
            Err(DecodeError::OutOfRange { index: 1, .. })
        ));
    }

    #[test]
    fn one_hot_order_is_left_right_straight_follow() {
        assert_eq!(Command::Straight.one_hot(), [0.0, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn trajectory_and_motion_ranges() {
        let wp: Vec<f32> = (0..12).map(|i| i as f32).collect();
        assert_eq!(decode_trajectory(&wp).unwrap().waypoints[5], [10.0, 11.0]);
        assert!(decode_trajectory(&[f32::INFINITY; 12]).is_err());
        let m = decode_motion(&[0.0; 6], &[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], MotionSource::MotionHead).unwrap();
        assert_eq!(m.matrix[2][3], 1.0);
        assert!(decode_motion(&[3.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[0.0; 6], MotionSource::PoseNet).is_err());
    }

    #[test]
    fn depth_summary() {
        let d = vec![2.0f32; 100 * 50];
        let s = summarise_depth(&d, 100, 50).unwrap();
        assert_eq!((s.min, s.mean, s.max, s.centre), (2.0, 2.0, 2.0, 2.0));
        assert!(summarise_depth(&[0.01; 4], 2, 2).is_err());
    }
}
