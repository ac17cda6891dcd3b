//! `owas bag info` and `owas bag repair`: what a bag holds, and a valid copy of what can be
//! read from a damaged one.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;

use super::{bag_err, BagLayout, BagReader, RawMessage, Salvage};
use crate::error::{Error, Result};
use crate::fsutil::AtomicFile;

/// One topic of a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name.
    pub topic: String,
    /// Schema (type) name, empty without one.
    pub schema: String,
    /// Message encoding.
    pub encoding: String,
    /// Messages read on it.
    pub messages: u64,
}

/// What a bag holds, as `owas bag info` prints it.
#[derive(Debug, Clone, PartialEq)]
pub struct BagInfo {
    /// The bag.
    pub path: PathBuf,
    /// File size in bytes.
    pub size: u64,
    /// Topics in order of name.
    pub topics: Vec<TopicInfo>,
    /// Messages read.
    pub messages: u64,
    /// Earliest and latest log time read (ns).
    pub time_range: Option<(u64, u64)>,
    /// Record layout.
    pub layout: BagLayout,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Damage and the messages read around it.
    pub salvage: Salvage,
}

/// Reads the whole bag (payloads are not decoded) and describes it.
pub fn inspect(path: &Path) -> Result<BagInfo> {
    let file = super::rosbag2::resolve(path)?;
    let size = std::fs::metadata(&file)
        .map_err(|e| Error::io(&file, e))?
        .len();
    let mut reader = BagReader::open(path)?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut range: Option<(u64, u64)> = None;
    while let Some(item) = reader.next_raw() {
        let Ok(m) = item else { continue };
        let t = m.log_time_ns;
        range = Some(range.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        topics
            .entry(m.channel.topic.clone())
            .or_insert_with(|| TopicInfo {
                topic: m.channel.topic.clone(),
                schema: m.channel.schema_name().to_string(),
                encoding: m.channel.message_encoding.clone(),
                messages: 0,
            })
            .messages += 1;
    }
    // Channels without any message readable are topics of the bag too.
    for ch in reader.channels().values() {
        topics.entry(ch.topic.clone()).or_insert_with(|| TopicInfo {
            topic: ch.topic.clone(),
            schema: ch.schema_name().to_string(),
            encoding: ch.message_encoding.clone(),
            messages: 0,
        });
    }
    let salvage = reader.salvage();
    Ok(BagInfo {
        path: path.to_path_buf(),
        size,
        messages: salvage.messages_usable(),
        topics: topics.into_values().collect(),
        time_range: range,
        layout: reader.layout().clone(),
        metadata: reader.all_metadata().clone(),
        salvage,
    })
}

/// What [`repair`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RepairSummary {
    /// What was found in the input.
    pub salvage: Salvage,
    /// Messages written to the output.
    pub messages_written: u64,
    /// Messages left out (their channel record was lost).
    pub messages_dropped: u64,
}

/// Writes every readable message of `input` (payloads as they are, with their schemas,
/// channels, sequence numbers and times, and the metadata records) into a new bag at `output`
/// with zstd chunks, message indexes and a full summary. The output is written under a
/// temporary name and moved into place when complete ([`AtomicFile`]). Attachments are not
/// copied.
pub fn repair(input: &Path, output: &Path) -> Result<RepairSummary> {
    if super::same_file(input, output) {
        return Err(Error::Input(format!(
            "the repaired bag {} would overwrite its input",
            output.display()
        )));
    }
    let mut reader = BagReader::open(input)?;
    let pending = AtomicFile::create(output)?;
    let file = pending.try_clone_file()?;
    let profile = reader
        .layout()
        .profile
        .clone()
        .unwrap_or_else(|| "ros2".into());
    let mut w = mcap::WriteOptions::new()
        .profile(profile)
        .library(concat!("owas ", env!("CARGO_PKG_VERSION"), " (bag repair)"))
        .compression(Some(mcap::Compression::Zstd))
        .create(BufWriter::new(file))
        .map_err(|e| bag_err(output, format!("cannot start MCAP: {e}")))?;
    let werr = |e: mcap::McapError| bag_err(output, format!("cannot write: {e}"));
    let mut written_md: BTreeSet<String> = BTreeSet::new();
    let mut schema_ids: HashMap<u16, u16> = HashMap::new();
    let mut channel_ids: HashMap<u16, u16> = HashMap::new();
    let mut messages_written = 0u64;
    let mut messages_dropped = 0u64;
    loop {
        // Metadata records go out as soon as they are seen, so that they come before the
        // messages that followed them in the input, as readers expect of `owas` metadata.
        for (md_name, entries) in reader.all_metadata() {
            if written_md.insert(md_name.clone()) {
                w.write_metadata(&mcap::records::Metadata {
                    name: md_name.clone(),
                    metadata: entries.clone(),
                })
                .map_err(werr)?;
            }
        }
        let Some(item) = reader.next_raw() else { break };
        let m: RawMessage = match item {
            Ok(m) => m,
            Err(e) => {
                if matches!(e, Error::MessageUndecodable { .. }) {
                    messages_dropped += 1;
                }
                tracing::debug!("{e}");
                continue;
            }
        };
        let ch = &m.channel;
        let out_channel = match channel_ids.get(&ch.id) {
            Some(&id) => id,
            None => {
                let schema_id = match &ch.schema {
                    None => 0,
                    Some(s) => match schema_ids.get(&s.id) {
                        Some(&id) => id,
                        None => {
                            let id = w.add_schema(&s.name, &s.encoding, &s.data).map_err(werr)?;
                            schema_ids.insert(s.id, id);
                            id
                        }
                    },
                };
                let id = w
                    .add_channel(schema_id, &ch.topic, &ch.message_encoding, &ch.metadata)
                    .map_err(werr)?;
                channel_ids.insert(ch.id, id);
                id
            }
        };
        let header = MessageHeader {
            channel_id: out_channel,
            sequence: m.sequence,
            log_time: m.log_time_ns,
            publish_time: m.publish_time_ns,
        };
        w.write_to_known_channel(&header, &m.data).map_err(werr)?;
        messages_written += 1;
    }
    w.finish().map_err(werr)?;
    let mut inner = w.into_inner();
    std::io::Write::flush(&mut inner).map_err(|e| Error::io(output, e))?;
    drop(inner);
    pending.commit()?;
    Ok(RepairSummary {
        salvage: reader.salvage(),
        messages_written,
        messages_dropped,
    })
}
