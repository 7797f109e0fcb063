//! Names in a ROS 2 graph as rmw_zenoh writes them (its docs/design.md and liveliness_utils.cpp):
//! - data key: `<domain>/<topic without the leading slash>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>`
//! - liveliness tokens under `@ros2_lv/<domain>/<session zid>/<node id>/<entity id>/<kind>/
//!   <enclave>/<namespace>/<node>` (kind NN for the node; MP publisher and MS subscription add
//!   `/<topic>/<type>/<hash>/<qos>`), every name mangled with `/` -> `%` (`%` alone when empty)
//! - the attachment of every sample: i64 sequence number (from 1), i64 source timestamp (ns since
//!   the UNIX epoch), u8 GID length (16), the 16-byte GID, little-endian: 33 bytes.

use std::fmt::Write;

/// `pkg/msg/Type` -> `pkg::msg::dds_::Type_`.
pub fn dds_type_name(type_name: &str) -> Result<String, String> {
    match type_name.split('/').collect::<Vec<_>>()[..] {
        [pkg, "msg", t] if !pkg.is_empty() && !t.is_empty() => Ok(format!("{pkg}::msg::dds_::{t}_")),
        _ => Err(format!("{type_name:?} is not a message type name (pkg/msg/Type)")),
    }
}

/// A topic's fully qualified name: absolute names as they are, relative ones under `namespace`.
pub fn qualified(namespace: &str, topic: &str) -> String {
    if topic.starts_with('/') {
        topic.to_string()
    } else {
        format!("{}/{topic}", namespace.trim_end_matches('/'))
    }
}

/// `/` -> `%`; the empty name (or `/`) is `%`.
pub fn mangle(name: &str) -> String {
    if name.is_empty() || name == "/" {
        return "%".into();
    }
    name.replace('/', "%")
}

pub fn data_key(domain: u32, topic: &str, dds_type: &str, hash: &str) -> String {
    format!("{domain}/{}/{dds_type}/{hash}", topic.trim_matches('/'))
}

/// The QoS part of a token: rmw_zenoh leaves a field empty where it is the rmw default (reliable,
/// volatile, keep last; deadline, lifespan and lease infinite; liveliness automatic) and writes
/// the depth. This is keep-last `depth`, reliable, volatile.
pub fn qos_keep_last(depth: u32) -> String {
    format!("::,{depth}:,:,:,,")
}

pub struct NodeNames<'a> {
    pub domain: u32,
    pub zid: &'a str,
    pub node_id: u64,
    pub namespace: &'a str,
    pub node: &'a str,
}

impl NodeNames<'_> {
    fn prefix(&self, entity_id: u64, kind: &str) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{}/{kind}/%/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            entity_id,
            mangle(self.namespace),
            mangle(self.node)
        )
    }

    pub fn node_token(&self) -> String {
        self.prefix(self.node_id, "NN")
    }

    /// A publisher's (`MP`) or subscription's (`MS`) token.
    pub fn endpoint_token(
        &self,
        kind: &str,
        entity_id: u64,
        topic: &str,
        dds_type: &str,
        hash: &str,
        qos: &str,
    ) -> String {
        let mut t = self.prefix(entity_id, kind);
        let _ = write!(t, "/{}/{dds_type}/{hash}/{qos}", mangle(topic));
        t
    }
}

/// A publisher's GID: 16 bytes derived from its liveliness token (unique per publisher and
/// session; rmw_zenoh hashes the same string).
pub fn gid(token: &str) -> [u8; 16] {
    use sha2::Digest;
    let d = sha2::Sha256::digest(token.as_bytes());
    d[..16].try_into().expect("16 bytes")
}

pub const ATTACHMENT_LEN: usize = 33;

pub fn attachment(sequence: i64, source_timestamp_ns: i64, gid: &[u8; 16]) -> [u8; ATTACHMENT_LEN] {
    let mut a = [0u8; ATTACHMENT_LEN];
    a[..8].copy_from_slice(&sequence.to_le_bytes());
    a[8..16].copy_from_slice(&source_timestamp_ns.to_le_bytes());
    a[16] = 16;
    a[17..].copy_from_slice(gid);
    a
}

/// The parts of a received attachment; None when it is not rmw_zenoh's 33 bytes.
pub fn parse_attachment(a: &[u8]) -> Option<(i64, i64, [u8; 16])> {
    if a.len() != ATTACHMENT_LEN || a[16] != 16 {
        return None;
    }
    Some((
        i64::from_le_bytes(a[..8].try_into().ok()?),
        i64::from_le_bytes(a[8..16].try_into().ok()?),
        a[17..].try_into().ok()?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The examples of rmw_zenoh's design document, rebuilt from their parts.
    #[test]
    fn names_follow_rmw_zenoh() {
        let hash = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18";
        let dds = dds_type_name("std_msgs/msg/String").unwrap();
        assert_eq!(dds, "std_msgs::msg::dds_::String_");
        assert_eq!(data_key(0, "/chatter", &dds, hash), format!("0/chatter/std_msgs::msg::dds_::String_/{hash}"));
        assert_eq!(qualified("/ppgeo", "control"), "/ppgeo/control");
        assert_eq!(qualified("/", "control"), "/control");
        assert_eq!(qualified("/ppgeo", "/diagnostics"), "/diagnostics");
        let n = NodeNames {
            domain: 0,
            zid: "aac3178e146ba6f1fc6e6a4085074183",
            node_id: 0,
            namespace: "/",
            node: "talker",
        };
        assert_eq!(n.node_token(), "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085074183/0/0/NN/%/%/talker");
        assert_eq!(
            n.endpoint_token("MP", 10, "/chatter", &dds, hash, &qos_keep_last(7)),
            format!("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085074183/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{hash}/::,7:,:,:,,")
        );
        assert!(dds_type_name("std_msgs/String").is_err());
    }

    #[test]
    fn attachment_is_33_bytes_and_round_trips() {
        let g = gid("token");
        let a = attachment(1, 1_700_000_000_123_456_789, &g);
        assert_eq!(a.len(), 33);
        assert_eq!(&a[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(parse_attachment(&a), Some((1, 1_700_000_000_123_456_789, g)));
        assert_eq!(parse_attachment(&a[..32]), None);
        assert_ne!(gid("a"), gid("b"));
    }
}
