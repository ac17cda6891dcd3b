//! ROS 2 bags in MCAP: profile `ros2`, `ros2msg` schemas with their dependencies (rosbag2
//! convention), `cdr` message encoding, zstd-compressed chunks.
//!
//! [`write_take`] / [`read_take`] store a whole [`Take`]; [`BagWriter`] / [`BagReader`] stream
//! any of the project's messages. The reader runs mcap's sans-io linear reader over a `File`, so
//! its memory is bounded by one chunk, not by the bag.
//!
//! # Damage
//! A damaged bag (truncated, corrupt bytes) costs only its damaged part. Each damaged region is
//! reported once as [`Error::BagDamaged`], naming the byte offset and the record, and reading
//! goes on: every complete message before the damage is yielded, a bad chunk is skipped, and
//! where the record framing is lost the reader looks for the next well-formed chunk; a summary
//! that survives supplies the schemas, channels and message count. [`BagReader::salvage`]
//! sums it up ([`Salvage`], [`BagHealth`]); [`read_take_salvaged`] reads a take that way, and
//! [`repair`] writes what can be read into a new, valid bag.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::{op, ChunkHeader, MessageHeader, Metadata, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::{Deserialize, Serialize};

mod repair;
pub mod rosbag2;

pub use repair::{inspect, repair, BagInfo, RepairSummary, TopicInfo};

use crate::error::{Error, Result};
use crate::fsutil::AtomicFile;
use crate::msg::{
    cdr, ActionSegment, ActionSegmentation, FrameLabel, Objects, RosMessage, Skeleton,
};
use crate::take::{take_arrivals, Split, Take, TakeMessage};

pub use crate::topics::{
    ACTIONS_TOPIC, LABELS_TOPIC, OBJECTS_TOPIC, SEGMENTS_TOPIC, SKELETON_TOPIC,
};

/// Name of the MCAP metadata record that describes a take.
pub const OWAS_METADATA: &str = "owas";
/// Prefix of the `Take::meta` keys inside the `owas` metadata record (keeps them apart from the
/// fixed keys `name`, `layout`, `split`, `subject`).
pub const META_PREFIX: &str = "meta.";

/// Largest record the reader accepts; a corrupt length field beyond it is reported as damage
/// instead of being allocated.
const RECORD_LIMIT: usize = 256 << 20;
/// Bytes read from the file per request, so a bogus length cannot make one huge allocation
/// before the end of the file is seen.
const READ_STEP: usize = 1 << 20;

/// Options of a [`BagWriter`].
#[derive(Debug, Clone)]
pub struct BagWriteOptions {
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// zstd-compress chunks (otherwise they are stored uncompressed).
    pub zstd: bool,
}

impl Default for BagWriteOptions {
    fn default() -> Self {
        BagWriteOptions {
            chunk_size: 1 << 20,
            zstd: true,
        }
    }
}

/// Streams messages into a ROS 2 MCAP bag. Call [`BagWriter::finish`] to write the summary; a
/// writer dropped without it leaves a bag without summary (still readable up to its last
/// chunk), or, made by [`BagWriter::create_atomic`], no file at all.
pub struct BagWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    /// The temporary file that `finish` moves to `path`, for an atomic writer.
    pending: Option<AtomicFile>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, (u16, &'static str)>,
    sequences: HashMap<u16, u32>,
}

impl BagWriter {
    /// Creates (truncates) `path` with default options.
    pub fn create(path: &Path) -> Result<Self> {
        Self::create_with(path, &BagWriteOptions::default())
    }

    /// Creates (truncates) `path` with the given options.
    pub fn create_with(path: &Path, opts: &BagWriteOptions) -> Result<Self> {
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        Self::over(path, file, None, opts)
    }

    /// Writes to a temporary file next to `path` that [`BagWriter::finish`] moves into place,
    /// so that `path` only ever holds a complete bag.
    pub fn create_atomic(path: &Path, opts: &BagWriteOptions) -> Result<Self> {
        let pending = AtomicFile::create(path)?;
        let file = pending.try_clone_file()?;
        Self::over(path, file, Some(pending), opts)
    }

    fn over(
        path: &Path,
        file: File,
        pending: Option<AtomicFile>,
        opts: &BagWriteOptions,
    ) -> Result<Self> {
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("owas ", env!("CARGO_PKG_VERSION")))
            .compression(if opts.zstd {
                Some(mcap::Compression::Zstd)
            } else {
                None
            })
            .chunk_size(Some(opts.chunk_size.max(1)))
            .create(BufWriter::new(file))
            .map_err(|e| bag_err(path, format!("cannot start MCAP: {e}")))?;
        Ok(BagWriter {
            path: path.to_path_buf(),
            writer,
            pending,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequences: HashMap::new(),
        })
    }

    /// Writes one message on `topic` at `log_time_ns`. A topic keeps the type of its first
    /// message; writing another type on it is an error.
    pub fn write<M: RosMessage>(&mut self, topic: &str, log_time_ns: u64, msg: &M) -> Result<()> {
        let channel_id = self.channel::<M>(topic)?;
        let data = cdr::encode(msg)?;
        let seq = self.sequences.entry(channel_id).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, &data)
            .map_err(|e| bag_err(&self.path, format!("cannot write message on {topic}: {e}")))
    }

    /// Writes a metadata record (e.g. [`OWAS_METADATA`]).
    pub fn write_metadata(&mut self, name: &str, entries: &BTreeMap<String, String>) -> Result<()> {
        let md = Metadata {
            name: name.to_string(),
            metadata: entries.clone(),
        };
        self.writer
            .write_metadata(&md)
            .map_err(|e| bag_err(&self.path, format!("cannot write metadata `{name}`: {e}")))
    }

    /// Writes the summary and flushes the file.
    pub fn finish(mut self) -> Result<()> {
        self.writer
            .finish()
            .map_err(|e| bag_err(&self.path, format!("cannot finish MCAP: {e}")))?;
        let mut inner = self.writer.into_inner();
        std::io::Write::flush(&mut inner).map_err(|e| Error::io(&self.path, e))?;
        if let Some(p) = self.pending.take() {
            p.commit()?;
        }
        Ok(())
    }

    fn channel<M: RosMessage>(&mut self, topic: &str) -> Result<u16> {
        if let Some(&(id, ty)) = self.channels.get(topic) {
            if ty != M::TYPE_NAME {
                return Err(bag_err(
                    &self.path,
                    format!("topic {topic} carries {ty}, cannot write {}", M::TYPE_NAME),
                ));
            }
            return Ok(id);
        }
        let schema_id = match self.schemas.get(M::TYPE_NAME) {
            Some(&id) => id,
            None => {
                let text = M::schema_text();
                let id = self
                    .writer
                    .add_schema(M::TYPE_NAME, "ros2msg", text.as_bytes())
                    .map_err(|e| bag_err(&self.path, format!("cannot add schema: {e}")))?;
                self.schemas.insert(M::TYPE_NAME, id);
                id
            }
        };
        // As rosbag2 does: the QoS the topic is played back with, in the channel's metadata.
        let metadata = BTreeMap::from([(
            "offered_qos_profiles".to_string(),
            rosbag2::channel_qos_yaml(),
        )]);
        let id = self
            .writer
            .add_channel(schema_id, topic, "cdr", &metadata)
            .map_err(|e| bag_err(&self.path, format!("cannot add channel {topic}: {e}")))?;
        self.channels.insert(topic.to_string(), (id, M::TYPE_NAME));
        Ok(id)
    }
}

/// A decoded message payload.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded {
    /// `owas_msgs/msg/Skeleton`.
    Skeleton(Skeleton),
    /// `owas_msgs/msg/Objects`.
    Objects(Objects),
    /// `owas_msgs/msg/FrameLabel`.
    Label(FrameLabel),
    /// `owas_msgs/msg/ActionSegmentation`.
    Actions(ActionSegmentation),
    /// `owas_msgs/msg/ActionSegment`.
    Segment(ActionSegment),
    /// Any other type (or a non-CDR channel); `schema` is the schema name.
    Other {
        /// Schema (type) name of the channel, empty if it has none.
        schema: String,
    },
}

/// One message read from a bag.
#[derive(Debug, Clone, PartialEq)]
pub struct BagMessage {
    /// Channel topic.
    pub topic: String,
    /// MCAP log time in nanoseconds.
    pub log_time_ns: u64,
    /// The decoded payload.
    pub msg: Decoded,
}

/// A schema as stored in a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaDef {
    /// Schema id in the bag it was read from.
    pub id: u16,
    /// Type name, e.g. `owas_msgs/msg/Skeleton`.
    pub name: String,
    /// Schema encoding, e.g. `ros2msg`.
    pub encoding: String,
    /// Schema text.
    pub data: Vec<u8>,
}

/// A channel as stored in a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelDef {
    /// Channel id in the bag it was read from.
    pub id: u16,
    /// Topic name.
    pub topic: String,
    /// Message encoding, e.g. `cdr`.
    pub message_encoding: String,
    /// Channel metadata (rosbag2 keeps the QoS profiles here).
    pub metadata: BTreeMap<String, String>,
    /// The channel's schema; `None` for a schemaless channel.
    pub schema: Option<Arc<SchemaDef>>,
}

impl ChannelDef {
    /// The schema (type) name, empty without a schema.
    pub fn schema_name(&self) -> &str {
        self.schema.as_ref().map_or("", |s| s.name.as_str())
    }
}

/// One message as stored, payload not decoded (see [`BagReader::next_raw`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RawMessage {
    /// The message's channel.
    pub channel: Arc<ChannelDef>,
    /// Sequence number as written.
    pub sequence: u32,
    /// MCAP log time in nanoseconds.
    pub log_time_ns: u64,
    /// MCAP publish time in nanoseconds.
    pub publish_time_ns: u64,
    /// The serialised payload.
    pub data: Vec<u8>,
}

/// One damaged region of a bag: where reading stopped, why, and where it went on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Damage {
    /// Byte offset of the damaged record.
    pub offset: u64,
    /// Which record, e.g. `chunk record #3, after message #812`.
    pub record: String,
    /// What is wrong with it.
    pub reason: String,
    /// Byte offset where reading resumed after it; `None` when nothing after it was readable.
    pub resumed_at: Option<u64>,
    /// Messages known to be lost in this region (`Some(0)` for damage that holds no messages,
    /// e.g. in the summary); `None` when unknown.
    pub messages_lost: Option<u64>,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "byte offset {} ({}): {}",
            self.offset, self.record, self.reason
        )?;
        match self.resumed_at {
            Some(at) => write!(f, "; resumed at byte offset {at}"),
            None => write!(f, "; nothing readable after it"),
        }
    }
}

/// What a [`BagReader`] made of a bag so far: the damage it found and the messages it still
/// read around it.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Salvage {
    /// Damaged regions in file order; empty for an intact bag.
    pub damage: Vec<Damage>,
    /// Messages read (including the ones whose payload did not decode).
    pub messages_read: u64,
    /// Messages whose payload did not decode, or whose channel is unknown.
    pub messages_undecodable: u64,
    /// Message count from the bag's statistics record, when one was read.
    pub messages_expected: Option<u64>,
}

impl Salvage {
    /// Whether any region of the bag was damaged.
    pub fn is_damaged(&self) -> bool {
        !self.damage.is_empty()
    }

    /// Messages read whose payload could be used.
    pub fn messages_usable(&self) -> u64 {
        self.messages_read.saturating_sub(self.messages_undecodable)
    }

    /// Messages lost to the damage: from the statistics record when the bag's summary
    /// survived (messages read but unusable count as lost), else the sum over the regions
    /// when each is known; `None` when unknown.
    pub fn messages_lost(&self) -> Option<u64> {
        if self.damage.is_empty() {
            return Some(0);
        }
        if let Some(e) = self.messages_expected {
            return Some(e.saturating_sub(self.messages_usable()));
        }
        self.damage.iter().map(|d| d.messages_lost).sum()
    }

    /// The bag's status: ok, salvaged (something was read around the damage) or unreadable.
    pub fn health(&self) -> BagHealth {
        let status = if self.damage.is_empty() {
            BagStatus::Ok
        } else if self.messages_usable() == 0 {
            BagStatus::Unreadable
        } else {
            BagStatus::Salvaged
        };
        BagHealth {
            reason: (status == BagStatus::Unreadable)
                .then(|| self.damage.first().map(Damage::to_string))
                .flatten(),
            status,
            messages_salvaged: self.messages_usable(),
            messages_lost: self.messages_lost(),
            damage: self.damage.clone(),
        }
    }
}

/// Whether a bag was read in full, salvaged around damage, or not read at all.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BagStatus {
    /// Read in full.
    #[default]
    Ok,
    /// Damaged; the readable messages around the damage were used.
    Salvaged,
    /// Nothing could be read.
    Unreadable,
}

impl BagStatus {
    /// `ok`, `salvaged` or `unreadable`.
    pub fn as_str(self) -> &'static str {
        match self {
            BagStatus::Ok => "ok",
            BagStatus::Salvaged => "salvaged",
            BagStatus::Unreadable => "unreadable",
        }
    }
}

/// A bag's status with its counts, as reports carry it.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BagHealth {
    /// ok, salvaged or unreadable.
    pub status: BagStatus,
    /// Messages read from the bag whose payload could be used.
    pub messages_salvaged: u64,
    /// Messages lost to damage; `None` when unknown (e.g. a truncated bag without summary).
    pub messages_lost: Option<u64>,
    /// The damaged regions.
    pub damage: Vec<Damage>,
    /// Why an unreadable bag could not be read.
    pub reason: Option<String>,
}

impl BagHealth {
    /// An unreadable bag, e.g. one that cannot be opened.
    pub fn unreadable(reason: String) -> Self {
        BagHealth {
            status: BagStatus::Unreadable,
            reason: Some(reason),
            ..BagHealth::default()
        }
    }

    /// The status with its counts: `ok`, `salvaged: N messages read, M lost`, or
    /// `unreadable`.
    pub fn short(&self) -> String {
        match self.status {
            BagStatus::Salvaged => format!(
                "salvaged: {} messages read, {} lost",
                self.messages_salvaged,
                self.messages_lost
                    .map_or("an unknown number".to_string(), |n| n.to_string())
            ),
            other => other.as_str().to_string(),
        }
    }

    /// One line: `ok`, `salvaged: N messages read, M lost; damaged at (first damage)`, or
    /// `unreadable: reason`.
    pub fn describe(&self) -> String {
        match self.status {
            BagStatus::Ok => "ok".to_string(),
            BagStatus::Salvaged => {
                let lost = self
                    .messages_lost
                    .map_or("an unknown number".to_string(), |n| n.to_string());
                let first = self
                    .damage
                    .first()
                    .map(Damage::to_string)
                    .unwrap_or_default();
                let more = match self.damage.len() {
                    0 | 1 => String::new(),
                    n => format!(" and {} more damaged regions", n - 1),
                };
                format!(
                    "salvaged: {} messages read, {lost} lost; damaged at {first}{more}",
                    self.messages_salvaged
                )
            }
            BagStatus::Unreadable => format!(
                "unreadable: {}",
                self.reason.as_deref().unwrap_or("no readable message")
            ),
        }
    }

    /// Logs the damage of `bag` once, as one warning; nothing for an intact bag.
    pub fn log(&self, bag: &Path) {
        if self.status != BagStatus::Ok {
            tracing::warn!("bag {} is damaged: {}", bag.display(), self.describe());
        }
    }
}

/// How the records of a bag are laid out, as counted while reading it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BagLayout {
    /// Profile from the header record (`ros2` for rosbag2).
    pub profile: Option<String>,
    /// Writing library from the header record.
    pub library: Option<String>,
    /// Chunk records read.
    pub chunks: u64,
    /// Compression of the chunks read (empty name = uncompressed).
    pub compression: BTreeSet<String>,
    /// Message index records seen.
    pub message_indexes: u64,
    /// Metadata records seen.
    pub metadata_records: u64,
    /// Attachment records seen (not read).
    pub attachments: u64,
    /// Whether the data section's end record was reached.
    pub data_end: bool,
    /// Chunk index records seen in the summary.
    pub chunk_indexes: u64,
    /// Whether the footer record was reached.
    pub footer: bool,
}

/// A queued item: a message with its number and the offset of its top-level record, or an
/// error.
enum Pending {
    Message {
        at: u64,
        number: u64,
        raw: RawMessage,
    },
    Error(Error),
}

/// Streams the messages of a bag in file order, with memory bounded by one chunk, and reads
/// around damage.
///
/// Damage (truncation, corrupt bytes, a bad chunk) is yielded as one `Err`
/// ([`Error::BagDamaged`]) per damaged region, and reading resynchronises: after a bad chunk
/// whose framing is intact it goes on with the next record; where the framing itself is gone
/// it looks for the next well-formed chunk record. When the bag's summary survives, its
/// schemas, channels and statistics are used, so messages in later chunks are still decoded
/// and the messages lost are counted. A single message whose payload does not decode as its
/// schema's type is an `Err` item of its own ([`Error::MessageUndecodable`]). Every
/// message yielded was written intact: chunks are CRC-checked before any of their messages
/// are released. [`BagReader::salvage`] says what was found.
pub struct BagReader<R = File> {
    path: PathBuf,
    file: R,
    reader: LinearReader,
    /// File offset of the next top-level record the linear reader will yield.
    offset: u64,
    schemas: HashMap<u16, Arc<SchemaDef>>,
    channels: HashMap<u16, Arc<ChannelDef>>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    pending: VecDeque<Pending>,
    messages: u64,
    salvage: Salvage,
    layout: BagLayout,
    /// Whether the summary has been looked up through the footer (done once, on damage).
    summary_loaded: bool,
    /// Offset of the summary section, when the footer names one.
    summary_start: Option<u64>,
    /// Reading never restarts below this offset, so that every resynchronisation moves on.
    floor: u64,
    done: bool,
}

impl BagReader<File> {
    /// Opens `path` and reads ahead to the first message, so that metadata written before the
    /// messages (as [`write_take`] does) is available from [`BagReader::metadata`] at once.
    /// A rosbag2 directory is read through the MCAP file its `metadata.yaml` names.
    pub fn open(path: &Path) -> Result<Self> {
        let file_path = rosbag2::resolve(path)?;
        let file = File::open(&file_path).map_err(|e| Error::io(&file_path, e))?;
        Ok(Self::from_reader(file, &file_path))
    }
}

fn linear_reader(resumed: bool) -> LinearReader {
    // A resumed reader starts in the middle of the file: no start magic, and the data
    // section CRC, computed from the start, cannot match.
    let opts = LinearReaderOptions::default()
        .with_emit_chunks(true)
        .with_validate_data_section_crc(!resumed)
        .with_skip_start_magic(resumed)
        .with_record_length_limit(RECORD_LIMIT);
    LinearReader::new_with_options(opts)
}

impl<R: Read + Seek> BagReader<R> {
    /// Reads a bag from any seekable byte source positioned at its start; `name` is used in
    /// errors. Like [`BagReader::open`], it reads ahead to the first message.
    pub fn from_reader(file: R, path: &Path) -> Self {
        let mut r = BagReader {
            path: path.to_path_buf(),
            file,
            reader: linear_reader(false),
            offset: mcap::MAGIC.len() as u64,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            metadata: BTreeMap::new(),
            pending: VecDeque::new(),
            messages: 0,
            salvage: Salvage::default(),
            layout: BagLayout::default(),
            summary_loaded: false,
            summary_start: None,
            floor: 0,
            done: false,
        };
        while r.pending.is_empty() && !r.done {
            r.step();
        }
        r
    }

    /// The entries of the metadata record `name` seen so far.
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(name)
    }

    /// Every metadata record seen so far, by name.
    pub fn all_metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.metadata
    }

    /// The `owas` metadata record seen so far (see [`write_take`]).
    pub fn owas_metadata(&self) -> Option<&BTreeMap<String, String>> {
        self.metadata(OWAS_METADATA)
    }

    /// Number of messages yielded or queued so far.
    pub fn messages_read(&self) -> u64 {
        self.messages
    }

    /// The damage found so far and the messages read around it; complete once the reader
    /// has ended.
    pub fn salvage(&self) -> Salvage {
        let mut s = self.salvage.clone();
        s.messages_read = self.messages;
        s
    }

    /// The record layout counted so far.
    pub fn layout(&self) -> &BagLayout {
        &self.layout
    }

    /// The channels known so far, by id.
    pub fn channels(&self) -> &HashMap<u16, Arc<ChannelDef>> {
        &self.channels
    }

    /// The next message without decoding its payload; damage is an `Err` item, as for
    /// [`Iterator::next`]. Payloads that would not decode are returned as they are.
    pub fn next_raw(&mut self) -> Option<Result<RawMessage>> {
        loop {
            match self.pending.pop_front() {
                Some(Pending::Message { raw, .. }) => return Some(Ok(raw)),
                Some(Pending::Error(e)) => return Some(Err(e)),
                None if self.done => return None,
                None => self.step(),
            }
        }
    }

    /// Advances the linear reader by one top-level record, queueing what it yields.
    fn step(&mut self) {
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return;
                }
                Some(Err(mcap::McapError::UnexpectedEof)) => {
                    self.salvage_truncated();
                    return;
                }
                Some(Err(mcap::McapError::BadMagic))
                    if self.floor == 0 && self.offset == mcap::MAGIC.len() as u64 =>
                {
                    self.damage(0, "start magic", "not an MCAP file".to_string(), None);
                    self.resync_scan(1);
                    return;
                }
                Some(Err(mcap::McapError::BadMagic)) => {
                    // The magic after the footer: nothing follows it.
                    let lost = self.layout.footer.then_some(0);
                    let at = self.offset;
                    self.damage(
                        at,
                        "end magic",
                        "the end magic is corrupt".to_string(),
                        lost,
                    );
                    self.done = true;
                    return;
                }
                Some(Err(mcap::McapError::BadDataCrc { .. })) if self.salvage.is_damaged() => {
                    // Expected after damage already reported: its bytes are in the CRC.
                    self.restart(self.offset);
                    return;
                }
                Some(Err(e @ mcap::McapError::BadDataCrc { .. })) => {
                    // Every chunk passed its own CRC, so the messages read are intact; the
                    // corrupt bytes are in records outside the chunks.
                    self.damage(self.offset, "data end record", e.to_string(), Some(0));
                    self.restart(self.offset);
                    return;
                }
                Some(Err(e)) => {
                    let at = self.offset;
                    self.damage(at, "top-level record", e.to_string(), None);
                    self.resync_scan(at + 1);
                    return;
                }
                Some(Ok(ev)) => ev,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need.min(READ_STEP));
                    match self.file.read(buf) {
                        Ok(n) => self.reader.notify_read(n),
                        Err(e) => {
                            self.reader.notify_read(0);
                            let at = self.offset;
                            self.damage(at, "read", format!("I/O error: {e}"), None);
                            self.done = true;
                            return;
                        }
                    }
                }
                LinearReadEvent::Record { data, opcode } => {
                    let at = self.offset;
                    self.offset += 9 + data.len() as u64;
                    if opcode < 0x80 && !known_opcode(opcode) {
                        // Not a record type of the format: the framing is lost here.
                        let what = record_name(opcode);
                        self.damage(at, &what, "unknown record type".to_string(), None);
                        self.resync_scan(at + 1);
                        return;
                    }
                    count_layout(&mut self.layout, &mut self.salvage, opcode, data);
                    if !needed(opcode) {
                        return;
                    }
                    if opcode == op::CHUNK && !chunk_fills_record(data) {
                        // A corrupt length can still frame a chunk that parses; the records
                        // after it would then be read from the wrong place.
                        let reason = format!(
                            "the record is {} bytes, its chunk header describes another size",
                            data.len()
                        );
                        self.damage(at, "chunk record", reason, None);
                        self.resync_scan(at + 1);
                        return;
                    }
                    // The chunk is copied out because the reader's buffer is reused.
                    let rec = match mcap::parse_record(opcode, data) {
                        Ok(rec) => rec.into_owned(),
                        Err(e) => {
                            let what = record_name(opcode);
                            self.damage(at, &what, e.to_string(), None);
                            if opcode == op::CHUNK {
                                // A chunk whose fields disagree with its length: the length
                                // itself may be what is corrupt.
                                self.resync_scan(at + 1);
                            } else {
                                self.resumed_in_place();
                            }
                            return;
                        }
                    };
                    let before = self.salvage.damage.len();
                    self.handle_top(at, rec);
                    if self.salvage.damage.len() > before {
                        self.resumed_in_place();
                    }
                    return;
                }
            }
        }
    }

    fn handle_top(&mut self, at: u64, rec: Record<'static>) {
        match rec {
            Record::Chunk { header, data } => {
                self.layout.chunks += 1;
                self.layout.compression.insert(header.compression.clone());
                self.read_chunk(at, header, &data, false);
            }
            other => {
                if let Err(d) = self.handle_record(at, other) {
                    self.damage(at, &d.0, d.1, None);
                }
            }
        }
    }

    /// Queues the records of one chunk. `partial` marks a chunk cut short by the end of the file.
    ///
    /// A whole chunk is decompressed and its CRC checked before any of its messages is released:
    /// zstd without a frame checksum can turn corrupt input into plausible garbage, so messages
    /// from a chunk that fails are dropped and the damage is reported at the chunk. A truncated
    /// chunk cannot be checked; the messages it holds in full were written intact and are kept.
    ///
    /// Decompression is done here rather than by mcap's `ChunkReader`, which trusts the record
    /// lengths inside a chunk and allocates whatever a corrupt one claims; here every buffer is
    /// bounded by the chunk's declared size, itself capped at `RECORD_LIMIT`.
    fn read_chunk(&mut self, at: u64, header: ChunkHeader, data: &[u8], partial: bool) {
        let what = format!("chunk record #{}", self.layout.chunks);
        if header.uncompressed_size > RECORD_LIMIT as u64 {
            let reason = format!(
                "chunk claims {} uncompressed bytes (limit {RECORD_LIMIT})",
                header.uncompressed_size
            );
            self.damage(at, &what, reason, None);
            return;
        }
        let size = header.uncompressed_size as usize;
        let (records, decode_err) = match decompress(&header.compression, data, size) {
            Ok(out) => (out, None),
            Err((out, e)) => (out, Some(e)),
        };
        if !partial {
            let problem = if let Some(e) = &decode_err {
                Some(format!("{} decompression failed: {e}", header.compression))
            } else if records.len() != size {
                Some(format!(
                    "chunk holds {} bytes, its header says {size}",
                    records.len()
                ))
            } else if header.uncompressed_crc != 0
                && crc32fast::hash(&records) != header.uncompressed_crc
            {
                Some(format!(
                    "chunk CRC mismatch (stored {:08x}, computed {:08x}); its messages are dropped",
                    header.uncompressed_crc,
                    crc32fast::hash(&records)
                ))
            } else {
                None
            };
            if let Some(reason) = problem {
                let place = format!("{what}, after message #{}", self.messages);
                self.damage(at, &place, reason, None);
                return;
            }
        }
        // The records inside a chunk are walked here (plain MCAP framing) rather than with
        // mcap's flattening reader, which accepts a chunk nested in a chunk and can panic on one.
        let mut pos = 0usize;
        let mut i = 0usize;
        while pos < records.len() {
            let rest = &records[pos..];
            let step: Result<usize, (String, String)> = match inner_record(rest) {
                Ok((opcode, body)) if !needed(opcode) => Ok(9 + body.len()),
                Ok((opcode, body)) => match mcap::parse_record(opcode, body) {
                    Ok(rec) => self.handle_record(at, rec).map(|()| 9 + body.len()),
                    Err(e) => Err((
                        format!(
                            "{what}, inner {}, after message #{}",
                            record_name(opcode),
                            self.messages
                        ),
                        e.to_string(),
                    )),
                },
                Err(reason) => {
                    let reason = if partial {
                        format!(
                            "file is truncated inside the chunk ({} of {} compressed bytes \
                             present; {reason})",
                            data.len(),
                            header.compressed_size
                        )
                    } else {
                        reason
                    };
                    Err((
                        format!(
                            "{what}, inner record #{i}, after message #{}",
                            self.messages
                        ),
                        reason,
                    ))
                }
            };
            match step {
                Ok(n) => {
                    pos += n;
                    i += 1;
                }
                Err((place, reason)) => {
                    // The rest of the chunk cannot be framed; the next chunk may still be read.
                    self.damage(at, &place, reason, None);
                    return;
                }
            }
        }
        // A partial chunk ends here without error when its last record happened to be complete;
        // the caller reports the truncation either way.
    }

    /// The linear reader hit the end of the file inside the record that starts at `self.offset`.
    /// If that record is a chunk, the messages it fully contains are still recovered. A record
    /// length that was corrupted to point past the end looks the same, so the rest of the file
    /// is then searched for a later chunk.
    fn salvage_truncated(&mut self) {
        let at = self.offset;
        let mut rest = Vec::new();
        let read = self.file.seek(SeekFrom::Start(at)).and_then(|_| {
            (&mut self.file)
                .take(RECORD_LIMIT as u64 + 9)
                .read_to_end(&mut rest)
        });
        if let Err(e) = read {
            self.damage(at, "read", format!("I/O error: {e}"), None);
            self.done = true;
            return;
        }
        if rest.is_empty() {
            if let Ok(len) = self.file.seek(SeekFrom::End(0)) {
                if len < mcap::MAGIC.len() as u64 {
                    let reason = format!("file is {len} bytes, shorter than the MCAP magic");
                    self.damage(0, "start magic", reason, None);
                    self.done = true;
                    return;
                }
            }
        }
        let opcode = rest.first().copied();
        if opcode == Some(op::CHUNK) {
            if let Some((header, body)) = parse_partial_chunk(&rest[9.min(rest.len())..])
                .filter(|(h, body)| (body.len() as u64) >= h.compressed_size)
            {
                // All of the chunk's data is there: the record length is what is corrupt, so
                // the chunk is checked as a whole chunk.
                let body = &body[..header.compressed_size as usize];
                let before = self.salvage.damage.len();
                self.layout.chunks += 1;
                self.layout.compression.insert(header.compression.clone());
                self.read_chunk(at, header, body, false);
                if self.salvage.damage.len() == before {
                    let reason = format!(
                        "the record length runs past the end of the file ({} bytes left); \
                         the chunk itself is intact",
                        rest.len()
                    );
                    self.damage(at, "chunk record", reason, Some(0));
                }
                self.resync_scan(at + 1);
                return;
            }
            if let Some((header, body)) = parse_partial_chunk(&rest[9.min(rest.len())..]) {
                let before = self.salvage.damage.len();
                self.layout.chunks += 1;
                self.layout.compression.insert(header.compression.clone());
                self.read_chunk(at, header, body, true);
                if self.salvage.damage.len() > before {
                    // The chunk's own report says where inside it the file ends.
                    self.resync_scan(at + 1);
                    return;
                }
            }
        }
        let what = match opcode {
            Some(op) => record_name(op),
            None => "end of file".to_string(),
        };
        // Past the data section no message can be lost.
        let lost = self.layout.data_end.then_some(0);
        self.damage(
            at,
            &what,
            format!(
                "file is truncated: it ends {} bytes into this record, after message #{}",
                rest.len(),
                self.messages
            ),
            lost,
        );
        self.resync_scan(at + 1);
    }

    /// Marks the last damage as followed by the next record: its framing was intact.
    fn resumed_in_place(&mut self) {
        let next = self.offset;
        if let Some(d) = self.salvage.damage.last_mut() {
            d.resumed_at.get_or_insert(next);
        }
    }

    /// Starts a fresh linear reader at `offset`, a record boundary.
    fn restart(&mut self, offset: u64) {
        if offset < self.floor {
            self.done = true;
            return;
        }
        self.floor = offset + 1;
        match self.file.seek(SeekFrom::Start(offset)) {
            Ok(_) => {
                self.reader = linear_reader(true);
                self.offset = offset;
                if let Some(d) = self.salvage.damage.last_mut() {
                    if d.resumed_at.is_none() && d.offset < offset {
                        d.resumed_at = Some(offset);
                    }
                }
            }
            Err(e) => {
                let reason = format!("I/O error: {e}");
                self.damage(offset, "read", reason, None);
                self.done = true;
            }
        }
    }

    /// After damage that destroyed the record framing: goes on at the next well-formed chunk
    /// at or after `from`, else at the summary when the footer survives, else ends.
    fn resync_scan(&mut self, from: u64) {
        let from = from.max(self.floor);
        self.load_summary();
        let next = match find_chunk(&mut self.file, from) {
            Ok(n) => n,
            Err(e) => {
                tracing::debug!(bag = %self.path.display(), "searching for a chunk: {e}");
                None
            }
        };
        let summary = self.summary_start.filter(|&s| s >= from);
        match next.or(summary) {
            Some(at) => self.restart(at),
            None => self.done = true,
        }
    }

    /// Reads the summary through the footer, once: schemas and channels that the damage may
    /// have taken with it, and the statistics record's message count. A summary that does
    /// not parse is ignored.
    fn load_summary(&mut self) {
        if self.summary_loaded {
            return;
        }
        self.summary_loaded = true;
        let pos = self.file.stream_position().ok();
        let summary = read_summary(&mut self.file);
        if let Some(pos) = pos {
            // The linear reader continues from where it was fed.
            if self.file.seek(SeekFrom::Start(pos)).is_err() {
                self.done = true;
            }
        }
        let Some((start, records)) = summary else {
            return;
        };
        self.summary_start = Some(start);
        let mut pos = 0usize;
        while let Ok((opcode, body)) = inner_record(&records[pos..]) {
            pos += 9 + body.len();
            match opcode {
                op::SCHEMA | op::CHANNEL => {
                    if let Ok(rec) = mcap::parse_record(opcode, body) {
                        let known = match &rec {
                            Record::Schema { header, .. } => self.schemas.contains_key(&header.id),
                            Record::Channel(ch) => self.channels.contains_key(&ch.id),
                            _ => true,
                        };
                        if !known {
                            let _ = self.handle_record(start, rec);
                        }
                    }
                }
                op::STATISTICS => count_layout(&mut self.layout, &mut self.salvage, opcode, body),
                _ => {}
            }
            if pos >= records.len() {
                break;
            }
        }
    }

    /// Handles one parsed record; `Err((record, reason))` for damage in it.
    fn handle_record(&mut self, at: u64, rec: Record<'_>) -> Result<(), (String, String)> {
        match rec {
            Record::Schema { header, data } => {
                let def = SchemaDef {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data: data.into_owned(),
                };
                self.schemas.insert(def.id, Arc::new(def));
            }
            Record::Channel(ch) => {
                let schema = if ch.schema_id == 0 {
                    None
                } else {
                    match self.schemas.get(&ch.schema_id) {
                        Some(s) => Some(s.clone()),
                        None => {
                            return Err((
                                "channel record".to_string(),
                                format!(
                                    "channel {} names unknown schema {}",
                                    ch.topic, ch.schema_id
                                ),
                            ))
                        }
                    }
                };
                let def = ChannelDef {
                    id: ch.id,
                    topic: ch.topic,
                    message_encoding: ch.message_encoding,
                    metadata: ch.metadata,
                    schema,
                };
                self.channels.insert(def.id, Arc::new(def));
            }
            Record::Message { header, data } => {
                self.messages += 1;
                let number = self.messages;
                let Some(ch) = self.channels.get(&header.channel_id) else {
                    self.salvage.messages_undecodable += 1;
                    let err = Error::MessageUndecodable {
                        path: self.path.clone(),
                        offset: at,
                        number,
                        topic: format!("unknown channel {}", header.channel_id),
                        reason: "its channel record is missing".to_string(),
                    };
                    self.pending.push_back(Pending::Error(err));
                    return Ok(());
                };
                let raw = RawMessage {
                    channel: ch.clone(),
                    sequence: header.sequence,
                    log_time_ns: header.log_time,
                    publish_time_ns: header.publish_time,
                    data: data.into_owned(),
                };
                self.pending.push_back(Pending::Message { at, number, raw });
            }
            Record::Metadata(md) => {
                self.metadata.insert(md.name, md.metadata);
            }
            _ => {}
        }
        Ok(())
    }

    fn damage_error(&self, offset: u64, record: &str, reason: String) -> Error {
        Error::BagDamaged {
            path: self.path.clone(),
            offset,
            record: record.to_string(),
            reason,
        }
    }

    /// Records a damaged region and queues its error; reading goes on where the caller says.
    fn damage(&mut self, offset: u64, record: &str, reason: String, lost: Option<u64>) {
        let err = self.damage_error(offset, record, reason.clone());
        tracing::debug!("{err}");
        self.salvage.damage.push(Damage {
            offset,
            record: record.to_string(),
            reason,
            resumed_at: None,
            messages_lost: lost,
        });
        self.pending.push_back(Pending::Error(err));
        if !self.summary_loaded {
            self.load_summary();
        }
    }
}

impl<R: Read + Seek> Iterator for BagReader<R> {
    type Item = Result<BagMessage>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.pending.pop_front() {
                Some(Pending::Message { at, number, raw }) => {
                    let ch = &raw.channel;
                    let item = decode_payload(ch.schema_name(), &ch.message_encoding, &raw.data)
                        .map(|msg| BagMessage {
                            topic: ch.topic.clone(),
                            log_time_ns: raw.log_time_ns,
                            msg,
                        })
                        .map_err(|e| {
                            self.salvage.messages_undecodable += 1;
                            Error::MessageUndecodable {
                                path: self.path.clone(),
                                offset: at,
                                number,
                                topic: ch.topic.clone(),
                                reason: e.to_string(),
                            }
                        });
                    return Some(item);
                }
                Some(Pending::Error(e)) => return Some(Err(e)),
                None if self.done => return None,
                None => self.step(),
            }
        }
    }
}

/// Counts records that the stream does not otherwise use, from their raw bytes (mcap's
/// parser panics on some malformed ones).
fn count_layout(layout: &mut BagLayout, salvage: &mut Salvage, opcode: u8, data: &[u8]) {
    match opcode {
        op::HEADER => {
            if let Some((profile, library)) = parse_header(data) {
                layout.profile = Some(profile);
                layout.library = Some(library);
            }
        }
        op::MESSAGE_INDEX => layout.message_indexes += 1,
        op::METADATA => layout.metadata_records += 1,
        op::ATTACHMENT => layout.attachments += 1,
        op::DATA_END => layout.data_end = true,
        op::CHUNK_INDEX => layout.chunk_indexes += 1,
        op::FOOTER => layout.footer = true,
        op::STATISTICS => {
            if let Some(n) = data.get(..8).and_then(|b| b.try_into().ok()) {
                salvage.messages_expected = Some(u64::from_le_bytes(n));
            }
        }
        _ => {}
    }
}

/// Whether a chunk record body is exactly as long as its header says (writers do not pad).
fn chunk_fills_record(body: &[u8]) -> bool {
    parse_partial_chunk(body).is_some_and(|(h, _)| {
        (40 + h.compression.len() as u64).checked_add(h.compressed_size) == Some(body.len() as u64)
    })
}

/// Profile and library of a header record body.
fn parse_header(data: &[u8]) -> Option<(String, String)> {
    let mut pos = 0usize;
    let mut string = || -> Option<String> {
        let len = u32::from_le_bytes(data.get(pos..pos + 4)?.try_into().ok()?) as usize;
        let s = data.get(pos + 4..(pos + 4).checked_add(len)?)?;
        pos += 4 + len;
        Some(String::from_utf8_lossy(s).into_owned())
    };
    let profile = string()?;
    let library = string()?;
    Some((profile, library))
}

/// Whether `head` (bytes from a candidate record start at `at`) begins a chunk record whose
/// fields agree with each other and with the file size. Random bytes pass this with a
/// probability far below one in 2^60; a false hit would still fail the chunk's CRC.
fn plausible_chunk(head: &[u8], at: u64, file_len: u64) -> bool {
    if head.first() != Some(&op::CHUNK) {
        return false;
    }
    let Some(len) = head
        .get(1..9)
        .and_then(|b| b.try_into().ok())
        .map(u64::from_le_bytes)
    else {
        return false;
    };
    if len > RECORD_LIMIT as u64 || at.saturating_add(9).saturating_add(len) > file_len {
        return false;
    }
    let Some((h, _)) = parse_partial_chunk(&head[9..]) else {
        return false;
    };
    let fixed = 40 + h.compression.len() as u64;
    matches!(h.compression.as_str(), "" | "zstd" | "lz4")
        && h.uncompressed_size <= RECORD_LIMIT as u64
        && h.message_start_time <= h.message_end_time
        && fixed.checked_add(h.compressed_size) == Some(len)
}

/// Offset of the first plausible chunk record at or after `from`, reading the file in
/// bounded blocks.
fn find_chunk<R: Read + Seek>(file: &mut R, from: u64) -> std::io::Result<Option<u64>> {
    // Longest chunk header looked at: opcode, length, fixed fields, a 4-byte compression name.
    const HEAD: usize = 9 + 40 + 4;
    let file_len = file.seek(SeekFrom::End(0))?;
    let mut start = from;
    let mut buf = Vec::with_capacity(READ_STEP + HEAD);
    while start < file_len {
        file.seek(SeekFrom::Start(start))?;
        buf.clear();
        (&mut *file)
            .take((READ_STEP + HEAD) as u64)
            .read_to_end(&mut buf)?;
        let at_end = start + buf.len() as u64 >= file_len;
        let limit = if at_end {
            buf.len()
        } else {
            buf.len().saturating_sub(HEAD)
        };
        for i in 0..limit {
            if buf[i] == op::CHUNK && plausible_chunk(&buf[i..], start + i as u64, file_len) {
                return Ok(Some(start + i as u64));
            }
        }
        if at_end || limit == 0 {
            break;
        }
        start += limit as u64;
    }
    Ok(None)
}

/// The summary section found through an intact footer: its start offset and its records.
fn read_summary<R: Read + Seek>(file: &mut R) -> Option<(u64, Vec<u8>)> {
    const FOOTER: u64 = 9 + 20;
    let magic = mcap::MAGIC.len() as u64;
    let file_len = file.seek(SeekFrom::End(0)).ok()?;
    let footer_at = file_len.checked_sub(FOOTER + magic)?;
    file.seek(SeekFrom::Start(footer_at)).ok()?;
    let mut tail = [0u8; (9 + 20 + 8) as usize];
    file.read_exact(&mut tail).ok()?;
    if tail[29..] != *mcap::MAGIC || tail[0] != op::FOOTER || tail[1..9] != 20u64.to_le_bytes() {
        return None;
    }
    let start = u64::from_le_bytes(tail[9..17].try_into().ok()?);
    if start < magic || start >= footer_at || footer_at - start > RECORD_LIMIT as u64 {
        return None;
    }
    file.seek(SeekFrom::Start(start)).ok()?;
    let mut records = vec![0u8; (footer_at - start) as usize];
    file.read_exact(&mut records).ok()?;
    // The summary CRC covers the summary and the footer up to the CRC field itself.
    let saved = u32::from_le_bytes(tail[25..29].try_into().ok()?);
    if saved != 0 {
        let mut h = crc32fast::Hasher::new();
        h.update(&records);
        h.update(&tail[..25]);
        if h.finalize() != saved {
            return None;
        }
    }
    Some((start, records))
}

fn decode_payload(schema: &str, encoding: &str, data: &[u8]) -> Result<Decoded> {
    if encoding != "cdr" {
        return Ok(Decoded::Other {
            schema: schema.to_string(),
        });
    }
    Ok(match schema {
        Skeleton::TYPE_NAME => Decoded::Skeleton(cdr::decode(data)?),
        Objects::TYPE_NAME => Decoded::Objects(cdr::decode(data)?),
        FrameLabel::TYPE_NAME => Decoded::Label(cdr::decode(data)?),
        ActionSegmentation::TYPE_NAME => Decoded::Actions(cdr::decode(data)?),
        ActionSegment::TYPE_NAME => Decoded::Segment(cdr::decode(data)?),
        _ => Decoded::Other {
            schema: schema.to_string(),
        },
    })
}

/// Whether `opcode` is a record type of MCAP v1 (private records, 0x80 and up, aside).
fn known_opcode(opcode: u8) -> bool {
    (op::HEADER..=op::DATA_END).contains(&opcode)
}

/// Whether the reader needs to parse records of this kind. Indexes, statistics, attachments and
/// the like are skipped unparsed: the stream does not use them, and mcap's parser panics on some
/// malformed ones (a short attachment record, found by fuzz/bag_reader).
fn needed(opcode: u8) -> bool {
    matches!(
        opcode,
        op::SCHEMA | op::CHANNEL | op::MESSAGE | op::CHUNK | op::METADATA
    )
}

/// The opcode and body of the record at the start of `buf` (inside a chunk).
fn inner_record(buf: &[u8]) -> Result<(u8, &[u8]), String> {
    let head = buf
        .get(..9)
        .ok_or_else(|| format!("record header cut short ({} bytes left)", buf.len()))?;
    let opcode = head[0];
    let mut len = [0u8; 8];
    len.copy_from_slice(&head[1..9]);
    let len = u64::from_le_bytes(len);
    if opcode == op::CHUNK {
        return Err("a chunk record inside a chunk".to_string());
    }
    let body = usize::try_from(len)
        .ok()
        .and_then(|l| buf.get(9..9usize.checked_add(l)?))
        .ok_or_else(|| {
            format!(
                "{} of {len} bytes runs past the end of the chunk",
                record_name(opcode)
            )
        })?;
    Ok((opcode, body))
}

/// Decompresses a chunk's records, reading at most `size` bytes of output. On failure returns
/// what was decompressed before it, so a truncated chunk still yields its complete records.
fn decompress(compression: &str, data: &[u8], size: usize) -> Result<Vec<u8>, (Vec<u8>, String)> {
    let mut out = Vec::with_capacity(size.min(data.len().saturating_mul(8)).min(RECORD_LIMIT));
    let res = match compression {
        "" => {
            out.extend_from_slice(&data[..data.len().min(size)]);
            Ok(())
        }
        "zstd" => zstd::stream::read::Decoder::new(data)
            .and_then(|d| d.take(size as u64).read_to_end(&mut out).map(|_| ())),
        "lz4" => lz4::Decoder::new(data)
            .and_then(|d| d.take(size as u64).read_to_end(&mut out).map(|_| ())),
        other => return Err((out, format!("unsupported chunk compression `{other}`"))),
    };
    match res {
        Ok(()) => Ok(out),
        Err(e) => Err((out, e.to_string())),
    }
}

/// Parses the fixed part of a chunk record body that may be cut short; returns the header and
/// whatever compressed bytes are present. Hand-written because mcap only parses whole records.
fn parse_partial_chunk(body: &[u8]) -> Option<(ChunkHeader, &[u8])> {
    fn u64_at(b: &[u8], at: usize) -> Option<u64> {
        Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
    }
    fn u32_at(b: &[u8], at: usize) -> Option<u32> {
        Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
    }
    let message_start_time = u64_at(body, 0)?;
    let message_end_time = u64_at(body, 8)?;
    let uncompressed_size = u64_at(body, 16)?;
    let uncompressed_crc = u32_at(body, 24)?;
    let name_len = u32_at(body, 28)? as usize;
    let name = body.get(32..32usize.checked_add(name_len)?)?;
    let compression = std::str::from_utf8(name).ok()?.to_string();
    let after = 32 + name_len;
    let compressed_size = u64_at(body, after)?;
    let data = body.get(after + 8..)?;
    let header = ChunkHeader {
        message_start_time,
        message_end_time,
        uncompressed_size,
        uncompressed_crc,
        compression,
        compressed_size,
    };
    Some((header, data))
}

fn record_name(opcode: u8) -> String {
    match opcode {
        op::HEADER => "header record",
        op::FOOTER => "footer record",
        op::SCHEMA => "schema record",
        op::CHANNEL => "channel record",
        op::MESSAGE => "message record",
        op::CHUNK => "chunk record",
        op::MESSAGE_INDEX => "message index record",
        op::CHUNK_INDEX => "chunk index record",
        op::ATTACHMENT => "attachment record",
        op::ATTACHMENT_INDEX => "attachment index record",
        op::STATISTICS => "statistics record",
        op::METADATA => "metadata record",
        op::METADATA_INDEX => "metadata index record",
        op::SUMMARY_OFFSET => "summary offset record",
        op::DATA_END => "data end record",
        _ => return format!("record with opcode {opcode:#04x}"),
    }
    .to_string()
}

fn bag_err(path: &Path, what: String) -> Error {
    Error::Bag {
        path: path.to_path_buf(),
        what,
    }
}

/// The entries of the `owas` metadata record for `take`.
pub fn take_metadata(take: &Take) -> BTreeMap<String, String> {
    let mut md = BTreeMap::new();
    md.insert("name".to_string(), take.name.clone());
    md.insert("layout".to_string(), take.layout.clone());
    if let Some(split) = take.split {
        md.insert("split".to_string(), split.as_str().to_string());
    }
    if let Some(subject) = &take.subject {
        md.insert("subject".to_string(), subject.clone());
    }
    for (k, v) in &take.meta {
        md.insert(format!("{META_PREFIX}{k}"), v.clone());
    }
    md
}

/// Writes `take` to `path`: the `owas` metadata record first, then the skeleton, objects and
/// label messages in the take's arrival order, logged at the times
/// [`take_arrivals`] gives them (the message stamps, for a take whose stamps
/// never go backwards).
pub fn write_take(path: &Path, take: &Take) -> Result<()> {
    write_take_with(path, take, &BagWriteOptions::default())
}

/// [`write_take`] with explicit writer options.
pub fn write_take_with(path: &Path, take: &Take, opts: &BagWriteOptions) -> Result<()> {
    let mut w = BagWriter::create_atomic(path, opts)?;
    w.write_metadata(OWAS_METADATA, &take_metadata(take))?;
    for (t, m) in take_arrivals(take) {
        match m {
            TakeMessage::Skeleton(s) => w.write(SKELETON_TOPIC, t, s)?,
            TakeMessage::Objects(o) => w.write(OBJECTS_TOPIC, t, o)?,
            TakeMessage::Label(l) => w.write(LABELS_TOPIC, t, l)?,
        }
    }
    w.finish()?;
    tracing::debug!(path = %path.display(), take = %take.name, "wrote bag");
    Ok(())
}

/// Reads a take written by [`write_take`] (or any bag with an `owas` metadata record and the
/// skeleton / objects / labels topics). Fails on the first damaged record or message.
pub fn read_take(path: &Path) -> Result<Take> {
    let mut reader = BagReader::open(path)?;
    let mut take = Take::default();
    for item in reader.by_ref() {
        add_to_take(&mut take, item?);
    }
    take_from_metadata(path, reader.owas_metadata(), take)
}

/// Reads a take from a bag that may be damaged: every readable message around the damage is
/// kept, undecodable messages are skipped, and what was found comes back with the take. An
/// error only when nothing usable is left: the bag cannot be opened, or its `owas` metadata
/// record is missing or incomplete.
pub fn read_take_salvaged(path: &Path) -> Result<(Take, Salvage)> {
    let mut reader = BagReader::open(path)?;
    let mut take = Take::default();
    for item in reader.by_ref() {
        match item {
            Ok(m) => add_to_take(&mut take, m),
            Err(e) => tracing::debug!("{e}"),
        }
    }
    let salvage = reader.salvage();
    let take = take_from_metadata(path, reader.owas_metadata(), take).map_err(|e| {
        match salvage.damage.first() {
            // The metadata went with the damage: say so rather than only that it is missing.
            Some(d) if reader.owas_metadata().is_none() => Error::BagDamaged {
                path: path.to_path_buf(),
                offset: d.offset,
                record: d.record.clone(),
                reason: d.reason.clone(),
            },
            _ => e,
        }
    })?;
    Ok((take, salvage))
}

fn add_to_take(take: &mut Take, m: BagMessage) {
    match (m.topic.as_str(), m.msg) {
        (SKELETON_TOPIC, Decoded::Skeleton(s)) => take.skeletons.push(s),
        (OBJECTS_TOPIC, Decoded::Objects(o)) => take.objects.push(o),
        (LABELS_TOPIC, Decoded::Label(l)) => take.labels.push(l),
        (topic, msg) => tracing::debug!(topic, ?msg, "ignoring message not part of a take"),
    }
}

/// Fills the take's name, layout, split, subject and extra keys from its `owas` metadata.
fn take_from_metadata(
    path: &Path,
    md: Option<&BTreeMap<String, String>>,
    mut take: Take,
) -> Result<Take> {
    let Some(md) = md else {
        return Err(bag_err(
            path,
            format!("no `{OWAS_METADATA}` metadata record"),
        ));
    };
    take.name = md.get("name").cloned().unwrap_or_default();
    if take.name.is_empty() {
        take.name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
    }
    take.layout = md
        .get("layout")
        .cloned()
        .ok_or_else(|| bag_err(path, "the owas metadata has no `layout`".to_string()))?;
    take.split = match md.get("split") {
        None => None,
        Some(s) => Some(
            Split::parse(s)
                .ok_or_else(|| bag_err(path, format!("unknown split `{s}` in metadata")))?,
        ),
    };
    take.subject = md.get("subject").cloned();
    take.meta = md
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix(META_PREFIX)
                .map(|k| (k.to_string(), v.clone()))
        })
        .collect();
    Ok(take)
}

/// All bags under `paths`, sorted: `*.mcap` files as given or found in folders recursively, and
/// rosbag2 directories (each one bag: the MCAP file its `metadata.yaml` names).
pub fn find_bags(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(p: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        if rosbag2::is_directory(p) {
            out.push(rosbag2::resolve(p)?);
        } else if p.is_dir() {
            let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| Error::io(p, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .collect();
            entries.sort();
            for e in entries {
                walk(&e, out)?;
            }
        } else if p.extension().is_some_and(|e| e == "mcap") {
            out.push(p.to_path_buf());
        } else if !p.exists() {
            return Err(Error::Input(format!("{} does not exist", p.display())));
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        walk(p, &mut out)?;
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Whether two paths name the same existing file.
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}
