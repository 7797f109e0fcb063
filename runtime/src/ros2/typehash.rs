//! ROS 2 type hashes (RIHS01, REP-2011) computed from the .msg definitions in `msg/`, as rmw_zenoh
//! puts them into every key expression: sha256 over the JSON form of the type's description (its
//! fields, and those of every type it references, sorted by name), `RIHS01_<64 hex>`.
//!
//! The .msg subset read here is what the definitions use: `type name [default]` lines, constants
//! (`type NAME=value`, not part of the hash), comments, fixed arrays `T[N]`, bounded `T[<=N]` and
//! unbounded `T[]` sequences, bounded strings `string<=N`, nested types by `pkg/Type`, by `Type`
//! within the package, and `Header` for std_msgs/Header.

use std::collections::BTreeMap;
use std::fmt::Write;

use sha2::{Digest, Sha256};

/// The definitions this runtime publishes or reads, by full name (`pkg/msg/Type`).
pub const DEFINITIONS: &[(&str, &str)] = &[
    ("builtin_interfaces/msg/Time", include_str!("msg/builtin_interfaces/Time.msg")),
    ("std_msgs/msg/Header", include_str!("msg/std_msgs/Header.msg")),
    ("std_msgs/msg/String", include_str!("msg/std_msgs/String.msg")),
    ("ackermann_msgs/msg/AckermannDrive", include_str!("msg/ackermann_msgs/AckermannDrive.msg")),
    ("ackermann_msgs/msg/AckermannDriveStamped", include_str!("msg/ackermann_msgs/AckermannDriveStamped.msg")),
    ("geometry_msgs/msg/Point", include_str!("msg/geometry_msgs/Point.msg")),
    ("geometry_msgs/msg/Quaternion", include_str!("msg/geometry_msgs/Quaternion.msg")),
    ("geometry_msgs/msg/Pose", include_str!("msg/geometry_msgs/Pose.msg")),
    ("geometry_msgs/msg/PoseStamped", include_str!("msg/geometry_msgs/PoseStamped.msg")),
    ("geometry_msgs/msg/Vector3", include_str!("msg/geometry_msgs/Vector3.msg")),
    ("geometry_msgs/msg/Twist", include_str!("msg/geometry_msgs/Twist.msg")),
    ("geometry_msgs/msg/TwistStamped", include_str!("msg/geometry_msgs/TwistStamped.msg")),
    ("nav_msgs/msg/Path", include_str!("msg/nav_msgs/Path.msg")),
    ("diagnostic_msgs/msg/KeyValue", include_str!("msg/diagnostic_msgs/KeyValue.msg")),
    ("diagnostic_msgs/msg/DiagnosticStatus", include_str!("msg/diagnostic_msgs/DiagnosticStatus.msg")),
    ("diagnostic_msgs/msg/DiagnosticArray", include_str!("msg/diagnostic_msgs/DiagnosticArray.msg")),
    ("autoware_control_msgs/msg/Lateral", include_str!("msg/autoware_control_msgs/Lateral.msg")),
    ("autoware_control_msgs/msg/Longitudinal", include_str!("msg/autoware_control_msgs/Longitudinal.msg")),
    ("autoware_control_msgs/msg/Control", include_str!("msg/autoware_control_msgs/Control.msg")),
    ("autoware_vehicle_msgs/msg/VelocityReport", include_str!("msg/autoware_vehicle_msgs/VelocityReport.msg")),
];

/// One field as REP-2011's FieldType describes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Field {
    pub name: String,
    pub type_id: u8,
    pub capacity: u64,
    pub string_capacity: u64,
    /// `pkg/msg/Type` for a nested type, else empty.
    pub nested: String,
}

/// type_description_interfaces/msg/FieldType ids of the primitive types; a fixed array adds 48,
/// a bounded sequence 96, an unbounded sequence 144.
fn primitive_id(name: &str) -> Option<u8> {
    Some(match name {
        "int8" => 2,
        "uint8" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "char" => 13,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        "wstring" => 18,
        _ => return None,
    })
}

const NESTED: u8 = 1;
const BOUNDED_STRING: u8 = 21;

/// The fields of a .msg text; `package` resolves nested names without one.
pub fn parse_msg(text: &str, package: &str) -> Result<Vec<Field>, String> {
    let mut fields = vec![];
    for (n, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(ty), Some(name)) = (parts.next(), parts.next()) else {
            return Err(format!("line {}: expected `type name`: {raw:?}", n + 1));
        };
        if name.contains('=') || parts.clone().next().is_some_and(|p| p.starts_with('=')) {
            continue; // a constant
        }
        let (base, increment, capacity) = match ty.find('[') {
            None => (ty, 0, 0),
            Some(i) => {
                let inner = ty[i + 1..].strip_suffix(']').ok_or_else(|| format!("line {}: bad array {ty:?}", n + 1))?;
                let num = |s: &str| s.parse::<u64>().map_err(|_| format!("line {}: bad bound in {ty:?}", n + 1));
                match inner {
                    "" => (&ty[..i], 144, 0),
                    s if s.starts_with("<=") => (&ty[..i], 96, num(&s[2..])?),
                    s => (&ty[..i], 48, num(s)?),
                }
            }
        };
        let (type_id, string_capacity, nested) = if let Some(bound) = base.strip_prefix("string<=") {
            let b = bound.parse::<u64>().map_err(|_| format!("line {}: bad string bound {base:?}", n + 1))?;
            (BOUNDED_STRING, b, String::new())
        } else if let Some(id) = primitive_id(base) {
            (id, 0, String::new())
        } else {
            let full = match base.split_once('/') {
                Some((pkg, t)) => format!("{pkg}/msg/{t}"),
                None if base == "Header" => "std_msgs/msg/Header".into(),
                None => format!("{package}/msg/{base}"),
            };
            (NESTED, 0, full)
        };
        fields.push(Field { name: name.into(), type_id: type_id + increment, capacity, string_capacity, nested });
    }
    if fields.is_empty() {
        // rosidl gives an empty message one placeholder field.
        fields.push(Field {
            name: "structure_needs_at_least_one_member".into(),
            type_id: 3,
            capacity: 0,
            string_capacity: 0,
            nested: String::new(),
        });
    }
    Ok(fields)
}

fn definition(type_name: &str) -> Result<&'static str, String> {
    DEFINITIONS
        .iter()
        .find(|(n, _)| *n == type_name)
        .map(|(_, t)| *t)
        .ok_or_else(|| format!("no .msg definition for {type_name}"))
}

/// `RIHS01_<sha256 hex>` of `type_name` (`pkg/msg/Type`), from the definitions in [`DEFINITIONS`].
pub fn rihs01(type_name: &str) -> Result<String, String> {
    let mut all: BTreeMap<String, Vec<Field>> = BTreeMap::new();
    let mut todo = vec![type_name.to_string()];
    while let Some(t) = todo.pop() {
        if all.contains_key(&t) {
            continue;
        }
        let package = t.split('/').next().unwrap_or("");
        let fields = parse_msg(definition(&t)?, package).map_err(|e| format!("{t}: {e}"))?;
        todo.extend(fields.iter().filter(|f| !f.nested.is_empty()).map(|f| f.nested.clone()));
        all.insert(t, fields);
    }
    // The JSON exactly as Python's json.dumps writes it by default (", " and ": " separators),
    // which is what ROS 2's generator hashes.
    let describe = |out: &mut String, name: &str, fields: &[Field]| {
        let _ = write!(out, "{{\"type_name\": {}, \"fields\": [", json_string(name));
        for (i, f) in fields.iter().enumerate() {
            let _ = write!(
                out,
                "{}{{\"name\": {}, \"type\": {{\"type_id\": {}, \"capacity\": {}, \"string_capacity\": {}, \"nested_type_name\": {}}}}}",
                if i > 0 { ", " } else { "" },
                json_string(&f.name),
                f.type_id,
                f.capacity,
                f.string_capacity,
                json_string(&f.nested)
            );
        }
        out.push_str("]}");
    };
    let mut json = String::from("{\"type_description\": ");
    describe(&mut json, type_name, &all[type_name]);
    json.push_str(", \"referenced_type_descriptions\": [");
    for (i, (name, fields)) in all.iter().filter(|(n, _)| n.as_str() != type_name).enumerate() {
        if i > 0 {
            json.push_str(", ");
        }
        describe(&mut json, name, fields);
    }
    json.push_str("]}");
    let digest = Sha256::digest(json.as_bytes());
    let mut out = String::from("RIHS01_");
    for b in digest {
        let _ = write!(out, "{b:02x}");
    }
    Ok(out)
}

/// A JSON string literal, ASCII only (names in .msg files are identifiers).
fn json_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if c.is_ascii() && !c.is_ascii_control() => out.push(c),
            c => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
        }
    }
    out.push('"');
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The value rmw_zenoh's design document shows in its example key expression for
    /// std_msgs/msg/String (docs/design.md: `0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66…`).
    #[test]
    fn std_msgs_string_hash_is_the_one_rmw_zenoh_documents() {
        assert_eq!(
            rihs01("std_msgs/msg/String").unwrap(),
            "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
    }

    /// ackermann_msgs is not in rosbags' store (which the Python tests compare the other types
    /// against): these are the hashes ROS 2's own generator gives for its AckermannDrive and
    /// AckermannDriveStamped.
    #[test]
    fn ackermann_hashes_are_the_ones_ros2_generates() {
        assert_eq!(
            rihs01("ackermann_msgs/msg/AckermannDrive").unwrap(),
            "RIHS01_acf287a224a947dd1b0b87d6d76cdb73f497b0237b8fc73be2173b2ebbb82c99"
        );
        assert_eq!(
            rihs01("ackermann_msgs/msg/AckermannDriveStamped").unwrap(),
            "RIHS01_48ca7612a08d3bb72744fd98b71b7cf2ea24c6ad50fa4e1aa0bbad963c90d8cf"
        );
    }

    #[test]
    fn every_definition_parses_and_its_references_resolve() {
        for (name, _) in DEFINITIONS {
            let h = rihs01(name).unwrap();
            assert_eq!(h.len(), 7 + 64, "{name}");
        }
    }

    #[test]
    fn arrays_sequences_bounds_and_constants() {
        let f = parse_msg(
            "byte OK=0\nfloat64[36] c # comment\nKeyValue[] v\nint8[<=4] b\nstring<=10 s\nHeader h",
            "diagnostic_msgs",
        )
        .unwrap();
        let ids: Vec<(u8, u64, u64, &str)> =
            f.iter().map(|f| (f.type_id, f.capacity, f.string_capacity, f.nested.as_str())).collect();
        assert_eq!(
            ids,
            vec![
                (59, 36, 0, ""),
                (145, 0, 0, "diagnostic_msgs/msg/KeyValue"),
                (98, 4, 0, ""),
                (21, 0, 10, ""),
                (1, 0, 0, "std_msgs/msg/Header")
            ]
        );
        assert!(parse_msg("float64", "p").is_err());
        assert!(parse_msg("float64[x] a", "p").is_err());
    }
}
