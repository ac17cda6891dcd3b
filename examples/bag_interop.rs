//! Cross-checks owas bags against an independent MCAP/ROS 2 implementation (Python `mcap` +
//! `mcap-ros2-support`, see scripts/check_bags.py and scripts/ci_interop.sh).
//!
//!   bag_interop write DIR              writes bags plus a JSON dump of what they contain
//!                                      (including a damaged bag repaired with `bag::repair`)
//!   bag_interop check BAG JSON [--take] reads BAG with owas and compares it with the JSON dump
//!
//! The JSON dump is `{"metadata": {name: {key: value}}, "messages": [{"topic", "log_time_ns",
//! "type", "msg"}]}` with `msg` using the `.msg` field names. `check` exits non-zero on any
//! difference.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use owas::bag::{self, BagReader, BagWriter, Decoded};
use owas::data::{Split, Take};
use owas::msg::{
    ActionSegment, ActionSegmentation, FrameAction, FrameLabel, Header, Object, Objects, Point,
    RosMessage, Skeleton, Time,
};
use serde_json::{json, Value};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let res = match args.first().map(String::as_str) {
        Some("write") if args.len() == 2 => write(Path::new(&args[1])),
        Some("check") if args.len() >= 3 => check(
            Path::new(&args[1]),
            Path::new(&args[2]),
            args.iter().any(|a| a == "--take"),
        ),
        _ => {
            eprintln!("usage: bag_interop write DIR | bag_interop check BAG JSON [--take]");
            return ExitCode::from(2);
        }
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bag_interop: FAILED: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn t(sec: i32, nanosec: u32) -> Time {
    Time { sec, nanosec }
}

/// A small take exercising every field kind: unicode, empty and filled arrays, extreme ints.
fn sample_take() -> Take {
    let mut take = Take {
        name: "interop_take".into(),
        layout: "bimacs".into(),
        split: Some(Split::Test),
        subject: Some("subject_ß".into()),
        ..Default::default()
    };
    take.meta.insert("seed".into(), "7".into());
    take.meta
        .insert("source".into(), "synthetic, ünïcode".into());
    for i in 0..6u32 {
        let stamp = t(100 + i as i32 / 3, (i % 3) * 333_333_333);
        take.skeletons.push(Skeleton {
            header: Header {
                stamp,
                frame_id: "world".into(),
            },
            joint_names: if i == 0 {
                vec!["wrist".into(), "thumb".into()]
            } else {
                vec![]
            },
            positions: vec![
                Point {
                    x: 0.1 * i as f64,
                    y: -1.0 / 3.0,
                    z: 1e-9,
                },
                Point {
                    x: f64::MAX,
                    y: -0.0,
                    z: 12345.678,
                },
            ],
            confidence: vec![0.9, 0.1 * i as f32],
        });
        take.objects.push(Objects {
            header: Header {
                stamp: t(stamp.sec, stamp.nanosec + 1000),
                frame_id: "table".into(),
            },
            objects: (0..i % 3)
                .map(|k| Object {
                    label: ["knife", "cup", "milk ☕"][k as usize].into(),
                    instance_id: if k == 1 { i32::MIN } else { k as i32 },
                    center: Point {
                        x: 0.3,
                        y: 0.7,
                        z: -2.5,
                    },
                    corners: if k == 0 {
                        (0..8)
                            .map(|c| Point {
                                x: ((c >> 2) & 1) as f64,
                                y: ((c >> 1) & 1) as f64,
                                z: (c & 1) as f64 * 0.1,
                            })
                            .collect()
                    } else {
                        vec![]
                    },
                    confidence: 0.3 + k as f32 * 0.01,
                })
                .collect(),
        });
        take.labels.push(FrameLabel {
            stamp,
            label_id: if i == 5 { -1 } else { i as i32 % 2 },
            label_name: if i == 5 {
                String::new()
            } else {
                ["cut", "stir"][i as usize % 2].into()
            },
        });
    }
    take
}

fn entry<M: RosMessage>(topic: &str, time: u64, msg: &M) -> Value {
    json!({"topic": topic, "log_time_ns": time, "type": M::TYPE_NAME, "msg": msg})
}

fn write(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    // 1. A take, through write_take.
    let take = sample_take();
    let p = dir.join("owas_take.mcap");
    bag::write_take(&p, &take)?;
    // The dump lists the messages in the order write_take writes them: by stamp, then topic.
    let mut msgs: Vec<(u64, u8, Value)> = Vec::new();
    let ns = |t: Time| t.to_nanos() as u64;
    for s in &take.skeletons {
        msgs.push((
            ns(s.header.stamp),
            0,
            entry(bag::SKELETON_TOPIC, ns(s.header.stamp), s),
        ));
    }
    for o in &take.objects {
        msgs.push((
            ns(o.header.stamp),
            1,
            entry(bag::OBJECTS_TOPIC, ns(o.header.stamp), o),
        ));
    }
    for l in &take.labels {
        msgs.push((ns(l.stamp), 2, entry(bag::LABELS_TOPIC, ns(l.stamp), l)));
    }
    msgs.sort_by_key(|m| (m.0, m.1));
    let entries: Vec<Value> = msgs.into_iter().map(|m| m.2).collect();
    let dump = json!({
        "metadata": {"owas": bag::take_metadata(&take)},
        "messages": entries.clone(),
    });
    write_json(&dir.join("owas_take.json"), &dump)?;
    repaired(dir, &take, &entries)?;

    // 2. Node outputs, through BagWriter.
    let p = dir.join("owas_outputs.mcap");
    let mut w = BagWriter::create(&p)?;
    let mut md = BTreeMap::new();
    md.insert("model".to_string(), "epgcn-test".to_string());
    w.write_metadata("owas", &md)?;
    let mut msgs = Vec::new();
    for i in 0..4u32 {
        let time = 5_000_000_000 + i as u64 * 100_000_000;
        let frames: Vec<FrameAction> = (0..i + 1)
            .map(|k| FrameAction {
                stamp: t(5, (i * 100 + k) * 1_000_000),
                label_id: if k == 2 { 9 } else { k as i32 },
                label_name: if k == 2 {
                    "novel-0".into()
                } else {
                    format!("class{k}")
                },
                novel: k == 2,
                novelty_score: 0.05 + 0.3 * k as f32,
                known_confidence: 0.95 - 0.3 * k as f32,
                pseudo_class: if k == 2 { 0 } else { -1 },
            })
            .collect();
        let acts = ActionSegmentation {
            header: Header {
                stamp: Time::from_nanos(time as i64),
                frame_id: "world".into(),
            },
            frames,
        };
        w.write(bag::ACTIONS_TOPIC, time, &acts)?;
        msgs.push(entry(bag::ACTIONS_TOPIC, time, &acts));
        let seg = ActionSegment {
            header: Header {
                stamp: Time::from_nanos(time as i64),
                frame_id: "world".into(),
            },
            start: t(4, 0),
            end: t(5, i * 7),
            label_id: i as i32 - 1,
            label_name: format!("seg{i}"),
            novel: i % 2 == 1,
            pseudo_class: if i % 2 == 1 { i as i32 } else { -1 },
            num_frames: u32::MAX - i,
            mean_novelty_score: 1.0 / (i as f32 + 3.0),
        };
        w.write(bag::SEGMENTS_TOPIC, time + 1, &seg)?;
        msgs.push(entry(bag::SEGMENTS_TOPIC, time + 1, &seg));
    }
    w.finish()?;
    write_json(
        &dir.join("owas_outputs.json"),
        &json!({"metadata": {"owas": md}, "messages": msgs}),
    )?;
    println!(
        "wrote owas_take.mcap, owas_outputs.mcap and owas_repaired.mcap to {}",
        dir.display()
    );
    Ok(())
}

/// Third bag: the take in small chunks, damaged (a corrupt chunk, and the file cut inside its
/// last chunk, so no summary is left), then `bag::repair`ed; the dump holds the messages of
/// the intact chunks, found with mcap's own chunk reader on the undamaged file. The corrupt
/// chunk is one that defines no channel: without a summary, a lost channel record takes its
/// topic's later messages with it.
fn repaired(dir: &Path, take: &Take, entries: &[Value]) -> Result<()> {
    let damaged = dir.join("owas_take_damaged.mcap");
    // One message per chunk.
    let opts = bag::BagWriteOptions {
        chunk_size: 1,
        zstd: true,
    };
    bag::write_take_with(&damaged, take, &opts)?;
    let mut bytes = std::fs::read(&damaged)?;
    // (offset, length, messages, defines a channel)
    let mut chunks: Vec<(usize, usize, usize, bool)> = Vec::new();
    let mut at = mcap::MAGIC.len();
    while at + 9 <= bytes.len() - mcap::MAGIC.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into()?) as usize;
        if op == mcap::records::op::CHUNK {
            let rec = mcap::parse_record(op, &bytes[at + 9..at + 9 + len])?;
            let mcap::records::Record::Chunk { header, data } = rec else {
                bail!("not a chunk at {at}");
            };
            let mut n = 0;
            let mut channel = false;
            for r in mcap::read::ChunkReader::new(header, &data)? {
                match r? {
                    mcap::records::Record::Message { .. } => n += 1,
                    mcap::records::Record::Channel(_) => channel = true,
                    _ => {}
                }
            }
            chunks.push((at, 9 + len, n, channel));
        }
        at += 9 + len;
    }
    anyhow::ensure!(chunks.len() >= 4, "{} chunks", chunks.len());
    anyhow::ensure!(chunks.iter().map(|c| c.2).sum::<usize>() == entries.len());
    let last = chunks.len() - 1;
    let bad = (1..last)
        .find(|&k| !chunks[k].3)
        .context("no chunk without a channel record")?;
    let (bad_at, bad_len, _, _) = chunks[bad];
    bytes[bad_at + bad_len / 2] ^= 0xff;
    let (last_at, last_len, _, _) = chunks[last];
    bytes.truncate(last_at + last_len / 2);
    std::fs::write(&damaged, &bytes)?;
    let mut keep = Vec::new();
    let mut first = 0;
    for (k, c) in chunks.iter().enumerate() {
        if k != bad && k != last {
            keep.extend_from_slice(&entries[first..first + c.2]);
        }
        first += c.2;
    }
    let out = dir.join("owas_repaired.mcap");
    let r = bag::repair(&damaged, &out)?;
    anyhow::ensure!(
        r.messages_written == keep.len() as u64,
        "repair wrote {} messages, {} were intact",
        r.messages_written,
        keep.len()
    );
    write_json(
        &dir.join("owas_repaired.json"),
        &json!({"metadata": {"owas": bag::take_metadata(take)}, "messages": keep}),
    )
}

fn write_json(p: &PathBuf, v: &Value) -> Result<()> {
    std::fs::write(p, serde_json::to_string_pretty(v)?)
        .with_context(|| format!("write {}", p.display()))
}

/// Expected (from JSON) and actual (decoded) message as JSON values with the same Rust types,
/// so f32 fields are rounded alike on both sides.
fn typed_pair(ty: &str, expected: &Value, actual: &Decoded) -> Result<(Value, Value)> {
    fn go<M: RosMessage>(e: &Value, a: &M) -> Result<(Value, Value)> {
        let e: M = serde_json::from_value(e.clone()).context("expected message does not parse")?;
        Ok((serde_json::to_value(&e)?, serde_json::to_value(a)?))
    }
    match (ty, actual) {
        (Skeleton::TYPE_NAME, Decoded::Skeleton(m)) => go(expected, m),
        (Objects::TYPE_NAME, Decoded::Objects(m)) => go(expected, m),
        (FrameLabel::TYPE_NAME, Decoded::Label(m)) => go(expected, m),
        (ActionSegmentation::TYPE_NAME, Decoded::Actions(m)) => go(expected, m),
        (ActionSegment::TYPE_NAME, Decoded::Segment(m)) => go(expected, m),
        _ => bail!("expected a {ty}, owas decoded {actual:?}"),
    }
}

/// Compares two JSON values; floats may differ by the last bit or two (JSON text parsing).
fn diff(path: &str, e: &Value, a: &Value, out: &mut Vec<String>) {
    match (e, a) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                match (x.get(k), y.get(k)) {
                    (Some(ev), Some(av)) => diff(&format!("{path}.{k}"), ev, av, out),
                    _ => out.push(format!("{path}.{k}: present on one side only")),
                }
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            if x.len() != y.len() {
                out.push(format!("{path}: length {} != {}", x.len(), y.len()));
            }
            for (i, (ev, av)) in x.iter().zip(y).enumerate() {
                diff(&format!("{path}[{i}]"), ev, av, out);
            }
        }
        (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
            let (p, q) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            if !(p == q || (p - q).abs() <= 4.0 * f64::EPSILON * p.abs().max(q.abs())) {
                out.push(format!("{path}: expected {p:e}, got {q:e}"));
            }
        }
        _ if e == a => {}
        _ => out.push(format!("{path}: expected {e}, got {a}")),
    }
}

fn check(bag_path: &Path, json_path: &Path, as_take: bool) -> Result<()> {
    let text = std::fs::read_to_string(json_path)
        .with_context(|| format!("read {}", json_path.display()))?;
    let dump: Value = serde_json::from_str(&text)?;
    let expected = dump["messages"].as_array().context("no messages array")?;
    let reader = BagReader::open(bag_path)?;
    let md_expected = dump["metadata"]["owas"].clone();
    let md_actual = serde_json::to_value(reader.owas_metadata())?;
    let mut problems = Vec::new();
    diff("metadata.owas", &md_expected, &md_actual, &mut problems);
    let mut n = 0usize;
    for (i, item) in reader.enumerate() {
        let m = item?;
        n += 1;
        let Some(e) = expected.get(i) else {
            problems.push(format!("message #{i} on {} is not in the dump", m.topic));
            continue;
        };
        let where_ = format!("message #{i}");
        if e["topic"] != m.topic.as_str() {
            problems.push(format!("{where_}: topic {} != {}", e["topic"], m.topic));
        }
        if e["log_time_ns"].as_u64() != Some(m.log_time_ns) {
            problems.push(format!(
                "{where_}: log time {} != {}",
                e["log_time_ns"], m.log_time_ns
            ));
        }
        let ty = e["type"].as_str().unwrap_or_default();
        match typed_pair(ty, &e["msg"], &m.msg) {
            Ok((ev, av)) => diff(&where_, &ev, &av, &mut problems),
            Err(err) => problems.push(format!("{where_}: {err:#}")),
        }
    }
    if n != expected.len() {
        problems.push(format!(
            "owas read {n} messages, the dump has {}",
            expected.len()
        ));
    }
    if as_take {
        let take = bag::read_take(bag_path)?;
        let md = dump["metadata"]["owas"]
            .as_object()
            .context("no owas metadata in dump")?;
        let want = |k: &str| md.get(k).and_then(Value::as_str).map(str::to_string);
        if Some(take.name.clone()) != want("name") || Some(take.layout.clone()) != want("layout") {
            problems.push(format!("take name/layout {}/{}", take.name, take.layout));
        }
        if take.split.map(|s| s.as_str().to_string()) != want("split")
            || take.subject != want("subject")
        {
            problems.push(format!(
                "take split/subject {:?}/{:?}",
                take.split, take.subject
            ));
        }
        let topics = |t: &str| expected.iter().filter(|e| e["topic"] == t).count();
        if take.skeletons.len() != topics(bag::SKELETON_TOPIC)
            || take.objects.len() != topics(bag::OBJECTS_TOPIC)
            || take.labels.len() != topics(bag::LABELS_TOPIC)
        {
            problems.push("take message counts differ from the dump".to_string());
        }
    }
    if !problems.is_empty() {
        for p in &problems {
            eprintln!("  {p}");
        }
        bail!(
            "{}: {} differences from {}",
            bag_path.display(),
            problems.len(),
            json_path.display()
        );
    }
    println!(
        "ok: owas read {} ({n} messages) as dumped in {}",
        bag_path.display(),
        json_path.display()
    );
    Ok(())
}
