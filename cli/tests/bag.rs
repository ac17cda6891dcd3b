//! MCAP bags: take round trip, the streaming reader, the on-disk format (checked with mcap's
//! own whole-file reader), and damage handling (truncation and corruption).

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::OnceLock;

use owas::bag::{self, BagMessage, BagReader, BagWriteOptions, BagWriter, Decoded};
use owas::data::{Split, Take};
use owas::msg::{
    ActionSegment, ActionSegmentation, FrameAction, FrameLabel, Header, Object, Objects, Point,
    Skeleton, Time,
};
use owas::Error;

/// A path in this test binary's scratch folder, shared by its tests (files have unique names).
fn tmp(name: &str) -> PathBuf {
    // A static is never dropped, so the folder outlives every test.
    static DIR: OnceLock<common::TestDir> = OnceLock::new();
    DIR.get_or_init(|| common::tempdir("bag-test")).join(name)
}

fn t(ns: i64) -> Time {
    Time::from_nanos(ns)
}

/// A take whose three streams have different rates and offsets, like real sensors.
fn sample_take(frames: usize) -> Take {
    let mut take = Take {
        name: "subject3_take7".into(),
        layout: "bimacs".into(),
        split: Some(Split::Val),
        subject: Some("subject3".into()),
        ..Default::default()
    };
    take.meta.insert("seed".into(), "42".into());
    take.meta.insert(
        "name".into(),
        "meta keys may collide with fixed keys".into(),
    );
    for i in 0..frames {
        let ns = 1_000_000_000 + i as i64 * 33_333_333;
        take.skeletons.push(Skeleton {
            header: Header {
                stamp: t(ns),
                frame_id: "world".into(),
            },
            joint_names: if i == 0 {
                vec!["head".into(), "neck".into()]
            } else {
                vec![]
            },
            positions: (0..26)
                .map(|j| Point {
                    x: i as f64 * 0.01,
                    y: j as f64 * -0.5,
                    z: 1.0 + (i * j) as f64 * 1e-3,
                })
                .collect(),
            confidence: (0..26).map(|j| if j == 5 { 0.0 } else { 0.9 }).collect(),
        });
        take.objects.push(Objects {
            header: Header {
                stamp: t(ns + 4_000_000),
                frame_id: "world".into(),
            },
            objects: vec![Object {
                label: if i % 2 == 0 {
                    "knife".into()
                } else {
                    "cup".into()
                },
                instance_id: (i % 3) as i32,
                center: Point {
                    x: 0.1,
                    y: 0.2,
                    z: i as f64,
                },
                corners: if i % 4 == 0 {
                    vec![Point::default(); 8]
                } else {
                    vec![]
                },
                confidence: 0.75,
            }],
        });
        take.labels.push(FrameLabel {
            stamp: t(ns),
            label_id: if i % 10 == 9 { -1 } else { (i / 10) as i32 },
            label_name: if i % 10 == 9 {
                String::new()
            } else {
                format!("action{}", i / 10)
            },
        });
    }
    take
}

#[test]
fn take_round_trip() {
    let take = sample_take(40);
    let p = tmp("roundtrip.mcap");
    bag::write_take(&p, &take).expect("write");
    let back = bag::read_take(&p).expect("read");
    assert_eq!(back, take);

    let mut minimal = sample_take(3);
    minimal.split = None;
    minimal.subject = None;
    minimal.meta.clear();
    minimal.labels.clear();
    let p = tmp("minimal.mcap");
    bag::write_take(&p, &minimal).expect("write");
    assert_eq!(bag::read_take(&p).expect("read"), minimal);
}

#[test]
fn streaming_reader_yields_all_types_in_order() {
    let p = tmp("stream.mcap");
    let mut w = BagWriter::create(&p).expect("create");
    let mut md = BTreeMap::new();
    md.insert("layout".to_string(), "h2o".to_string());
    w.write_metadata("owas", &md).expect("metadata");
    let fa = FrameAction {
        stamp: t(5),
        label_id: 4,
        label_name: "novel".into(),
        novel: true,
        ..Default::default()
    };
    let seg = ActionSegment {
        start: t(1),
        end: t(9),
        num_frames: 9,
        ..Default::default()
    };
    let acts = ActionSegmentation {
        header: Header::default(),
        frames: vec![fa.clone(), fa],
    };
    w.write(bag::SKELETON_TOPIC, 10, &Skeleton::default())
        .unwrap();
    w.write(bag::OBJECTS_TOPIC, 11, &Objects::default())
        .unwrap();
    w.write(bag::LABELS_TOPIC, 12, &FrameLabel::default())
        .unwrap();
    w.write(bag::ACTIONS_TOPIC, 13, &acts).unwrap();
    w.write(bag::SEGMENTS_TOPIC, 14, &seg).unwrap();
    w.write("/other/header", 15, &Header::default()).unwrap();
    // A topic keeps its type.
    assert!(w
        .write(bag::SKELETON_TOPIC, 16, &FrameLabel::default())
        .is_err());
    w.finish().expect("finish");

    let r = BagReader::open(&p).expect("open");
    assert_eq!(
        r.owas_metadata()
            .and_then(|m| m.get("layout"))
            .map(String::as_str),
        Some("h2o")
    );
    let got: Vec<BagMessage> = r.collect::<Result<_, _>>().expect("no damage");
    let want = vec![
        (
            bag::SKELETON_TOPIC,
            10,
            Decoded::Skeleton(Skeleton::default()),
        ),
        (bag::OBJECTS_TOPIC, 11, Decoded::Objects(Objects::default())),
        (bag::LABELS_TOPIC, 12, Decoded::Label(FrameLabel::default())),
        (bag::ACTIONS_TOPIC, 13, Decoded::Actions(acts)),
        (bag::SEGMENTS_TOPIC, 14, Decoded::Segment(seg)),
        (
            "/other/header",
            15,
            Decoded::Other {
                schema: "std_msgs/msg/Header".into(),
            },
        ),
    ];
    assert_eq!(got.len(), want.len());
    for (g, (topic, time, msg)) in got.iter().zip(want) {
        assert_eq!(
            (g.topic.as_str(), g.log_time_ns, &g.msg),
            (topic, time, &msg)
        );
    }
}

#[test]
fn on_disk_format_is_ros2_mcap() {
    let p = tmp("format.mcap");
    bag::write_take(&p, &sample_take(5)).expect("write");
    let bytes = std::fs::read(&p).expect("read file");
    let mut profile = None;
    let mut compressions = Vec::new();
    let mut owas_md = None;
    for rec in mcap::read::LinearReader::new(&bytes).expect("mcap") {
        match rec.expect("record") {
            mcap::records::Record::Header(h) => profile = Some(h.profile),
            mcap::records::Record::Chunk { header, .. } => compressions.push(header.compression),
            mcap::records::Record::Metadata(m) if m.name == "owas" => owas_md = Some(m.metadata),
            _ => {}
        }
    }
    assert_eq!(profile.as_deref(), Some("ros2"));
    assert!(
        !compressions.is_empty() && compressions.iter().all(|c| c == "zstd"),
        "{compressions:?}"
    );
    let md = owas_md.expect("owas metadata");
    assert_eq!(md.get("layout").map(String::as_str), Some("bimacs"));
    assert_eq!(md.get("split").map(String::as_str), Some("val"));
    assert_eq!(md.get("subject").map(String::as_str), Some("subject3"));
    assert_eq!(md.get("meta.seed").map(String::as_str), Some("42"));

    let mut n = 0;
    for m in mcap::MessageStream::new(&bytes).expect("stream") {
        let m = m.expect("message");
        let schema = m.channel.schema.as_ref().expect("schema");
        assert_eq!(schema.encoding, "ros2msg");
        assert_eq!(m.channel.message_encoding, "cdr");
        let text = std::str::from_utf8(&schema.data).expect("utf-8 schema");
        // Every take topic depends on Time, directly or through Header.
        assert!(text.contains(&format!(
            "{}\nMSG: builtin_interfaces/msg/Time\n",
            "=".repeat(80)
        )));
        if m.channel.topic == bag::SKELETON_TOPIC {
            assert_eq!(schema.name, "owas_msgs/msg/Skeleton");
        }
        n += 1;
    }
    assert_eq!(n, 15);
}

/// Top-level records of a bag as (offset, opcode, total length), found by walking the
/// record framing directly.
fn top_records(bytes: &[u8]) -> Vec<(u64, u8, u64)> {
    let mut out = Vec::new();
    let mut at = 8usize;
    while at + 9 <= bytes.len() - 8 {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        out.push((at as u64, op, 9 + len as u64));
        at += 9 + len;
    }
    out
}

/// Message counts of each chunk, with the chunk's offset and length.
fn chunks(bytes: &[u8]) -> Vec<(u64, u64, usize)> {
    let mut out = Vec::new();
    for (at, op, len) in top_records(bytes) {
        if op != 0x06 {
            continue;
        }
        let body = &bytes[at as usize + 9..(at + len) as usize];
        let rec = mcap::parse_record(op, body).expect("chunk");
        let mcap::records::Record::Chunk { header, data } = rec else {
            panic!("not a chunk")
        };
        let n = mcap::read::ChunkReader::new(header, &data)
            .expect("chunk reader")
            .filter(|r| matches!(r, Ok(mcap::records::Record::Message { .. })))
            .count();
        out.push((at, len, n));
    }
    out
}

fn all_messages(p: &std::path::Path) -> Vec<BagMessage> {
    BagReader::open(p)
        .expect("open")
        .collect::<Result<_, _>>()
        .expect("clean bag")
}

/// Reads a damaged bag: the Ok items before the first error, the first error, and whether
/// anything came after it.
fn read_damaged(p: &std::path::Path) -> (Vec<BagMessage>, Error, usize) {
    let mut ok = Vec::new();
    let mut it = BagReader::open(p).expect("open");
    for item in it.by_ref() {
        match item {
            Ok(m) => ok.push(m),
            Err(e) => {
                let rest = it.count();
                return (ok, e, rest);
            }
        }
    }
    panic!(
        "damaged bag {} read without error ({} messages)",
        p.display(),
        ok.len()
    );
}

fn small_chunks(zstd: bool) -> BagWriteOptions {
    BagWriteOptions {
        chunk_size: 8 << 10,
        zstd,
    }
}

#[test]
fn truncated_bag_yields_complete_messages_then_says_where() {
    for zstd in [true, false] {
        let p = tmp(&format!("full-{zstd}.mcap"));
        bag::write_take_with(&p, &sample_take(120), &small_chunks(zstd)).expect("write");
        let full = all_messages(&p);
        let bytes = std::fs::read(&p).unwrap();
        let ch = chunks(&bytes);
        assert!(ch.len() >= 4, "want several chunks, got {}", ch.len());
        // Cut in the middle of the third chunk.
        let (at, len, _) = ch[2];
        let cut = (at + len / 2) as usize;
        let q = tmp(&format!("cut-{zstd}.mcap"));
        std::fs::write(&q, &bytes[..cut]).unwrap();
        let (ok, err, rest) = read_damaged(&q);
        assert_eq!(rest, 0, "nothing after the damage");
        let before: usize = ch[..2].iter().map(|c| c.2).sum();
        assert!(
            ok.len() >= before,
            "lost complete chunks: {} < {before}",
            ok.len()
        );
        assert!(ok.len() < full.len());
        assert_eq!(
            &ok[..],
            &full[..ok.len()],
            "salvaged messages are the bag's prefix"
        );
        if !zstd {
            // Uncompressed, the messages wholly before the cut are recoverable from the chunk.
            assert!(ok.len() > before, "nothing salvaged from the cut chunk");
        }
        match &err {
            Error::BagDamaged {
                offset,
                record,
                reason,
                ..
            } => {
                assert_eq!(*offset, at, "offset of the cut chunk");
                assert!(record.contains("chunk"), "{record}");
                assert!(
                    reason.contains("truncated") || reason.contains("ends inside"),
                    "{reason}"
                );
            }
            other => panic!("want BagDamaged, got {other}"),
        }
        let text = err.to_string();
        assert!(text.contains(&format!("byte offset {at}")), "{text}");
        assert!(bag::read_take(&q).is_err());

        // Cut just after the last chunk, in the summary: every message survives.
        let last = ch.last().unwrap();
        let q2 = tmp(&format!("cut-summary-{zstd}.mcap"));
        std::fs::write(&q2, &bytes[..(last.0 + last.1 + 5) as usize]).unwrap();
        let (ok2, err2, _) = read_damaged(&q2);
        assert_eq!(ok2, full);
        assert!(matches!(err2, Error::BagDamaged { .. }), "{err2}");
    }
    // A file cut inside the magic is not an MCAP file at all.
    let q = tmp("tiny.mcap");
    std::fs::write(&q, b"\x89MC").unwrap();
    let (ok, err, _) = read_damaged(&q);
    assert!(ok.is_empty());
    assert!(matches!(err, Error::BagDamaged { offset: 0, .. }), "{err}");
    // Neither is a file that does not start with the magic.
    std::fs::write(&q, b"not an mcap file at all").unwrap();
    let (ok, err, _) = read_damaged(&q);
    assert!(ok.is_empty());
    assert!(matches!(err, Error::BagDamaged { offset: 0, .. }), "{err}");
}

#[test]
fn corrupt_bag_yields_messages_before_damage_and_names_the_chunk() {
    let p = tmp("corrupt-src.mcap");
    bag::write_take_with(&p, &sample_take(120), &small_chunks(true)).expect("write");
    let full = all_messages(&p);
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    let (at, len, _) = ch[1];

    // Garbage over the middle of the second chunk's compressed data.
    let mut bad = bytes.clone();
    let mid = (at + len / 2) as usize;
    for b in &mut bad[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let q = tmp("corrupt-data.mcap");
    std::fs::write(&q, &bad).unwrap();
    let (ok, err, _) = read_damaged(&q);
    assert!(ok.len() >= ch[0].2, "messages of the intact first chunk");
    assert_eq!(&ok[..], &full[..ok.len()]);
    match &err {
        Error::BagDamaged { offset, record, .. } => {
            assert_eq!(*offset, at, "{err}");
            assert!(record.contains("chunk"), "{record}");
        }
        other => panic!("want BagDamaged, got {other}"),
    }

    // A bogus record length in the second chunk's framing.
    let mut bad = bytes.clone();
    bad[at as usize + 1..at as usize + 9].copy_from_slice(&u64::MAX.to_le_bytes());
    let q = tmp("corrupt-len.mcap");
    std::fs::write(&q, &bad).unwrap();
    let (ok, err, _) = read_damaged(&q);
    assert_eq!(ok, full[..ch[0].2].to_vec());
    assert!(
        matches!(&err, Error::BagDamaged { offset, .. } if *offset == at),
        "{err}"
    );

    // A flipped byte inside an uncompressed chunk is caught by the chunk CRC.
    let p = tmp("corrupt-src-raw.mcap");
    bag::write_take_with(&p, &sample_take(120), &small_chunks(false)).expect("write");
    let full = all_messages(&p);
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    let (at, len, _) = ch[1];
    let mut bad = bytes.clone();
    // A float inside a skeleton position keeps the message decodable: only the CRC can tell.
    let pos = (at + len - 200) as usize;
    bad[pos] ^= 0x01;
    let q = tmp("corrupt-crc.mcap");
    std::fs::write(&q, &bad).unwrap();
    let mut saw_crc = false;
    let mut first_ok = 0;
    let mut after = Vec::new();
    for item in BagReader::open(&q).expect("open") {
        match item {
            Ok(_) if !saw_crc => first_ok += 1,
            Ok(m) => after.push(m),
            Err(Error::BagDamaged { offset, reason, .. }) if reason.contains("CRC") => {
                assert_eq!(offset, at);
                saw_crc = true;
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(saw_crc, "chunk CRC mismatch not reported");
    // None of the bad chunk's messages is released; reading goes on with the next chunk.
    assert_eq!(first_ok, ch[0].2);
    assert_eq!(after, full[ch[0].2 + ch[1].2..].to_vec());
}

#[test]
fn read_take_needs_owas_metadata() {
    let p = tmp("nometa.mcap");
    let mut w = BagWriter::create(&p).unwrap();
    w.write(bag::SKELETON_TOPIC, 1, &Skeleton::default())
        .unwrap();
    w.finish().unwrap();
    let err = bag::read_take(&p).unwrap_err().to_string();
    assert!(err.contains("owas"), "{err}");
    assert!(bag::read_take(&tmp("does-not-exist.mcap")).is_err());
}

#[test]
fn reads_from_any_seekable_source() {
    let p = tmp("cursor.mcap");
    let take = sample_take(4);
    bag::write_take(&p, &take).expect("write");
    let bytes = std::fs::read(&p).unwrap();
    let from_file = all_messages(&p);
    let r = BagReader::from_reader(std::io::Cursor::new(bytes), std::path::Path::new("mem"));
    assert_eq!(
        r.owas_metadata().and_then(|m| m.get("name")),
        Some(&take.name)
    );
    let from_mem: Vec<BagMessage> = r.collect::<Result<_, _>>().expect("clean");
    assert_eq!(from_mem, from_file);
    assert_eq!(from_mem.len(), 12);
}

#[test]
fn fuzz_found_inputs_are_reported_not_fatal() {
    // Inputs found by fuzz/bag_reader that crashed the reader: a chunk whose inner record claims
    // an absurd length (mcap's ChunkReader tried to allocate it) and a chunk nested in a chunk
    // (mcap's flattening reader overflowed); and a short attachment record (mcap's parser
    // sliced out of bounds; the reader now skips attachments). All must come back as damage.
    let dir = common::root().join("tests/fixtures/bags");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("fixture dir") {
        let p = entry.expect("entry").path();
        if !p
            .file_name()
            .is_some_and(|f| f.to_string_lossy().starts_with("fuzz_"))
        {
            continue;
        }
        n += 1;
        let items: Vec<_> = BagReader::open(&p).expect("open").collect();
        assert!(
            items
                .iter()
                .any(|i| matches!(i, Err(Error::BagDamaged { .. }))),
            "{} read without a damage report",
            p.display()
        );
    }
    assert!(n >= 3, "fuzz fixtures missing: {n}");
}

/// Messages whose whole record lies before `cut` in the uncompressed chunk at `at`.
fn complete_before(bytes: &[u8], at: u64, cut: usize) -> usize {
    let at = at as usize;
    let name_len = u32::from_le_bytes(bytes[at + 9 + 28..at + 9 + 32].try_into().unwrap());
    assert_eq!(name_len, 0, "an uncompressed chunk");
    let mut pos = at + 9 + 40;
    let clen = u64::from_le_bytes(bytes[at + 9 + 32..at + 9 + 40].try_into().unwrap()) as usize;
    let end = pos + clen;
    let mut n = 0;
    while pos + 9 <= end {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if pos + 9 + len > cut {
            break;
        }
        if bytes[pos] == 0x05 {
            n += 1;
        }
        pos += 9 + len;
    }
    n
}

/// Reads a bag to the end: the messages, the damage errors, and the reader's account.
fn salvage_all(p: &std::path::Path) -> (Vec<BagMessage>, Vec<Error>, bag::Salvage) {
    let mut r = BagReader::open(p).expect("open");
    let mut ok = Vec::new();
    let mut errs = Vec::new();
    for item in r.by_ref() {
        match item {
            Ok(m) => ok.push(m),
            Err(e) => errs.push(e),
        }
    }
    let s = r.salvage();
    (ok, errs, s)
}

fn write_cut(name: &str, bytes: &[u8], cut: usize) -> PathBuf {
    let q = tmp(name);
    std::fs::write(&q, &bytes[..cut]).unwrap();
    q
}

#[test]
fn truncation_salvages_every_message_written_before_the_cut() {
    for zstd in [false, true] {
        let p = tmp(&format!("salv-full-{zstd}.mcap"));
        bag::write_take_with(&p, &sample_take(120), &small_chunks(zstd)).expect("write");
        let full = all_messages(&p);
        let bytes = std::fs::read(&p).unwrap();
        let ch = chunks(&bytes);
        assert!(ch.len() >= 4);
        assert_eq!(full.len(), ch.iter().map(|c| c.2).sum::<usize>());

        // Inside a chunk, at several points.
        for (k, frac) in [(0usize, 3u64), (2, 2), (3, 5)] {
            let (at, len, _) = ch[k];
            let cut = (at + len - len / frac) as usize;
            let q = write_cut(&format!("salv-in-{zstd}-{k}.mcap"), &bytes, cut);
            let before: usize = ch[..k].iter().map(|c| c.2).sum();
            // zstd decodes whole blocks only, and a chunk this small is one block; an
            // uncompressed chunk yields every record that is complete before the cut.
            let inside = if zstd {
                0
            } else {
                complete_before(&bytes, at, cut)
            };
            let (ok, errs, s) = salvage_all(&q);
            assert_eq!(
                ok.len(),
                before + inside,
                "cut at {cut} in chunk {k} ({zstd})"
            );
            assert_eq!(&ok[..], &full[..ok.len()]);
            assert_eq!(errs.len(), 1, "one damage: {:?}", errs.first());
            assert_eq!(s.damage.len(), 1);
            assert_eq!(s.damage[0].offset, at);
            assert_eq!(s.damage[0].resumed_at, None);
            assert_eq!(s.messages_read, ok.len() as u64);
            assert_eq!(s.messages_lost(), None, "no summary: the loss is unknown");
            let h = s.health();
            if ok.is_empty() {
                assert_eq!(h.status, bag::BagStatus::Unreadable);
            } else {
                assert_eq!(h.status, bag::BagStatus::Salvaged);
            }
        }

        // Between chunks: at the start of the fourth chunk.
        let cut = ch[3].0 as usize;
        let q = write_cut(&format!("salv-between-{zstd}.mcap"), &bytes, cut);
        let (ok, errs, s) = salvage_all(&q);
        assert_eq!(ok.len(), ch[..3].iter().map(|c| c.2).sum::<usize>());
        assert_eq!(&ok[..], &full[..ok.len()]);
        assert_eq!(errs.len(), 1);
        assert_eq!(s.damage[0].offset, cut as u64);

        // Inside the summary: every message was written before it.
        let summary = top_records(&bytes)
            .into_iter()
            .find(|r| r.1 == 0x0f)
            .map(|r| r.0 + r.2)
            .expect("data end record");
        let q = write_cut(
            &format!("salv-summary-{zstd}.mcap"),
            &bytes,
            (summary + 30) as usize,
        );
        let (ok, errs, s) = salvage_all(&q);
        assert_eq!(ok, full);
        assert_eq!(errs.len(), 1);
        assert_eq!(s.messages_lost(), Some(0));
        assert_eq!(s.health().status, bag::BagStatus::Salvaged);

        // The footer gone (and the end magic with it).
        let footer = top_records(&bytes)
            .into_iter()
            .find(|r| r.1 == 0x02)
            .expect("footer")
            .0;
        let q = write_cut(
            &format!("salv-nofooter-{zstd}.mcap"),
            &bytes,
            footer as usize,
        );
        let (ok, _, s) = salvage_all(&q);
        assert_eq!(ok, full);
        assert!(s.is_damaged());
        assert_eq!(s.messages_lost(), Some(0));
    }
}

#[test]
fn empty_file_is_unreadable_not_fatal() {
    let q = tmp("empty.mcap");
    std::fs::write(&q, b"").unwrap();
    let (ok, errs, s) = salvage_all(&q);
    assert!(ok.is_empty());
    assert_eq!(errs.len(), 1);
    assert!(matches!(&errs[0], Error::BagDamaged { offset: 0, .. }));
    let h = s.health();
    assert_eq!(h.status, bag::BagStatus::Unreadable);
    assert!(h
        .reason
        .is_some_and(|r| r.contains("shorter than the MCAP magic")));
}

#[test]
fn bit_flips_in_one_chunk_cost_only_that_chunk() {
    let p = tmp("flip-src.mcap");
    bag::write_take_with(&p, &sample_take(120), &small_chunks(true)).expect("write");
    let full = all_messages(&p);
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    assert!(ch.len() >= 4);
    // The first chunk also holds the schema and channel records: after it is lost, the
    // summary's copies let the later chunks decode.
    for k in [0usize, 2] {
        let (at, len, n) = ch[k];
        let mut bad = bytes.clone();
        for i in (60..len - 4).step_by(97) {
            bad[(at + i) as usize] ^= 0x10;
        }
        let q = tmp(&format!("flip-{k}.mcap"));
        std::fs::write(&q, &bad).unwrap();
        let (ok, errs, s) = salvage_all(&q);
        let before: usize = ch[..k].iter().map(|c| c.2).sum();
        let mut want = full[..before].to_vec();
        want.extend_from_slice(&full[before + n..]);
        assert_eq!(ok.len(), full.len() - n, "chunk {k}: {:?}", errs.first());
        assert_eq!(ok, want);
        assert_eq!(errs.len(), 1, "{:?}", errs.first());
        assert_eq!(s.damage[0].offset, at);
        assert_eq!(s.damage[0].resumed_at, Some(at + len));
        assert_eq!(s.messages_undecodable, 0);
        // The statistics record survives, so the loss is known exactly.
        assert_eq!(s.messages_expected, Some(full.len() as u64));
        assert_eq!(s.messages_lost(), Some(n as u64));
    }

    // A bad chunk and a corrupt end magic: the reader goes on after the chunk, through the
    // summary, and ends at the magic.
    let (at, len, n) = ch[2];
    let mut bad = bytes.clone();
    bad[(at + len / 2) as usize] ^= 0x08;
    let last = bad.len() - 1;
    bad[last] ^= 0x01;
    let q = tmp("flip-magic.mcap");
    std::fs::write(&q, &bad).unwrap();
    let (ok, _, s) = salvage_all(&q);
    assert_eq!(ok.len(), full.len() - n);
    assert_eq!(s.damage.len(), 2);
    assert_eq!(s.damage[1].record, "end magic");
    assert_eq!(s.messages_lost(), Some(n as u64));

    // A corrupt record length that points past the end of the file: the chunk itself is
    // whole, is checked as such, and reading goes on with the next one.
    let (at, _, _) = ch[1];
    let mut bad = bytes.clone();
    bad[at as usize + 1..at as usize + 9].copy_from_slice(&(bytes.len() as u64).to_le_bytes());
    let q = tmp("flip-len-eof.mcap");
    std::fs::write(&q, &bad).unwrap();
    let (ok, _, s) = salvage_all(&q);
    assert_eq!(ok, full);
    assert_eq!(s.damage.len(), 1);
    assert_eq!(s.damage[0].resumed_at, Some(ch[2].0));
    assert_eq!(s.messages_lost(), Some(0));

    // A corrupt record length loses the framing: the reader finds the next chunk.
    let (at, _, n) = ch[1];
    let mut bad = bytes.clone();
    bad[at as usize + 1..at as usize + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let q = tmp("flip-len.mcap");
    std::fs::write(&q, &bad).unwrap();
    let (ok, errs, s) = salvage_all(&q);
    let mut want = full[..ch[0].2].to_vec();
    want.extend_from_slice(&full[ch[0].2 + n..]);
    assert_eq!(ok, want, "{:?}", errs.first());
    assert_eq!(s.damage.len(), 1);
    assert_eq!(s.damage[0].resumed_at, Some(ch[2].0));
    assert_eq!(s.messages_lost(), Some(n as u64));

    // Two damaged chunks, and the file cut short as well.
    let mut bad = bytes.clone();
    for k in [1usize, 3] {
        let (at, len, _) = ch[k];
        bad[(at + len / 2) as usize] ^= 0xff;
    }
    let cut = ch[ch.len() - 1].0 as usize + 20;
    let q = tmp("flip-two-cut.mcap");
    std::fs::write(&q, &bad[..cut]).unwrap();
    let (ok, errs, s) = salvage_all(&q);
    let keep: Vec<usize> = (0..ch.len() - 1).filter(|k| *k != 1 && *k != 3).collect();
    let mut want = Vec::new();
    let mut start = 0;
    for (k, c) in ch.iter().enumerate() {
        if keep.contains(&k) {
            want.extend_from_slice(&full[start..start + c.2]);
        }
        start += c.2;
    }
    assert_eq!(ok, want, "{:?}", errs.first());
    assert_eq!(s.damage.len(), 3);
    assert_eq!(s.messages_lost(), None);
}

#[test]
fn read_take_salvaged_keeps_what_is_readable() {
    let p = tmp("take-salv-src.mcap");
    let take = sample_take(120);
    bag::write_take_with(&p, &take, &small_chunks(false)).expect("write");
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    let q = write_cut("take-salv.mcap", &bytes, ch[2].0 as usize);
    assert!(
        bag::read_take(&q).is_err(),
        "the strict reader refuses damage"
    );
    let (got, s) = bag::read_take_salvaged(&q).expect("salvaged");
    assert_eq!(got.name, take.name);
    assert_eq!(got.split, take.split);
    let n = got.skeletons.len() + got.objects.len() + got.labels.len();
    assert_eq!(n, ch[..2].iter().map(|c| c.2).sum::<usize>());
    assert_eq!(got.skeletons[..], take.skeletons[..got.skeletons.len()]);
    assert_eq!(s.health().status, bag::BagStatus::Salvaged);
    // Nothing readable at all.
    let e = write_cut("take-salv-empty.mcap", &bytes, 3);
    assert!(bag::read_take_salvaged(&e).is_err());
}

#[test]
fn repair_writes_a_valid_bag_of_the_salvaged_messages() {
    let p = tmp("repair-src.mcap");
    let take = sample_take(120);
    bag::write_take_with(&p, &take, &small_chunks(true)).expect("write");
    let full = all_messages(&p);
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    // A bad second chunk and a file cut inside the fourth.
    let mut bad = bytes.clone();
    bad[(ch[1].0 + ch[1].1 / 2) as usize] ^= 0x40;
    let cut = (ch[3].0 + ch[3].1 / 2) as usize;
    let q = tmp("repair-in.mcap");
    std::fs::write(&q, &bad[..cut]).unwrap();
    let (salvaged, _, _) = salvage_all(&q);
    let mut want = full[..ch[0].2].to_vec();
    want.extend_from_slice(&full[ch[0].2 + ch[1].2..ch[0].2 + ch[1].2 + ch[2].2]);
    assert_eq!(salvaged, want);

    let out = tmp("repair-out.mcap");
    let r = bag::repair(&q, &out).expect("repair");
    assert_eq!(r.messages_written, want.len() as u64);
    assert_eq!(r.salvage.damage.len(), 2);
    assert!(
        bag::repair(&out, &out).is_err(),
        "refuses to overwrite its input"
    );

    // Our reader: intact, same messages, same take metadata.
    let (back, errs, s) = salvage_all(&out);
    assert!(errs.is_empty(), "{errs:?}");
    assert!(!s.is_damaged());
    assert_eq!(back, want);
    assert_eq!(s.messages_expected, Some(want.len() as u64));
    let t = bag::read_take(&out).expect("a take");
    assert_eq!(t.name, take.name);
    assert_eq!(t.meta, take.meta);

    // mcap's own readers: summary with chunk indexes and statistics, and every message.
    let rb = std::fs::read(&out).unwrap();
    let summary = mcap::Summary::read(&rb).expect("summary").expect("present");
    assert!(!summary.chunk_indexes.is_empty());
    let stats = summary.stats.clone().expect("statistics");
    assert_eq!(stats.message_count, want.len() as u64);
    assert_eq!(stats.channel_count, 3);
    let mut n = 0;
    for m in mcap::MessageStream::new(&rb).expect("stream") {
        let m = m.expect("message");
        assert_eq!(m.channel.topic, want[n].topic);
        assert_eq!(m.log_time, want[n].log_time_ns);
        n += 1;
    }
    assert_eq!(n, want.len());
    let indexed: usize = summary
        .chunk_indexes
        .iter()
        .map(|ci| {
            summary
                .read_message_indexes(&rb, ci)
                .expect("message indexes")
                .values()
                .map(Vec::len)
                .sum::<usize>()
        })
        .sum();
    assert_eq!(indexed, want.len());

    // bag info describes the damaged input.
    let info = bag::inspect(&q).expect("info");
    assert_eq!(info.messages, want.len() as u64);
    assert_eq!(
        info.topics.iter().map(|t| t.messages).sum::<u64>(),
        want.len() as u64
    );
    assert_eq!(info.topics.len(), 3);
    assert_eq!(
        info.time_range,
        Some((
            want.iter().map(|m| m.log_time_ns).min().unwrap(),
            want.iter().map(|m| m.log_time_ns).max().unwrap()
        ))
    );
    assert_eq!(info.salvage.damage.len(), 2);
    assert_eq!(info.layout.profile.as_deref(), Some("ros2"));
    assert!(info.layout.compression.contains("zstd"));
    let clean = bag::inspect(&out).expect("info");
    assert!(!clean.salvage.is_damaged());
    assert!(clean.layout.footer && clean.layout.data_end && clean.layout.chunk_indexes > 0);
}

#[test]
fn bag_info_and_repair_commands() {
    let owas = |args: &[&std::ffi::OsStr]| common::owas().args(args).output().unwrap();
    let p = tmp("cli-src.mcap");
    bag::write_take_with(&p, &sample_take(120), &small_chunks(true)).expect("write");
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    let cut = (ch[2].0 + ch[2].1 / 2) as usize;
    let q = write_cut("cli-cut.mcap", &bytes, cut);
    let kept: usize = ch[..2].iter().map(|c| c.2).sum();

    let o = owas(&[
        "bag".as_ref(),
        "info".as_ref(),
        p.as_os_str(),
        q.as_os_str(),
    ]);
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (clean, cut_info) = out.split_at(out.find("cli-cut.mcap").expect("second bag"));
    assert!(clean.contains("Status:            ok"), "{clean}");
    assert!(clean.contains("Topic: /owas/skeleton"), "{clean}");
    assert!(clean.contains("Count: 120"), "{clean}");
    assert!(clean.contains("footer yes"), "{clean}");
    assert!(
        cut_info.contains(&format!(
            "salvaged: {kept} messages read, an unknown number lost"
        )),
        "{cut_info}"
    );
    assert!(
        cut_info.contains(&format!("Damage:            byte offset {}", ch[2].0)),
        "{cut_info}"
    );
    assert!(
        cut_info.contains(&format!("Messages:          {kept}")),
        "{cut_info}"
    );

    let fixed = tmp("cli-fixed.mcap");
    let o = owas(&[
        "bag".as_ref(),
        "repair".as_ref(),
        q.as_os_str(),
        fixed.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (msgs, errs, s) = salvage_all(&fixed);
    assert!(errs.is_empty() && !s.is_damaged());
    assert_eq!(msgs.len(), kept);

    let empty = tmp("cli-empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let none = tmp("cli-none.mcap");
    let o = owas(&[
        "bag".as_ref(),
        "repair".as_ref(),
        empty.as_os_str(),
        none.as_os_str(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nothing to repair"));
    assert!(!none.exists());
}

/// Whether `sub` is `full` with some messages left out, in the same order.
fn is_subsequence(sub: &[BagMessage], full: &[BagMessage]) -> bool {
    let mut it = full.iter();
    sub.iter().all(|m| it.any(|f| f == m))
}

#[test]
fn random_damage_never_invents_or_reorders_messages() {
    use rand::{Rng, SeedableRng};
    let p = tmp("rand-src.mcap");
    bag::write_take_with(&p, &sample_take(60), &small_chunks(true)).expect("write");
    let full = all_messages(&p);
    let bytes = std::fs::read(&p).unwrap();
    let ch = chunks(&bytes);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
    let mut salvaged_some = 0;
    for case in 0..2000 {
        let mut bad = bytes.clone();
        // 0: bit flips, 1: truncation, 2: both, the flips before the chunk the cut is in (the
        // messages of a truncated chunk cannot be checked, and are taken as written).
        let mode = rng.random_range(0..3);
        let cut = rng.random_range(0..bytes.len());
        let cut_chunk = ch.iter().find(|c| (c.0..c.0 + c.1).contains(&(cut as u64)));
        let flip_limit = match mode {
            0 => bytes.len(),
            _ => cut_chunk.map_or(cut, |c| c.0 as usize),
        };
        if mode != 1 && flip_limit > 0 {
            for _ in 0..rng.random_range(1..4) {
                let i = rng.random_range(0..flip_limit);
                bad[i] ^= 1 << rng.random_range(0..8);
            }
        }
        if mode != 0 {
            bad.truncate(cut);
        }
        let mut r = BagReader::from_reader(std::io::Cursor::new(bad), std::path::Path::new("mem"));
        let mut ok: Vec<BagMessage> = Vec::new();
        let mut undecodable = 0u64;
        for item in r.by_ref() {
            match item {
                Ok(m) => ok.push(m),
                Err(Error::MessageUndecodable { .. }) => undecodable += 1,
                Err(_) => {}
            }
        }
        assert!(r.next().is_none(), "case {case}: yielded after its end");
        assert!(
            is_subsequence(&ok, &full),
            "case {case}: a message that was not written, or out of order"
        );
        if mode == 1 {
            let complete: usize = ch
                .iter()
                .filter(|c| c.0 + c.1 <= cut as u64)
                .map(|c| c.2)
                .sum();
            assert_eq!(&ok[..], &full[..ok.len()], "case {case}: not a prefix");
            assert!(ok.len() >= complete, "case {case}: complete chunks lost");
        }
        let s = r.salvage();
        assert_eq!(s.messages_undecodable, undecodable, "case {case}");
        assert_eq!(
            s.messages_read,
            ok.len() as u64 + undecodable,
            "case {case}"
        );
        if s.is_damaged() && !ok.is_empty() {
            salvaged_some += 1;
        }
    }
    assert!(salvaged_some > 500, "{salvaged_some} salvaged cases");
}
