//! CDR encoding of every message: round trips, byte-exact agreement with rclpy's
//! `serialize_message` (committed fixtures from scripts/make_cdr_fixtures.py), decoding of the
//! raw rclpy bytes (uninitialised padding included), error cases and the schema texts.

use std::path::PathBuf;

use owas::msg::{
    cdr, schema_text, ActionSegment, ActionSegmentation, FrameAction, FrameLabel, Header, Object,
    Objects, Point, RosMessage, Skeleton, Time,
};
use serde::de::DeserializeOwned;
use serde::Serialize;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cdr")
}

fn read(name: &str) -> Vec<u8> {
    let p = fixture_dir().join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("fixture {}: {e}", p.display()))
}

/// Checks one fixture: the JSON values encode to exactly the rclpy bytes (padding zeroed), and
/// both the zeroed and the raw rclpy bytes decode back to the values.
fn check_fixture<M>(name: &str)
where
    M: RosMessage + DeserializeOwned + Serialize + PartialEq + std::fmt::Debug,
{
    let json = String::from_utf8(read(&format!("{name}.json"))).expect("utf-8 json");
    let expected: M = serde_json::from_str(&json).unwrap_or_else(|e| panic!("{name}.json: {e}"));
    let want = read(&format!("{name}.bin"));
    let got = cdr::encode(&expected).expect("encode");
    assert_eq!(got, want, "{name}: encoded bytes differ from rclpy's");
    let back: M = cdr::decode(&want).expect("decode zeroed");
    assert_eq!(back, expected, "{name}: decode of rclpy bytes");
    let raw: M = cdr::decode(&read(&format!("{name}.raw.bin"))).expect("decode raw");
    assert_eq!(raw, expected, "{name}: decode of raw rclpy bytes");
}

#[test]
fn fixtures_match_rclpy_byte_for_byte() {
    let index: std::collections::BTreeMap<String, String> =
        serde_json::from_slice(&read("index.json")).expect("index.json");
    assert!(
        index.len() >= 14,
        "fixture index too small: {}",
        index.len()
    );
    for (name, ty) in &index {
        match ty.as_str() {
            "builtin_interfaces/msg/Time" => check_fixture::<Time>(name),
            "std_msgs/msg/Header" => check_fixture::<Header>(name),
            "geometry_msgs/msg/Point" => check_fixture::<Point>(name),
            "owas_msgs/msg/Skeleton" => check_fixture::<Skeleton>(name),
            "owas_msgs/msg/Object" => check_fixture::<Object>(name),
            "owas_msgs/msg/Objects" => check_fixture::<Objects>(name),
            "owas_msgs/msg/FrameAction" => check_fixture::<FrameAction>(name),
            "owas_msgs/msg/ActionSegmentation" => check_fixture::<ActionSegmentation>(name),
            "owas_msgs/msg/FrameLabel" => check_fixture::<FrameLabel>(name),
            "owas_msgs/msg/ActionSegment" => check_fixture::<ActionSegment>(name),
            other => panic!("fixture {name} has unexpected type {other}"),
        }
    }
}

#[test]
fn raw_fixtures_with_garbage_padding_exist() {
    // Guards the decode-raw path above: at least one raw fixture must have non-zero padding,
    // otherwise it does not test that padding is ignored.
    assert_ne!(read("skeleton_empty.raw.bin"), read("skeleton_empty.bin"));
}

fn roundtrip<M: RosMessage + PartialEq + std::fmt::Debug>(m: &M) {
    let bytes = cdr::encode(m).expect("encode");
    assert_eq!(&bytes[..4], &[0, 1, 0, 0]);
    let back: M = cdr::decode(&bytes).expect("decode");
    assert_eq!(&back, m);
}

fn header(sec: i32, frame: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec: 17 },
        frame_id: frame.into(),
    }
}

#[test]
fn round_trip_every_message() {
    let p = |x: f64| Point {
        x,
        y: -x * 3.0,
        z: x + 0.1,
    };
    roundtrip(&Time {
        sec: i32::MIN,
        nanosec: 999_999_999,
    });
    roundtrip(&header(-5, "wörld"));
    roundtrip(&Skeleton {
        header: header(1, "cam"),
        joint_names: vec!["a".into(), String::new(), "ccc".into()],
        positions: vec![p(0.3), p(-1e-9), p(1e12)],
        confidence: vec![0.1, f32::MIN_POSITIVE, 1.0],
    });
    roundtrip(&Skeleton::default());
    let obj = Object {
        label: "cup".into(),
        instance_id: -1,
        center: p(0.7),
        corners: (0..8).map(|k| p(k as f64)).collect(),
        confidence: 0.33,
    };
    roundtrip(&obj);
    roundtrip(&Objects {
        header: header(2, ""),
        objects: vec![obj.clone(), Object::default()],
    });
    let fa = FrameAction {
        stamp: Time { sec: 3, nanosec: 4 },
        label_id: 12,
        label_name: "novel 2".into(),
        novel: true,
        novelty_score: 0.91,
        known_confidence: 0.09,
        pseudo_class: 2,
    };
    roundtrip(&fa);
    roundtrip(&ActionSegmentation {
        header: header(3, "w"),
        frames: vec![fa.clone(), fa],
    });
    roundtrip(&FrameLabel {
        stamp: Time { sec: 9, nanosec: 1 },
        label_id: -1,
        label_name: "".into(),
    });
    roundtrip(&ActionSegment {
        header: header(4, "w"),
        start: Time { sec: 1, nanosec: 0 },
        end: Time { sec: 2, nanosec: 0 },
        label_id: 3,
        label_name: "stir".into(),
        novel: false,
        pseudo_class: -1,
        num_frames: 31,
        mean_novelty_score: 0.2,
    });
}

#[test]
fn decodes_big_endian_payloads() {
    // FrameLabel{stamp {1, 2}, label_id -1, label_name "x"} written by hand in big-endian CDR.
    let bytes = [
        0, 0, 0, 0, // encapsulation CDR_BE
        0, 0, 0, 1, 0, 0, 0, 2, // stamp
        0xff, 0xff, 0xff, 0xff, // label_id
        0, 0, 0, 2, b'x', 0, // label_name
    ];
    let m: FrameLabel = cdr::decode(&bytes).expect("decode BE");
    assert_eq!(
        m,
        FrameLabel {
            stamp: Time { sec: 1, nanosec: 2 },
            label_id: -1,
            label_name: "x".into()
        }
    );
}

#[test]
fn rejects_bad_payloads() {
    let good = cdr::encode(&FrameAction {
        novel: true,
        ..Default::default()
    })
    .expect("encode");
    // Too short for the encapsulation header.
    assert!(cdr::decode::<FrameLabel>(&good[..3]).is_err());
    // Unknown encapsulation (XCDR2).
    let mut bad = good.clone();
    bad[1] = 0x07;
    assert!(cdr::decode::<FrameAction>(&bad).is_err());
    // Truncated body.
    assert!(cdr::decode::<FrameAction>(&good[..good.len() - 2]).is_err());
    // A boolean that is neither 0 nor 1: `novel` sits right after label_name.
    let pos = good.iter().rposition(|&b| b == 1).expect("novel byte");
    let mut bad = good.clone();
    bad[pos] = 7;
    assert!(cdr::decode::<FrameAction>(&bad).is_err());
    // A payload of a longer type is not silently read as a shorter one.
    let seg = cdr::encode(&ActionSegment::default()).expect("encode");
    assert!(cdr::decode::<FrameLabel>(&seg).is_err());
    // Invalid UTF-8 in a string.
    let mut s = cdr::encode(&FrameLabel {
        label_name: "ab".into(),
        ..Default::default()
    })
    .unwrap();
    let n = s.len();
    s[n - 3] = 0xff;
    assert!(cdr::decode::<FrameLabel>(&s).is_err());
    // A huge sequence count must fail, not allocate.
    let mut huge = cdr::encode(&Skeleton::default()).unwrap();
    let n = huge.len();
    huge[n - 12..n - 8].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(cdr::decode::<Skeleton>(&huge).is_err());
}

#[test]
fn schema_texts_follow_rosbag2_convention() {
    let sep = "=".repeat(80);
    let s = Skeleton::schema_text();
    assert!(s.starts_with("# The tracked body"), "own definition first");
    let blocks: Vec<&str> = s.split(&format!("{sep}\n")).collect();
    assert_eq!(blocks.len(), 4, "Skeleton + Header, Time, Point:\n{s}");
    let names: Vec<&str> = blocks[1..]
        .iter()
        .map(|b| b.lines().next().unwrap_or_default())
        .collect();
    assert_eq!(
        names,
        [
            "MSG: std_msgs/msg/Header",
            "MSG: builtin_interfaces/msg/Time",
            "MSG: geometry_msgs/msg/Point"
        ]
    );
    // Same-package dependencies are resolved and listed once even when used twice.
    let a = ActionSegmentation::schema_text();
    assert_eq!(a.matches("MSG: owas_msgs/msg/FrameAction\n").count(), 1);
    assert_eq!(a.matches("MSG: builtin_interfaces/msg/Time\n").count(), 1);
    let seg = ActionSegment::schema_text();
    assert_eq!(seg.matches(&sep).count(), 2, "Header and Time only:\n{seg}");
    let o = Objects::schema_text();
    for dep in [
        "owas_msgs/msg/Object",
        "geometry_msgs/msg/Point",
        "std_msgs/msg/Header",
    ] {
        assert!(o.contains(&format!("MSG: {dep}\n")), "{dep} missing:\n{o}");
    }
    assert_eq!(FrameLabel::TYPE_NAME, "owas_msgs/msg/FrameLabel");
    assert!(schema_text("owas_msgs/msg/Nope").is_none());
}

#[test]
fn msg_files_match_struct_fields() {
    // Field names of each .msg, in order, must be the serde field names of the Rust struct,
    // because CDR is positional.
    fn msg_fields(ty: &str) -> Vec<String> {
        owas::msg::definition(ty)
            .expect("definition")
            .lines()
            .map(|l| l.split('#').next().unwrap_or("").trim())
            .filter(|l| !l.is_empty())
            .map(|l| l.split_whitespace().nth(1).expect("field name").to_string())
            .collect()
    }
    fn json_fields<M: Serialize + Default>() -> Vec<String> {
        // serde_json::Value sorts keys, so the top-level keys are read off the text in order.
        let text = serde_json::to_string(&M::default()).expect("json");
        let mut out = Vec::new();
        let mut depth = 0;
        let mut chars = text.char_indices().peekable();
        while let Some((i, c)) = chars.next() {
            match c {
                '{' | '[' => depth += 1,
                '}' | ']' => depth -= 1,
                '"' => {
                    let end = text[i + 1..].find('"').expect("closing quote") + i + 1;
                    let key = &text[i + 1..end];
                    let after = text[end + 1..].chars().next();
                    if depth == 1 && after == Some(':') {
                        out.push(key.to_string());
                    }
                    while let Some(&(j, _)) = chars.peek() {
                        if j > end {
                            break;
                        }
                        chars.next();
                    }
                }
                _ => {}
            }
        }
        out
    }
    assert_eq!(msg_fields(Skeleton::TYPE_NAME), json_fields::<Skeleton>());
    assert_eq!(msg_fields(Object::TYPE_NAME), json_fields::<Object>());
    assert_eq!(msg_fields(Objects::TYPE_NAME), json_fields::<Objects>());
    assert_eq!(
        msg_fields(FrameAction::TYPE_NAME),
        json_fields::<FrameAction>()
    );
    assert_eq!(
        msg_fields(ActionSegmentation::TYPE_NAME),
        json_fields::<ActionSegmentation>()
    );
    assert_eq!(
        msg_fields(FrameLabel::TYPE_NAME),
        json_fields::<FrameLabel>()
    );
    assert_eq!(
        msg_fields(ActionSegment::TYPE_NAME),
        json_fields::<ActionSegment>()
    );
}
