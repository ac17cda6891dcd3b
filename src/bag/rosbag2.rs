//! rosbag2 directories: an `.mcap` file plus the `metadata.yaml` that `ros2 bag info/play`,
//! rosbag2's readers and most tools look for first.
//!
//! [`write_directory_metadata`] describes a finished MCAP in rosbag2's metadata format
//! version 9 (Jazzy): topics with types, message counts, offered QoS profiles and RIHS01 type
//! description hashes (REP-2011), computed from the schemas stored in the bag itself.
//! [`resolve`] turns a rosbag2 directory back into the file to read, so every reader takes a
//! directory or a bare `.mcap` alike.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

use super::BagReader;

/// rosbag2's metadata file in a bag directory.
pub const METADATA_FILE: &str = "metadata.yaml";

/// The MCAP file of a rosbag2 directory named `dir` (`NAME/NAME_0.mcap`, as `ros2 bag
/// record` names it).
pub fn directory_file(dir: &Path) -> PathBuf {
    let name = dir
        .file_name()
        .map_or_else(|| "bag".into(), |n| n.to_string_lossy().to_string());
    dir.join(format!("{name}_0.mcap"))
}

/// The bag file to read for `path`: the file itself, or the single MCAP file a rosbag2
/// directory's `metadata.yaml` names. Split bags (several files) and other storage plugins
/// are errors that say so.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let meta = path.join(METADATA_FILE);
    if !meta.exists() {
        return Err(Error::Input(format!(
            "{} is a folder without {METADATA_FILE}, not a rosbag2 bag",
            path.display()
        )));
    }
    let text = std::fs::read_to_string(&meta).map_err(|e| Error::io(&meta, e))?;
    let m: MetadataFile = serde_norway::from_str(&text)
        .map_err(|e| Error::Input(format!("{}: not rosbag2 metadata: {e}", meta.display())))?;
    let info = m.rosbag2_bagfile_information;
    if info.storage_identifier != "mcap" {
        return Err(Error::Input(format!(
            "{}: storage `{}`; owas reads MCAP bags (convert with `ros2 bag convert`)",
            path.display(),
            info.storage_identifier
        )));
    }
    match info.relative_file_paths.as_slice() {
        [one] => Ok(path.join(one)),
        files => Err(Error::Input(format!(
            "{}: a split bag of {} files; owas reads one file per bag (merge them with `ros2 \
             bag convert`)",
            path.display(),
            files.len()
        ))),
    }
}

/// Whether `path` is a rosbag2 directory.
pub fn is_directory(path: &Path) -> bool {
    path.is_dir() && path.join(METADATA_FILE).exists()
}

/// Writes `metadata.yaml` next to the finished MCAP file `mcap` (in its directory), from the
/// file's own channels, schemas, counts and times.
pub fn write_directory_metadata(mcap: &Path) -> Result<PathBuf> {
    let dir = mcap
        .parent()
        .ok_or_else(|| Error::Input(format!("{} has no folder", mcap.display())))?;
    let mut reader = BagReader::open(mcap)?;
    let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
    let mut range: Option<(u64, u64)> = None;
    while let Some(item) = reader.next_raw() {
        let m = item?;
        *counts.entry(m.channel.id).or_default() += 1;
        let t = m.log_time_ns;
        range = Some(range.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
    }
    let (start, end) = range.unwrap_or((0, 0));
    let mut channels: Vec<_> = reader.channels().values().cloned().collect();
    // In channel id order: readers such as rosbags pair the n-th topic of the metadata with
    // channel id n (rosbag2 numbers both in creation order, from 1, as the mcap writer does).
    channels.sort_by_key(|c| c.id);
    let mut topics = Vec::with_capacity(channels.len());
    for ch in &channels {
        let (ty, hash) = match &ch.schema {
            Some(s) if s.encoding == "ros2msg" => {
                let text = String::from_utf8_lossy(&s.data);
                (s.name.clone(), type_hash(&s.name, &text)?)
            }
            Some(s) => (s.name.clone(), String::new()),
            None => (String::new(), String::new()),
        };
        topics.push(TopicWithCount {
            topic_metadata: TopicMetadata {
                name: ch.topic.clone(),
                r#type: ty,
                serialization_format: ch.message_encoding.clone(),
                offered_qos_profiles: ch
                    .metadata
                    .get("offered_qos_profiles")
                    .and_then(|y| serde_norway::from_str(y).ok())
                    .unwrap_or_else(|| vec![QosProfile::owas_publisher()]),
                type_description_hash: hash,
            },
            message_count: counts.get(&ch.id).copied().unwrap_or(0),
        });
    }
    let file = mcap
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let total: u64 = counts.values().sum();
    let info = BagfileInformation {
        version: 9,
        storage_identifier: "mcap".into(),
        duration: Nanoseconds {
            nanoseconds: end - start,
        },
        starting_time: SinceEpoch {
            nanoseconds_since_epoch: start,
        },
        message_count: total,
        topics_with_message_count: topics,
        compression_format: String::new(),
        compression_mode: String::new(),
        relative_file_paths: vec![file.clone()],
        files: vec![FileInfo {
            path: file,
            starting_time: SinceEpoch {
                nanoseconds_since_epoch: start,
            },
            duration: Nanoseconds {
                nanoseconds: end - start,
            },
            message_count: total,
        }],
        custom_data: BTreeMap::new(),
        ros_distro: "jazzy".into(),
    };
    let text = serde_norway::to_string(&MetadataFile {
        rosbag2_bagfile_information: info,
    })
    .map_err(|e| Error::Other(format!("rosbag2 metadata: {e}")))?;
    let out = dir.join(METADATA_FILE);
    crate::fsutil::write_atomic(&out, text.as_bytes())?;
    Ok(out)
}

#[derive(Debug, Serialize, Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: BagfileInformation,
}

#[derive(Debug, Serialize, Deserialize)]
struct BagfileInformation {
    version: u32,
    storage_identifier: String,
    #[serde(default)]
    duration: Nanoseconds,
    #[serde(default)]
    starting_time: SinceEpoch,
    #[serde(default)]
    message_count: u64,
    #[serde(default)]
    topics_with_message_count: Vec<TopicWithCount>,
    #[serde(default)]
    compression_format: String,
    #[serde(default)]
    compression_mode: String,
    #[serde(default)]
    relative_file_paths: Vec<String>,
    #[serde(default)]
    files: Vec<FileInfo>,
    #[serde(default)]
    custom_data: BTreeMap<String, String>,
    #[serde(default)]
    ros_distro: String,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct Nanoseconds {
    nanoseconds: u64,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct SinceEpoch {
    nanoseconds_since_epoch: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct FileInfo {
    path: String,
    starting_time: SinceEpoch,
    duration: Nanoseconds,
    message_count: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct TopicWithCount {
    topic_metadata: TopicMetadata,
    message_count: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct TopicMetadata {
    name: String,
    r#type: String,
    serialization_format: String,
    // Version 9 writes the profiles as a list (version 8 as a YAML string).
    #[serde(default)]
    offered_qos_profiles: Vec<QosProfile>,
    #[serde(default)]
    type_description_hash: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct Duration {
    sec: i64,
    nsec: i64,
}

/// RMW_DURATION_INFINITE as rosbag2 writes it.
const INFINITE: Duration = Duration {
    sec: 9_223_372_036,
    nsec: 854_775_807,
};

#[derive(Debug, Serialize, Deserialize)]
struct QosProfile {
    history: String,
    depth: u32,
    reliability: String,
    durability: String,
    deadline: Duration,
    lifespan: Duration,
    liveliness: String,
    liveliness_lease_duration: Duration,
    avoid_ros_namespace_conventions: bool,
}

/// The `offered_qos_profiles` entry of a channel's metadata, as rosbag2's MCAP storage writes
/// it (the YAML text of the profile list): what the bag's topics are played back with.
pub fn channel_qos_yaml() -> String {
    serde_norway::to_string(&vec![QosProfile::owas_publisher()]).unwrap_or_default()
}

impl QosProfile {
    /// What `ros2 bag play` offers for every topic: the owas node's output QoS (reliable,
    /// volatile, keep last 10), which both reliable and best-effort subscribers accept.
    fn owas_publisher() -> Self {
        QosProfile {
            history: "keep_last".into(),
            depth: 10,
            reliability: "reliable".into(),
            durability: "volatile".into(),
            deadline: INFINITE,
            lifespan: INFINITE,
            liveliness: "automatic".into(),
            liveliness_lease_duration: INFINITE,
            avoid_ros_namespace_conventions: false,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// RIHS01 type description hashes (REP-2011)

/// Field type ids of `type_description_interfaces/FieldType`.
fn primitive_id(name: &str) -> Option<u8> {
    Some(match name {
        "int8" => 2,
        "uint8" | "char" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        "wstring" => 18,
        _ => return None,
    })
}

/// One field as the hash sees it.
#[derive(Debug, Clone)]
struct Field {
    name: String,
    type_id: u32,
    capacity: u64,
    string_capacity: u64,
    nested: String,
}

/// The RIHS01 hash of `type_name` from its `ros2msg` schema text (the type's definition, then
/// each dependency after a `=====` line and `MSG: pkg/msg/Type`), as rosbag2 and rmw compute
/// it: SHA-256 of the JSON type description (fields without constants, referenced types
/// sorted by name).
pub fn type_hash(type_name: &str, schema: &str) -> Result<String> {
    let defs = split_schema(type_name, schema);
    let mut structs: BTreeMap<String, Vec<Field>> = BTreeMap::new();
    describe(type_name, &defs, &mut structs)?;
    let json_struct = |name: &str, fields: &[Field]| {
        let fields: Vec<String> = fields
            .iter()
            .map(|f| {
                format!(
                    "{{\"name\": {}, \"type\": {{\"type_id\": {}, \"capacity\": {}, \
                     \"string_capacity\": {}, \"nested_type_name\": {}}}}}",
                    json_str(&f.name),
                    f.type_id,
                    f.capacity,
                    f.string_capacity,
                    json_str(&f.nested)
                )
            })
            .collect();
        format!(
            "{{\"type_name\": {}, \"fields\": [{}]}}",
            json_str(name),
            fields.join(", ")
        )
    };
    let top = structs
        .get(type_name)
        .ok_or_else(|| Error::Input(format!("no definition of {type_name}")))?;
    let refs: Vec<String> = structs
        .iter()
        .filter(|(n, _)| n.as_str() != type_name)
        .map(|(n, f)| json_struct(n, f))
        .collect();
    let json = format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        json_struct(type_name, top),
        refs.join(", ")
    );
    let digest = Sha256::digest(json.as_bytes());
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("RIHS01_{hex}"))
}

/// JSON string literal as Python's `json.dumps` writes it (ASCII only: non-ASCII escaped).
fn json_str(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if (c as u32) < 0x20 || (c as u32) > 0x7e => {
                let mut buf = [0u16; 2];
                for u in c.encode_utf16(&mut buf) {
                    out.push_str(&format!("\\u{u:04x}"));
                }
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// The definition text of each type in a schema, by full name.
fn split_schema(type_name: &str, schema: &str) -> BTreeMap<String, String> {
    let mut defs = BTreeMap::new();
    let mut name = type_name.to_string();
    let mut text = String::new();
    for line in schema.lines() {
        if line.starts_with("=====") {
            defs.insert(std::mem::take(&mut name), std::mem::take(&mut text));
            continue;
        }
        if let Some(n) = line.strip_prefix("MSG: ") {
            name = full_name(n.trim(), "");
            continue;
        }
        text.push_str(line);
        text.push('\n');
    }
    defs.insert(name, text);
    defs
}

/// `pkg/Type` or `pkg/msg/Type` as `pkg/msg/Type`; a bare `Type` in package `pkg`.
fn full_name(t: &str, pkg: &str) -> String {
    let parts: Vec<&str> = t.split('/').collect();
    match parts.as_slice() {
        [p, n] => format!("{p}/msg/{n}"),
        [n] => format!("{pkg}/msg/{n}"),
        _ => t.to_string(),
    }
}

fn describe(
    name: &str,
    defs: &BTreeMap<String, String>,
    out: &mut BTreeMap<String, Vec<Field>>,
) -> Result<()> {
    if out.contains_key(name) {
        return Ok(());
    }
    let text = defs
        .get(name)
        .ok_or_else(|| Error::Input(format!("the schema has no definition of {name}")))?;
    let pkg = name.split('/').next().unwrap_or_default();
    let mut fields = Vec::new();
    let mut nested = Vec::new();
    for raw in text.lines() {
        let line = raw.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let mut it = line.split_whitespace();
        let (Some(ty), Some(fname)) = (it.next(), it.next()) else {
            return Err(Error::Input(format!("{name}: cannot parse `{raw}`")));
        };
        // Constants (`int32 FOO=1`) are not part of the description.
        if fname.contains('=') || it.next().is_some_and(|t| t.starts_with('=')) {
            continue;
        }
        let (base, array) = match ty.find('[') {
            Some(i) => (&ty[..i], Some(&ty[i + 1..ty.len() - 1])),
            None => (ty, None),
        };
        let (increment, capacity) = match array {
            None => (0, 0),
            Some("") => (144, 0),
            Some(b) if b.starts_with("<=") => (96, b[2..].parse().unwrap_or(0)),
            Some(n) => (48, n.parse().unwrap_or(0)),
        };
        let (type_id, string_capacity, nested_name) =
            if let Some(bound) = base.strip_prefix("string<=") {
                (21, bound.parse().unwrap_or(0), String::new())
            } else if let Some(bound) = base.strip_prefix("wstring<=") {
                (22, bound.parse().unwrap_or(0), String::new())
            } else if let Some(id) = primitive_id(base) {
                (u32::from(id), 0, String::new())
            } else {
                let n = full_name(base, pkg);
                nested.push(n.clone());
                (1, 0, n)
            };
        fields.push(Field {
            name: fname.to_string(),
            type_id: type_id + increment,
            capacity,
            string_capacity,
            nested: nested_name,
        });
    }
    if fields.is_empty() {
        fields.push(Field {
            name: "structure_needs_at_least_one_member".into(),
            type_id: 3,
            capacity: 0,
            string_capacity: 0,
            nested: String::new(),
        });
    }
    out.insert(name.to_string(), fields);
    for n in nested {
        describe(&n, defs, out)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::RosMessage;

    /// The hashes ROS 2 Jazzy publishes for these types (`ros2 interface` / rosidl), which
    /// rosbags computes too.
    #[test]
    fn standard_type_hashes_match_ros() {
        let header = crate::msg::Header::schema_text();
        assert_eq!(
            type_hash("std_msgs/msg/Header", &header).unwrap(),
            "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01"
        );
    }

    #[test]
    fn split_bags_and_plain_folders_are_refused_with_the_reason() {
        let dir = std::env::temp_dir().join(format!("owas-rosbag2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = resolve(&dir).unwrap_err();
        assert!(e.to_string().contains("not a rosbag2 bag"), "{e}");
        std::fs::write(
            dir.join(METADATA_FILE),
            "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  \
             relative_file_paths: [a_0.mcap, a_1.mcap]\n",
        )
        .unwrap();
        let e = resolve(&dir).unwrap_err();
        assert!(e.to_string().contains("split bag of 2 files"), "{e}");
        std::fs::write(
            dir.join(METADATA_FILE),
            "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: sqlite3\n  \
             relative_file_paths: [a_0.db3]\n",
        )
        .unwrap();
        let e = resolve(&dir).unwrap_err();
        assert!(e.to_string().contains("sqlite3"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
