//! ROS 2 bags in MCAP: profile `ros2`, `ros2msg` schemas with their dependencies (rosbag2
//! convention), `cdr` message encoding, zstd-compressed chunks.
//!
//! [`write_take`] / [`read_take`] store a whole [`Take`]; [`BagWriter`] / [`BagReader`] stream
//! any of the project's messages. The reader runs mcap's sans-io linear reader over a `File`, so
//! its memory is bounded by one chunk, not by the bag. Damage (truncation, corrupt bytes) ends
//! the stream with [`Error::BagDamaged`], which names the byte offset and the record; every
//! complete message before the damage is yielded first.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::{op, ChunkHeader, MessageHeader, Metadata, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::data::{Split, Take};
use crate::error::{Error, Result};
use crate::msg::{
    cdr, ActionSegment, ActionSegmentation, FrameLabel, Objects, RosMessage, Skeleton,
};

/// Topic of `owas_msgs/Skeleton` input frames.
pub const SKELETON_TOPIC: &str = "/owas/skeleton";
/// Topic of `owas_msgs/Objects` input frames.
pub const OBJECTS_TOPIC: &str = "/owas/objects";
/// Topic of `owas_msgs/FrameLabel` ground truth.
pub const LABELS_TOPIC: &str = "/owas/labels";
/// Topic of `owas_msgs/ActionSegmentation` per-frame decisions.
pub const ACTIONS_TOPIC: &str = "/owas/actions";
/// Topic of `owas_msgs/ActionSegment` closed segments.
pub const SEGMENTS_TOPIC: &str = "/owas/segments";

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
/// writer dropped without it leaves a bag without summary (still readable up to its last chunk).
pub struct BagWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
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
        let id = self
            .writer
            .add_channel(schema_id, topic, "cdr", &BTreeMap::new())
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

#[derive(Debug, Clone)]
struct ChannelInfo {
    topic: String,
    schema: String,
    encoding: String,
}

/// Streams the messages of a bag in file order, with memory bounded by one chunk.
///
/// Yields `Err` once for damage and then ends; a single message whose payload does not decode
/// as its schema's type is reported as an `Err` item and reading goes on.
pub struct BagReader<R = File> {
    path: PathBuf,
    file: R,
    reader: LinearReader,
    /// File offset of the next top-level record the linear reader will yield.
    offset: u64,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, ChannelInfo>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    pending: VecDeque<Result<BagMessage>>,
    messages: u64,
    chunks: u64,
    done: bool,
}

impl BagReader<File> {
    /// Opens `path` and reads ahead to the first message, so that metadata written before the
    /// messages (as [`write_take`] does) is available from [`BagReader::metadata`] at once.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        Ok(Self::from_reader(file, path))
    }
}

impl<R: Read + Seek> BagReader<R> {
    /// Reads a bag from any seekable byte source positioned at its start; `name` is used in
    /// errors. Like [`BagReader::open`], it reads ahead to the first message.
    pub fn from_reader(file: R, path: &Path) -> Self {
        let opts = LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_validate_data_section_crc(true)
            .with_record_length_limit(RECORD_LIMIT);
        let mut r = BagReader {
            path: path.to_path_buf(),
            file,
            reader: LinearReader::new_with_options(opts),
            offset: mcap::MAGIC.len() as u64,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            metadata: BTreeMap::new(),
            pending: VecDeque::new(),
            messages: 0,
            chunks: 0,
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

    /// The `owas` metadata record seen so far (see [`write_take`]).
    pub fn owas_metadata(&self) -> Option<&BTreeMap<String, String>> {
        self.metadata(OWAS_METADATA)
    }

    /// Number of messages yielded or queued so far.
    pub fn messages_read(&self) -> u64 {
        self.messages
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
                Some(Err(mcap::McapError::BadMagic)) => {
                    let err = self.damage(0, "start magic", "not an MCAP file".to_string());
                    self.fail(err);
                    return;
                }
                Some(Err(e)) => {
                    let err = self.damage(self.offset, "top-level record", e.to_string());
                    self.fail(err);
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
                            let err = Error::io(&self.path, e);
                            self.fail(err);
                            return;
                        }
                    }
                }
                LinearReadEvent::Record { data, opcode } => {
                    let at = self.offset;
                    self.offset += 9 + data.len() as u64;
                    if !needed(opcode) {
                        return;
                    }
                    // The chunk is copied out because the reader's buffer is reused.
                    let rec = match mcap::parse_record(opcode, data) {
                        Ok(rec) => rec.into_owned(),
                        Err(e) => {
                            let err = self.damage(at, &record_name(opcode), e.to_string());
                            self.fail(err);
                            return;
                        }
                    };
                    self.handle_top(at, rec);
                    return;
                }
            }
        }
    }

    fn handle_top(&mut self, at: u64, rec: Record<'static>) {
        match rec {
            Record::Chunk { header, data } => {
                self.chunks += 1;
                self.read_chunk(at, header, &data, false);
            }
            other => {
                if let Err(err) = self.handle_record(at, other) {
                    self.fail(err);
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
        let what = format!("chunk record #{}", self.chunks);
        if header.uncompressed_size > RECORD_LIMIT as u64 {
            let reason = format!(
                "chunk claims {} uncompressed bytes (limit {RECORD_LIMIT})",
                header.uncompressed_size
            );
            let err = self.damage(at, &what, reason);
            self.fail(err);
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
                let err = self.damage(
                    at,
                    &format!("{what}, after message #{}", self.messages),
                    reason,
                );
                self.fail(err);
                return;
            }
        }
        // The records inside a chunk are walked here (plain MCAP framing) rather than with
        // mcap's flattening reader, which accepts a chunk nested in a chunk and can panic on one.
        let mut pos = 0usize;
        let mut i = 0usize;
        while pos < records.len() {
            let rest = &records[pos..];
            let step: Result<usize> = match inner_record(rest) {
                Ok((opcode, body)) if !needed(opcode) => Ok(9 + body.len()),
                Ok((opcode, body)) => match mcap::parse_record(opcode, body) {
                    Ok(rec) => self.handle_record(at, rec).map(|()| 9 + body.len()),
                    Err(e) => {
                        let place = format!(
                            "{what}, inner {}, after message #{}",
                            record_name(opcode),
                            self.messages
                        );
                        Err(self.damage(at, &place, e.to_string()))
                    }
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
                    let place = format!(
                        "{what}, inner record #{i}, after message #{}",
                        self.messages
                    );
                    Err(self.damage(at, &place, reason))
                }
            };
            match step {
                Ok(n) => {
                    pos += n;
                    i += 1;
                }
                Err(err) => {
                    self.fail(err);
                    return;
                }
            }
        }
        // A partial chunk ends here without error when its last record happened to be complete;
        // the caller reports the truncation either way.
    }

    /// The linear reader hit the end of the file inside the record that starts at `self.offset`.
    /// If that record is a chunk, the messages it fully contains are still recovered.
    fn salvage_truncated(&mut self) {
        let at = self.offset;
        let mut rest = Vec::new();
        let read = self.file.seek(SeekFrom::Start(at)).and_then(|_| {
            (&mut self.file)
                .take(RECORD_LIMIT as u64 + 9)
                .read_to_end(&mut rest)
        });
        if let Err(e) = read {
            let err = Error::io(&self.path, e);
            self.fail(err);
            return;
        }
        if rest.is_empty() {
            if let Ok(len) = self.file.seek(SeekFrom::End(0)) {
                if len < mcap::MAGIC.len() as u64 {
                    let reason = format!("file is {len} bytes, shorter than the MCAP magic");
                    let err = self.damage(0, "start magic", reason);
                    self.fail(err);
                    return;
                }
            }
        }
        let opcode = rest.first().copied();
        if opcode == Some(op::CHUNK) {
            if let Some((header, body)) = parse_partial_chunk(&rest[9.min(rest.len())..]) {
                self.chunks += 1;
                self.read_chunk(at, header, body, true);
                if self.done {
                    return;
                }
            }
        }
        let what = match opcode {
            Some(op) => record_name(op),
            None => "end of file".to_string(),
        };
        let err = self.damage(
            at,
            &what,
            format!(
                "file is truncated: it ends {} bytes into this record, after message #{}",
                rest.len(),
                self.messages
            ),
        );
        self.fail(err);
    }

    fn handle_record(&mut self, at: u64, rec: Record<'_>) -> Result<()> {
        match rec {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(ch) => {
                let schema = if ch.schema_id == 0 {
                    String::new()
                } else {
                    match self.schemas.get(&ch.schema_id) {
                        Some(s) => s.clone(),
                        None => {
                            return Err(self.damage(
                                at,
                                "channel",
                                format!(
                                    "channel {} names unknown schema {}",
                                    ch.topic, ch.schema_id
                                ),
                            ))
                        }
                    }
                };
                self.channels.insert(
                    ch.id,
                    ChannelInfo {
                        topic: ch.topic,
                        schema,
                        encoding: ch.message_encoding,
                    },
                );
            }
            Record::Message { header, data } => {
                let Some(ch) = self.channels.get(&header.channel_id) else {
                    return Err(self.damage(
                        at,
                        "message",
                        format!("message names unknown channel {}", header.channel_id),
                    ));
                };
                self.messages += 1;
                let item = decode_payload(&ch.schema, &ch.encoding, &data)
                    .map(|msg| BagMessage {
                        topic: ch.topic.clone(),
                        log_time_ns: header.log_time,
                        msg,
                    })
                    .map_err(|e| {
                        self.damage(
                            at,
                            &format!("message #{} on {}", self.messages, ch.topic),
                            e.to_string(),
                        )
                    });
                self.pending.push_back(item);
            }
            Record::Metadata(md) => {
                self.metadata.insert(md.name, md.metadata);
            }
            _ => {}
        }
        Ok(())
    }

    fn damage(&self, offset: u64, record: &str, reason: String) -> Error {
        Error::BagDamaged {
            path: self.path.clone(),
            offset,
            record: record.to_string(),
            reason,
        }
    }

    fn fail(&mut self, err: Error) {
        tracing::warn!("{err}");
        self.pending.push_back(Err(err));
        self.done = true;
    }
}

impl<R: Read + Seek> Iterator for BagReader<R> {
    type Item = Result<BagMessage>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                return Some(item);
            }
            if self.done {
                return None;
            }
            self.step();
        }
    }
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

fn stamp_ns(t: crate::msg::Time) -> u64 {
    // Log times are unsigned; stamps before the clock's epoch are clamped to it.
    u64::try_from(t.to_nanos()).unwrap_or(0)
}

/// Writes `take` to `path`: the `owas` metadata record first, then the skeleton, objects and
/// label messages in stamp order (log time = message stamp).
pub fn write_take(path: &Path, take: &Take) -> Result<()> {
    write_take_with(path, take, &BagWriteOptions::default())
}

/// [`write_take`] with explicit writer options.
pub fn write_take_with(path: &Path, take: &Take, opts: &BagWriteOptions) -> Result<()> {
    let mut w = BagWriter::create_with(path, opts)?;
    w.write_metadata(OWAS_METADATA, &take_metadata(take))?;
    // (stamp, topic order, index): a stable merge keeps each topic's own order.
    let mut order: Vec<(u64, u8, usize)> =
        Vec::with_capacity(take.skeletons.len() + take.objects.len() + take.labels.len());
    order.extend(
        take.skeletons
            .iter()
            .enumerate()
            .map(|(i, m)| (stamp_ns(m.header.stamp), 0, i)),
    );
    order.extend(
        take.objects
            .iter()
            .enumerate()
            .map(|(i, m)| (stamp_ns(m.header.stamp), 1, i)),
    );
    order.extend(
        take.labels
            .iter()
            .enumerate()
            .map(|(i, m)| (stamp_ns(m.stamp), 2, i)),
    );
    order.sort_by_key(|&(t, k, _)| (t, k));
    for (t, kind, i) in order {
        match kind {
            0 => w.write(SKELETON_TOPIC, t, &take.skeletons[i])?,
            1 => w.write(OBJECTS_TOPIC, t, &take.objects[i])?,
            _ => w.write(LABELS_TOPIC, t, &take.labels[i])?,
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
        let m = item?;
        match (m.topic.as_str(), m.msg) {
            (SKELETON_TOPIC, Decoded::Skeleton(s)) => take.skeletons.push(s),
            (OBJECTS_TOPIC, Decoded::Objects(o)) => take.objects.push(o),
            (LABELS_TOPIC, Decoded::Label(l)) => take.labels.push(l),
            (topic, msg) => tracing::debug!(topic, ?msg, "ignoring message not part of a take"),
        }
    }
    let Some(md) = reader.owas_metadata() else {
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
