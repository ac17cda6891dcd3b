//! `owas replay`: determinism, the per-frame export against the report, output bag contents,
//! clear errors (wrong layout, missing model, truncated bag) and bad input that is counted.

mod common;

use std::path::{Path, PathBuf};

use candle_core::Device;
use common::{cut, owas, tempdir, TestDir};
use owas::bag::{self, BagReader, Decoded};
use owas::checkpoint::{self, ModelMeta};
use owas::config::RuntimeConfig;
use owas::data::synth;
use owas::data::{Split, Take};
use owas::layout::Layout;
use owas::metrics::{self, ClassSets, FrameRecord, SequenceRecords};
use owas::model::{Config, Model};
use owas::msg::Point;
use owas::openworld::{NoveltyDetector, ScoreKind};
use owas::replay::{replay_bags, ReplayOptions};
use owas::report;
use owas::runtime::Runtime;
use owas::stream::{
    assemble_take, decided_frames, run_stream, take_session_inputs, DecidedFrame, SessionConfig,
};

/// Every frame of `take` decided by a fresh session of `rt`, as the node decides it.
fn decide_take(rt: &Runtime, take: &Take) -> Vec<DecidedFrame> {
    let mut s = rt.session(SessionConfig::default()).unwrap();
    let (events, _) = run_stream(&mut s, take_session_inputs(take)).unwrap();
    decided_frames(&events).cloned().collect()
}

/// A tiny random-weight model for `layout` with a given threshold on max-softmax novelty.
fn tiny_model(dir: &Path, layout: &str, threshold: Option<f32>) -> PathBuf {
    common::tiny_model(
        &dir.join(format!("{layout}.safetensors")),
        layout,
        threshold,
    )
}

/// Two short synthetic Bimacs takes: the test subject's pouring (with the novel `drink`) and a
/// training subject's, cut to `frames` frames each.
fn takes(frames: usize) -> Vec<Take> {
    let cfg = common::pouring(1);
    synth::plan(&cfg)
        .unwrap()
        .iter()
        .map(|s| {
            let mut t = synth::generate_take(&cfg, s).unwrap();
            cut(&mut t, frames);
            t
        })
        .collect()
}

fn small_config(dir: &Path, threshold: Option<f32>) -> PathBuf {
    let mut text = String::from(
        "layout: bimacs\nframe_id: test_cam\npipeline:\n  window: 32\n  hop: 8\ncluster:\n  warmup: 8\n  refit_every: 32\n",
    );
    if let Some(t) = threshold {
        text.push_str(&format!("novelty:\n  threshold: {t}\n"));
    }
    let p = dir.join("runtime.yaml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Writes the takes as bags; a median novelty threshold from a first pass so that both
/// decisions occur with random weights.
struct Fixture {
    dir: TestDir,
    bags: Vec<PathBuf>,
    takes: Vec<Take>,
    model: PathBuf,
    config: PathBuf,
}

fn fixture(tag: &str) -> Fixture {
    let dir = tempdir(tag);
    let takes = takes(160);
    let bag_dir = dir.join("bags");
    std::fs::create_dir_all(&bag_dir).unwrap();
    let bags: Vec<PathBuf> = takes
        .iter()
        .map(|t| {
            let p = bag_dir.join(format!("{}.mcap", t.name));
            bag::write_take(&p, t).unwrap();
            p
        })
        .collect();
    let model = tiny_model(&dir, "bimacs", Some(0.5));
    // First pass: the scores of this model, for a threshold that splits them.
    let cfg = RuntimeConfig::from_file(&small_config(&dir, None)).unwrap();
    let rt = Runtime::load(&cfg, Some(&model)).unwrap();
    let res = replay_bags(&rt, &bags, &ReplayOptions::default()).unwrap();
    let mut scores: Vec<f32> = res
        .iter()
        .flat_map(|r| r.frames.iter().map(|f| f.score))
        .collect();
    scores.sort_by(f32::total_cmp);
    let median = scores[scores.len() / 2];
    let config = small_config(&dir, Some(median));
    Fixture {
        dir,
        bags,
        takes,
        model,
        config,
    }
}

/// `owas replay` of the fixture's bags with its model and config into `out`.
fn replay_cmd(f: &Fixture, out: &Path) -> std::process::Command {
    let mut c = owas();
    c.arg("replay")
        .args(&f.bags)
        .arg("--model")
        .arg(&f.model)
        .arg("--config")
        .arg(&f.config)
        .arg("--out")
        .arg(out);
    c
}

fn run_replay(f: &Fixture, out: &Path, csv: &Path) -> String {
    let o = replay_cmd(f, out)
        .arg("--export-frames")
        .arg(csv)
        .arg("--tsne-points")
        .arg("200")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "replay failed: {stderr}");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn the_streaming_report_under_a_feature_budget_is_the_report_of_the_sampled_replay() {
    let f = fixture("stream_report");
    let cfg = RuntimeConfig::from_file(&f.config).unwrap();
    let rt = Runtime::load(&cfg, Some(&f.model)).unwrap();
    let all = replay_bags(
        &rt,
        &f.bags,
        &ReplayOptions {
            keep_features: true,
            ..Default::default()
        },
    )
    .unwrap();
    // A budget one frame short of both takes: the take of smaller key keeps its features. In
    // one of the two orders that take comes second, and the first is evicted from the
    // builder.
    let budget = all
        .iter()
        .map(|r| r.frames.iter().filter(|x| x.truth >= 0).count())
        .sum::<usize>()
        - 1;
    let mut evicting_order = Vec::new();
    for reverse in [false, true] {
        let mut bags = f.bags.clone();
        if reverse {
            bags.reverse();
        }
        // (The online clusterer carries over between takes: each order is its own replay.)
        let results = replay_bags(
            &rt,
            &bags,
            &ReplayOptions {
                keep_features: true,
                ..Default::default()
            },
        )
        .unwrap();
        let sampled = replay_bags(
            &rt,
            &bags,
            &ReplayOptions {
                keep_features: true,
                feature_frames: Some(budget),
                ..Default::default()
            },
        )
        .unwrap();
        let kept: Vec<bool> = sampled.iter().map(|r| !r.features.is_empty()).collect();
        assert_eq!(kept.iter().filter(|k| **k).count(), 1, "{kept:?}");
        if kept[1] {
            evicting_order = bags.clone();
        }
        let want = report::build(&rt, &sampled).unwrap();
        // The builder digests each take as it comes, with the budget applied as it goes.
        let mut b = report::ReportBuilder::new(&rt, Some(budget), false);
        for r in &results {
            b.add(r.clone()).unwrap();
        }
        let (got, _) = b.finish(0).unwrap();
        assert_eq!(got, want, "reverse: {reverse}");
        let m = got.metrics.as_ref().unwrap();
        assert_eq!((m.sequences, m.feature_sequences), (2, 1));
    }
    assert!(
        !evicting_order.is_empty(),
        "one order evicts the first take"
    );
    let mut b = report::ReportBuilder::new(&rt, Some(budget), true);
    for r in &all {
        b.add(r.clone()).unwrap();
    }
    let (_, figures) = b.finish(100).unwrap();
    // Timelines as runs: one per take, as long as the take, truth runs as in its frames.
    let lanes: Vec<&Vec<owas::figure::Lane>> = figures
        .iter()
        .filter_map(|x| match &x.plot {
            owas::figure::Plot::Timeline { lanes, .. } => Some(lanes),
            _ => None,
        })
        .collect();
    assert_eq!(lanes.len(), all.len());
    for (l, r) in lanes.iter().zip(&all) {
        assert_eq!((l[0].len(), l[1].len()), (r.frames.len(), r.frames.len()));
        let truth_changes = r
            .frames
            .windows(2)
            .filter(|w| w[0].truth != w[1].truth)
            .count();
        assert_eq!(l[0].runs.len(), truth_changes + 1);
    }
}

#[test]
fn replay_exports_the_features_of_labelled_frames() {
    let f = fixture("features");
    let st = f.dir.join("features.safetensors");
    let o = replay_cmd(&f, &f.dir.join("out"))
        .arg("--no-plots")
        .arg("--export-features")
        .arg(&st)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "replay failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let t = candle_core::safetensors::load(&st, &Device::Cpu).unwrap();
    let col = |n: &str| t[n].to_vec1::<i64>().unwrap();

    // The same replay in-process: the file holds its labelled frames, row for row.
    let cfg = RuntimeConfig::from_file(&f.config).unwrap();
    let rt = Runtime::load(&cfg, Some(&f.model)).unwrap();
    let opts = ReplayOptions {
        keep_features: true,
        ..Default::default()
    };
    let res = replay_bags(&rt, &f.bags, &opts).unwrap();
    let labelled: Vec<(usize, &owas::replay::FrameRow)> = res
        .iter()
        .enumerate()
        .flat_map(|(i, r)| {
            r.frames
                .iter()
                .filter(|x| x.truth >= 0)
                .map(move |x| (i, x))
        })
        .collect();
    let n = labelled.len();
    assert!(n > 0);
    let dims = t["feat"].dims().to_vec();
    assert_eq!(dims[0], n);
    let want: Vec<f32> = res
        .iter()
        .flat_map(|r| r.features.iter().copied())
        .collect();
    let got: Vec<f32> = t["feat"].flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(got, want);
    let seq: Vec<i64> = labelled.iter().map(|(i, _)| *i as i64).collect();
    assert_eq!(col("sequence"), seq);
    let frame: Vec<i64> = labelled.iter().map(|(_, x)| x.frame as i64).collect();
    assert_eq!(col("frame"), frame);
    assert_eq!(
        col("truth"),
        labelled.iter().map(|(_, x)| x.truth).collect::<Vec<_>>()
    );
    let novel: Vec<i64> = labelled.iter().map(|(_, x)| i64::from(x.novel)).collect();
    assert_eq!(col("novel"), novel);
    let pseudo: Vec<i64> = labelled
        .iter()
        .map(|(_, x)| i64::from(x.pseudo_class))
        .collect();
    assert_eq!(col("pseudo_class"), pseudo);
    let score: Vec<f32> = labelled.iter().map(|(_, x)| x.score).collect();
    assert_eq!(t["novelty"].to_vec1::<f32>().unwrap(), score);

    // The metadata names the sequences and the classes.
    // (The safetensors header: an 8-byte little-endian length, then JSON.)
    let bytes = std::fs::read(&st).unwrap();
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
    let md = &header["__metadata__"];
    let list = |k: &str| -> Vec<String> { serde_json::from_str(md[k].as_str().unwrap()).unwrap() };
    let names = list("sequences");
    assert_eq!(
        names,
        res.iter().map(|r| r.name.clone()).collect::<Vec<_>>()
    );
    assert_eq!(list("known"), rt.class_names);
}

#[test]
fn replay_end_to_end() {
    let f = fixture("e2e");
    let (a, b) = (f.dir.join("out_a"), f.dir.join("out_b"));
    let stdout = run_replay(&f, &a, &f.dir.join("a.csv"));
    run_replay(&f, &b, &f.dir.join("b.csv"));

    // Determinism: every output file byte-identical.
    let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    for bag in &f.bags {
        let name = bag.file_name().unwrap();
        assert_eq!(
            read(a.join(name)),
            read(b.join(name)),
            "output bag {name:?} differs"
        );
    }
    assert_eq!(read(a.join("report.json")), read(b.join("report.json")));
    assert_eq!(read(f.dir.join("a.csv")), read(f.dir.join("b.csv")));

    // The summary names frames, segments and the headline metrics.
    assert!(
        stdout.contains("frames") && stdout.contains("segments"),
        "{stdout}"
    );
    assert!(stdout.contains(metrics::TABLE_HEADER), "{stdout}");

    let rep = report::read_json(&a.join("report.json")).unwrap();
    let m = rep
        .metrics
        .clone()
        .expect("ground truth present: metrics expected");
    for p in ["confusion.png", "novelty.png", "tsne.png"] {
        let bytes = read(a.join("plots").join(p));
        assert_eq!(&bytes[1..4], b"PNG", "{p} is not a PNG");
    }
    assert_eq!(
        std::fs::read_dir(a.join("plots/timeline")).unwrap().count(),
        f.bags.len()
    );
    let md = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(md.contains(&m.table_row()), "{md}");

    // The per-frame export reproduces the report's metrics through crate::metrics.
    let layout = Layout::bimacs();
    let mut rdr = csv::Reader::from_path(f.dir.join("a.csv")).unwrap();
    let headers: Vec<String> = rdr.headers().unwrap().iter().map(str::to_string).collect();
    assert_eq!(headers, report::FRAMES_CSV_COLUMNS);
    let col = |n: &str| headers.iter().position(|h| h == n).unwrap();
    let mut seqs: Vec<SequenceRecords> = Vec::new();
    let mut rows = 0usize;
    for rec in rdr.records() {
        let rec = rec.unwrap();
        rows += 1;
        let name = rec[col("sequence")].to_string();
        if seqs.last().is_none_or(|s| s.name != name) {
            seqs.push(SequenceRecords {
                name,
                frames: Vec::new(),
            });
        }
        let novel = &rec[col("novel")] == "1";
        let pseudo: i64 = rec[col("pseudo_class")].parse().unwrap();
        let prediction: i64 = rec[col("prediction")].parse().unwrap();
        let closed: usize = rec[col("closed_set")].parse().unwrap();
        // The published label id is a known class for known frames (the closed-set class
        // unless smoothing held an earlier one), C_known + pseudo for novel ones, and −1 for
        // a novel frame of no pseudo-class (cluster.m: auto).
        let k = layout.known_classes().len() as i64;
        if novel && pseudo < 0 {
            assert_eq!((prediction, pseudo), (-1, -1));
        } else if novel {
            assert_eq!(prediction, k + pseudo);
        } else {
            assert!((0..k).contains(&prediction), "label id {prediction}");
        }
        seqs.last_mut().unwrap().frames.push(FrameRecord {
            truth: rec[col("truth")].parse().unwrap(),
            pred: closed,
            label: (!novel).then_some(prediction as usize),
            novelty: rec[col("score")].parse().unwrap(),
            novel,
            feat: Vec::new(),
            pseudo: (pseudo >= 0).then_some(pseudo as usize),
        });
    }
    assert_eq!(rows, rep.totals.frames);
    let classes = ClassSets::from_layout(&layout);
    let again = metrics::evaluate(&seqs, &classes, &rep.eval).unwrap();
    // report.json went through JSON text, whose float parsing may differ in the last ulp.
    let close = |a: Option<f64>, b: Option<f64>, what: &str| match (a, b) {
        (Some(a), Some(b)) => assert!((a - b).abs() < 1e-9, "{what}: {a} vs {b}"),
        (a, b) => assert_eq!(a, b, "{what}"),
    };
    close(again.acc_close, m.acc_close, "acc_close");
    close(again.acc_open, m.acc_open, "acc_open");
    close(Some(again.f1_10), Some(m.f1_10), "f1_10");
    close(Some(again.f1_25), Some(m.f1_25), "f1_25");
    close(Some(again.f1_50), Some(m.f1_50), "f1_50");
    close(Some(again.edit), Some(m.edit), "edit");
    close(again.auroc, m.auroc, "auroc");
    close(again.id_recall, m.id_recall, "id_recall");
    close(again.novel_recall, m.novel_recall, "novel_recall");
    close(again.acc_ood_online, m.acc_ood_online, "acc_ood_online");
    assert_eq!(again.flagged_frames, m.flagged_frames);
    assert!(
        m.novel_frames > 0 && m.known_frames > 0,
        "fixture must hold both: {m:?}"
    );
    assert!(
        m.flagged_frames > 0 && m.flagged_frames < m.frames,
        "threshold must split: {m:?}"
    );

    // The output bag holds the inputs and one decision per input frame.
    let out_bag = a.join(f.bags[0].file_name().unwrap());
    let take = &f.takes[0];
    let (mut skel, mut objs, mut labels, mut decided, mut segments) = (0, 0, 0, Vec::new(), 0);
    let mut reader = BagReader::open(&out_bag).unwrap();
    assert_eq!(
        reader.owas_metadata().unwrap().get("name"),
        Some(&take.name)
    );
    for m in reader.by_ref() {
        match m.unwrap().msg {
            Decoded::Skeleton(_) => skel += 1,
            Decoded::Objects(_) => objs += 1,
            Decoded::Label(_) => labels += 1,
            Decoded::Actions(a) => {
                assert_eq!(a.header.frame_id, "test_cam");
                decided.extend(a.frames)
            }
            Decoded::Segment(_) => segments += 1,
            Decoded::Other { schema } => panic!("unexpected {schema}"),
        }
    }
    assert_eq!(
        (skel, objs, labels),
        (take.skeletons.len(), take.objects.len(), take.labels.len())
    );
    assert_eq!(decided.len(), rep.sequences[0].frames);
    assert_eq!(segments, rep.sequences[0].segments);
    // Frames come out in stamp order, each once.
    assert!(decided.windows(2).all(|w| w[0].stamp < w[1].stamp));

    // The same messages through the pipeline directly give the same decisions (what the node
    // parity test builds on); the first bag is the first stream of a fresh pipeline.
    let cfg = RuntimeConfig::from_file(&f.config).unwrap();
    let rt = Runtime::load(&cfg, Some(&f.model)).unwrap();
    let direct: Vec<_> = decide_take(&rt, take)
        .into_iter()
        .map(|d| d.action)
        .collect();
    assert_eq!(direct, decided);
}

#[test]
fn labels_match_assemble_take() {
    let dir = tempdir("labels");
    let takes = takes(120);
    let model = tiny_model(&dir, "bimacs", Some(0.5));
    let mut cfg = RuntimeConfig::default();
    cfg.pipeline.window = 24;
    cfg.pipeline.hop = 24;
    let rt = Runtime::load(&cfg, Some(&model)).unwrap();
    let layout = Layout::bimacs();
    for t in &takes {
        let p = dir.join(format!("{}.mcap", t.name));
        bag::write_take(&p, t).unwrap();
        let r = replay_bags(&rt, &[p], &ReplayOptions::default())
            .unwrap()
            .remove(0);
        let asm = assemble_take(&layout, t, &cfg.pipeline.sync).unwrap();
        let truth: Vec<i64> = r.frames.iter().map(|f| f.truth).collect();
        assert_eq!(truth, asm.labels, "take {}", t.name);
        let stamps: Vec<i64> = r.frames.iter().map(|f| f.stamp_ns).collect();
        let want: Vec<i64> = asm.stamps.iter().map(|s| s.to_nanos()).collect();
        assert_eq!(stamps, want);
        assert_eq!(r.rejects, asm.rejects);
        assert_eq!(r.split, t.split);
    }
}

#[test]
fn fast_and_candle_engines_decide_alike() {
    let dir = tempdir("engines");
    let take = takes(96).remove(0);
    let model = tiny_model(&dir, "bimacs", Some(0.5));
    let mut cfg = RuntimeConfig::default();
    cfg.pipeline.window = 32;
    cfg.pipeline.hop = 8;
    let mut decide = |engine| {
        cfg.engine = engine;
        let rt = Runtime::load(&cfg, Some(&model)).unwrap();
        decide_take(&rt, &take)
    };
    let fast = decide(owas::config::Engine::Fast);
    let candle = decide(owas::config::Engine::Candle);
    assert_eq!(fast.len(), candle.len());
    for (a, b) in fast.iter().zip(&candle) {
        let gap = a
            .logits
            .iter()
            .zip(&b.logits)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(gap < 1e-3, "frame {}: logits differ by {gap}", a.index);
        assert_eq!(a.action.label_id, b.action.label_id, "frame {}", a.index);
    }
}

fn replay_err(args: &[&std::ffi::OsStr]) -> String {
    let o = owas().arg("replay").args(args).output().unwrap();
    assert!(!o.status.success(), "replay should fail");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn clear_errors() {
    let dir = tempdir("errors");
    let t = &takes(40)[0];
    let bag = dir.join("take.mcap");
    bag::write_take(&bag, t).unwrap();
    let h2o = tiny_model(&dir, "h2o", Some(0.5));
    let bimacs = tiny_model(&dir, "bimacs", Some(0.5));
    let cfg = small_config(&dir, None);
    let out = dir.join("out");

    // A model for another layout than the config's.
    let e = replay_err(&[
        bag.as_os_str(),
        "--model".as_ref(),
        h2o.as_os_str(),
        "--config".as_ref(),
        cfg.as_os_str(),
    ]);
    assert!(
        e.contains("h2o") && e.contains("bimacs") && e.contains("layout"),
        "{e}"
    );
    // No config: the model's layout, but the bag's is another.
    let e = replay_err(&[
        bag.as_os_str(),
        "--model".as_ref(),
        h2o.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(e.contains("bag") && e.contains("layout `bimacs`"), "{e}");
    // A missing model.
    let missing = dir.join("nope.safetensors");
    let e = replay_err(&[bag.as_os_str(), "--model".as_ref(), missing.as_os_str()]);
    assert!(e.contains("nope.safetensors"), "{e}");
    // A model without a calibrated threshold.
    let uncal = dir.join("uncal");
    std::fs::create_dir_all(&uncal).unwrap();
    let uncal = tiny_model(&uncal, "bimacs", None);
    let e = replay_err(&[bag.as_os_str(), "--model".as_ref(), uncal.as_os_str()]);
    assert!(e.contains("no calibrated novelty threshold"), "{e}");
    // A config with a typo names the file and the key.
    let typo = dir.join("typo.yaml");
    std::fs::write(&typo, "pipeline:\n  hopp: 3\n").unwrap();
    let e = replay_err(&[
        bag.as_os_str(),
        "--model".as_ref(),
        bimacs.as_os_str(),
        "--config".as_ref(),
        typo.as_os_str(),
    ]);
    assert!(e.contains("typo.yaml") && e.contains("hopp"), "{e}");
    // A bag truncated inside its only chunk holds nothing readable: the command fails naming
    // the bag, the report says it is unreadable, and no output bag is left behind.
    let bytes = std::fs::read(&bag).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = replay_err(&[
        cut.as_os_str(),
        "--model".as_ref(),
        bimacs.as_os_str(),
        "--config".as_ref(),
        cfg.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");
    assert!(e.contains("1 unreadable"), "{e}");
    let left: Vec<_> = std::fs::read_dir(&out)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains("mcap"))
                .collect()
        })
        .unwrap_or_default();
    assert!(left.is_empty(), "left behind: {left:?}");
    let rep = report::read_json(&out.join("report.json")).unwrap();
    assert_eq!(rep.sequences.len(), 1);
    assert_eq!(
        rep.sequences[0].bag_status.status,
        bag::BagStatus::Unreadable
    );
    assert_eq!(rep.totals.bags_unreadable, 1);
}

/// Writes a bag whose skeleton channel carries one payload that is not CDR of a Skeleton.
fn bag_with_garbage(path: &Path, take: &Take) {
    use std::collections::BTreeMap;
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(std::io::BufWriter::new(
            std::fs::File::create(path).unwrap(),
        ))
        .unwrap();
    w.write_metadata(&mcap::records::Metadata {
        name: "owas".into(),
        metadata: bag::take_metadata(take),
    })
    .unwrap();
    use owas::msg::RosMessage;
    let sk = w
        .add_schema(
            owas::msg::Skeleton::TYPE_NAME,
            "ros2msg",
            owas::msg::Skeleton::schema_text().as_bytes(),
        )
        .unwrap();
    let ob = w
        .add_schema(
            owas::msg::Objects::TYPE_NAME,
            "ros2msg",
            owas::msg::Objects::schema_text().as_bytes(),
        )
        .unwrap();
    let cs = w
        .add_channel(sk, bag::SKELETON_TOPIC, "cdr", &BTreeMap::new())
        .unwrap();
    let co = w
        .add_channel(ob, bag::OBJECTS_TOPIC, "cdr", &BTreeMap::new())
        .unwrap();
    let mut seq = 0;
    let mut put = |w: &mut mcap::Writer<_>, ch: u16, t: u64, data: &[u8]| {
        seq += 1;
        let h = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: seq,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&h, data).unwrap();
    };
    for (i, s) in take.skeletons.iter().enumerate() {
        let t = s.header.stamp.to_nanos() as u64;
        if i == 5 {
            put(&mut w, cs, t, &[0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f]);
        } else {
            put(&mut w, cs, t, &owas::msg::cdr::encode(s).unwrap());
        }
        if let Some(o) = take.objects.get(i) {
            put(
                &mut w,
                co,
                o.header.stamp.to_nanos() as u64,
                &owas::msg::cdr::encode(o).unwrap(),
            );
        }
    }
    w.finish().unwrap();
}

#[test]
fn bad_messages_are_counted_and_replay_finishes() {
    let dir = tempdir("bad");
    let mut t = takes(60).remove(0);
    // Wrong joint count, a NaN joint, a repeated stamp.
    t.skeletons[10].positions.pop();
    t.skeletons[20].positions[0] = Point {
        x: f64::NAN,
        y: 0.0,
        z: 0.0,
    };
    t.skeletons[30].header.stamp = t.skeletons[29].header.stamp;
    t.labels.clear();
    let bag = dir.join("bad.mcap");
    bag_with_garbage(&bag, &t);
    let model = tiny_model(&dir, "bimacs", Some(0.5));
    let cfg = small_config(&dir, None);
    let out = dir.join("out");
    let o = owas()
        .arg("replay")
        .arg(&bag)
        .arg("--model")
        .arg(&model)
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("3 rejected") && stdout.contains("1 undecodable"),
        "{stdout}"
    );
    let rep = report::read_json(&out.join("report.json")).unwrap();
    let r = &rep.totals.rejects;
    assert_eq!(
        (
            r.wrong_joint_count,
            r.non_finite_skeleton,
            r.skeleton_stamp_repeated
        ),
        (1, 1, 1)
    );
    assert_eq!(rep.totals.undecodable_messages, 1);
    // 60 skeletons: one undecodable, three rejected.
    assert_eq!(rep.totals.frames, 56);
    assert!(rep.metrics.is_none(), "no labels: no metrics");
    assert!(!out.join("plots").exists(), "no plots without ground truth");
    let split = rep.sequences[0].split.clone();
    assert_eq!(split.as_deref(), t.split.map(Split::as_str));
}

/// Timing of a whole synthetic take through a full-size (untrained) EPGCN with the shipped
/// Bimacs config, report and plots included. Run with `--ignored --nocapture`.
#[test]
#[ignore]
fn replay_speed_full_size() {
    let dir = tempdir("speed");
    let cfg = common::pouring(1);
    let spec = synth::plan(&cfg).unwrap().remove(0);
    let take = synth::generate_take(&cfg, &spec).unwrap();
    let bag = dir.join("take.mcap");
    bag::write_take(&bag, &take).unwrap();
    let l = Layout::bimacs();
    let names = l
        .known_classes()
        .iter()
        .map(|&i| l.class_names[i].clone())
        .collect();
    let c = Config::epgcn("bimacs", names);
    let m = Model::init(&c, &Device::Cpu).unwrap();
    let mut meta = ModelMeta::new(c);
    meta.novelty = Some(NoveltyDetector {
        kind: ScoreKind::MaxSoftmax,
        threshold: 0.5,
    });
    let model = dir.join("full.safetensors");
    checkpoint::save(&model, &m, &meta, &[]).unwrap();
    let shipped = common::root().join("config/bimacs.yaml");
    let t0 = std::time::Instant::now();
    let o = owas()
        .arg("replay")
        .arg(&bag)
        .arg("--model")
        .arg(&model)
        .arg("--config")
        .arg(&shipped)
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    println!(
        "{} frames in {:.1} s\n{}",
        take.skeletons.len(),
        t0.elapsed().as_secs_f64(),
        String::from_utf8_lossy(&o.stdout)
    );
}

/// Messages in each chunk of a bag, in file order, counted with mcap's own chunk reader on
/// the intact file; with each chunk's offset and length.
fn chunk_messages(bytes: &[u8]) -> Vec<(u64, u64, usize)> {
    let mut out = Vec::new();
    let mut at = 8usize;
    while at + 9 <= bytes.len() - 8 {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if op == 0x06 {
            let rec = mcap::parse_record(op, &bytes[at + 9..at + 9 + len]).unwrap();
            let mcap::records::Record::Chunk { header, data } = rec else {
                panic!("not a chunk")
            };
            let n = mcap::read::ChunkReader::new(header, &data)
                .unwrap()
                .filter(|r| matches!(r, Ok(mcap::records::Record::Message { .. })))
                .count();
            out.push((at as u64, 9 + len as u64, n));
        }
        at += 9 + len;
    }
    out
}

#[test]
fn a_damaged_bag_costs_only_its_damaged_part() {
    let f = fixture("corpus");
    let corpus = f.dir.join("corpus");
    std::fs::create_dir_all(&corpus).unwrap();
    let opts = bag::BagWriteOptions {
        chunk_size: 16 << 10,
        zstd: true,
    };
    let mut bags = Vec::new();
    for (name, t) in ["a", "b", "c"]
        .iter()
        .zip([&f.takes[0], &f.takes[1], &f.takes[0]])
    {
        let mut t = t.clone();
        t.name = name.to_string();
        let p = corpus.join(format!("{name}.mcap"));
        bag::write_take_with(&p, &t, &opts).unwrap();
        bags.push(p);
    }
    let cfg = RuntimeConfig::from_file(&f.config).unwrap();
    let rt = Runtime::load(&cfg, Some(&f.model)).unwrap();
    let intact = replay_bags(&rt, &bags, &ReplayOptions::default()).unwrap();

    // The middle bag loses its power halfway: cut inside a chunk.
    let bytes = std::fs::read(&bags[1]).unwrap();
    let ch = chunk_messages(&bytes);
    assert!(ch.len() >= 4, "{} chunks", ch.len());
    let k = ch.len() / 2;
    let cut = (ch[k].0 + ch[k].1 / 2) as usize;
    std::fs::write(&bags[1], &bytes[..cut]).unwrap();
    // A zstd chunk this small is one block, which decodes only whole.
    let before: u64 = ch[..k].iter().map(|c| c.2 as u64).sum();

    let out = f.dir.join("corpus_out");
    let run = |extra: &[&str]| {
        owas()
            .arg("replay")
            .arg(&corpus)
            .arg("--model")
            .arg(&f.model)
            .arg("--config")
            .arg(&f.config)
            .arg("--out")
            .arg(&out)
            .arg("--no-plots")
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&[]);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        !o.status.success(),
        "a damaged bag must fail the run: {stderr}"
    );
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains("1 of 3 bags damaged") && last.contains("b.mcap"),
        "said last: {stderr}"
    );
    // The damage is logged once for the bag.
    assert_eq!(stderr.matches("b.mcap is damaged").count(), 1, "{stderr}");
    assert!(
        stdout.contains("replayed 3 bag(s) (2 ok, 1 salvaged, 0 unreadable)"),
        "{stdout}"
    );

    let rep = report::read_json(&out.join("report.json")).unwrap();
    assert_eq!(rep.sequences.len(), 3);
    let (a, b, c) = (&rep.sequences[0], &rep.sequences[1], &rep.sequences[2]);
    assert_eq!(
        (a.name.as_str(), b.name.as_str(), c.name.as_str()),
        ("a", "b", "c")
    );
    for (q, full) in [(a, &intact[0]), (c, &intact[2])] {
        assert_eq!(q.bag_status.status, bag::BagStatus::Ok);
        assert!(!q.cut_short);
        assert_eq!(q.frames, full.frames.len(), "{} in full", q.name);
    }
    assert_eq!(b.bag_status.status, bag::BagStatus::Salvaged);
    assert_eq!(b.bag_status.messages_salvaged, before);
    assert_eq!(b.bag_status.messages_lost, None, "no summary: unknown");
    assert_eq!(b.bag_status.damage.len(), 1);
    assert_eq!(b.bag_status.damage[0].offset, ch[k].0);
    assert!(b.cut_short);
    assert!(b.frames > 0 && b.frames < intact[1].frames.len());
    assert_eq!(
        (
            rep.totals.bags_ok,
            rep.totals.bags_salvaged,
            rep.totals.bags_unreadable
        ),
        (2, 1, 0)
    );
    // The salvaged frames are scored like any others.
    let m = rep.metrics.as_ref().expect("metrics");
    assert!(b.labelled_frames > 0);
    assert_eq!(
        m.frames,
        a.labelled_frames + b.labelled_frames + c.labelled_frames
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("b (cut short)") && md.contains("## Damaged bags"),
        "{md}"
    );
    // Every bag has its output bag; the salvaged one holds the salvaged inputs.
    for n in ["a", "b", "c"] {
        assert!(out.join(format!("{n}.mcap")).exists(), "{n}.mcap");
    }
    let copied = BagReader::open(&out.join("b.mcap"))
        .unwrap()
        .filter(|m| {
            matches!(
                m,
                Ok(bag::BagMessage {
                    msg: Decoded::Skeleton(_) | Decoded::Objects(_) | Decoded::Label(_),
                    ..
                })
            )
        })
        .count() as u64;
    assert_eq!(copied, before);
    // It says what its input lost (a metadata record after the messages), and is whole.
    let mut r = BagReader::open(&out.join("b.mcap")).unwrap();
    r.by_ref().for_each(drop);
    let input = r
        .metadata("owas.input")
        .expect("input status in the output bag");
    assert!(input["status"].starts_with("salvaged"), "{input:?}");
    assert!(!r.salvage().is_damaged(), "the output bag itself is whole");

    // A complete salvage is accepted with --allow-damaged.
    let o = run(&["--allow-damaged"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // An empty file among them is unreadable: still a failure, the others still replayed.
    std::fs::write(corpus.join("d.mcap"), b"").unwrap();
    let o = run(&["--allow-damaged"]);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr
            .lines()
            .last()
            .unwrap_or_default()
            .contains("2 of 4 bags damaged"),
        "{stderr}"
    );
    let rep = report::read_json(&out.join("report.json")).unwrap();
    assert_eq!(rep.sequences.len(), 4);
    assert_eq!(
        rep.sequences[3].bag_status.status,
        bag::BagStatus::Unreadable
    );
    assert!(rep.sequences[3].bag_status.reason.is_some());
    assert_eq!(rep.sequences[2].frames, intact[2].frames.len());
}

/// rosbag2 directories on both sides: `owas replay --rosbag2` writes `NAME/NAME_0.mcap` with
/// a version-9 `metadata.yaml` (topics, types, counts, QoS, type hashes), and a replay of those
/// directories, or of a folder holding them, decides exactly as the replay of the bare files.
#[test]
fn rosbag2_directories_in_and_out() {
    let f = fixture("replay-rosbag2");
    let out = f.dir.join("out-dirs");
    let o = owas()
        .arg("replay")
        .args(&f.bags)
        .args(["--no-plots", "--rosbag2", "--model"])
        .arg(&f.model)
        .arg("--config")
        .arg(&f.config)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for t in &f.takes {
        let dir = out.join(&t.name);
        let meta = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
        let v: serde_json::Value = serde_norway::from_str(&meta).unwrap();
        let info = &v["rosbag2_bagfile_information"];
        assert_eq!(info["version"], 9);
        assert_eq!(info["storage_identifier"], "mcap");
        let file = format!("{}_0.mcap", t.name);
        assert_eq!(info["relative_file_paths"][0], file.as_str());
        assert!(dir.join(&file).exists());
        let topics = info["topics_with_message_count"].as_array().unwrap();
        let actions = topics
            .iter()
            .find(|x| x["topic_metadata"]["name"] == "/owas/actions")
            .expect("no actions topic in the metadata");
        assert_eq!(
            actions["topic_metadata"]["type"],
            "owas_msgs/msg/ActionSegmentation"
        );
        assert!(actions["message_count"].as_u64().unwrap() > 0);
        assert!(actions["topic_metadata"]["type_description_hash"]
            .as_str()
            .unwrap()
            .starts_with("RIHS01_"));
        let total: u64 = topics
            .iter()
            .map(|x| x["message_count"].as_u64().unwrap())
            .sum();
        assert_eq!(info["message_count"].as_u64().unwrap(), total);
    }
    // The directories as input, one by one and as a folder, against the bare files.
    let decisions = |inputs: &[PathBuf], tag: &str| -> String {
        let csv = f.dir.join(format!("{tag}.csv"));
        let o = owas()
            .arg("replay")
            .args(inputs)
            .args(["--no-plots", "--model"])
            .arg(&f.model)
            .arg("--config")
            .arg(&f.config)
            .arg("--out")
            .arg(f.dir.join(tag))
            .arg("--export-frames")
            .arg(&csv)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(csv).unwrap()
    };
    let bare = decisions(&f.bags, "bare");
    let dirs: Vec<PathBuf> = f.takes.iter().map(|t| out.join(&t.name)).collect();
    assert_eq!(decisions(&dirs, "dirs"), bare);
    assert_eq!(decisions(std::slice::from_ref(&out), "folder"), bare);
    // A folder that is not a bag says so.
    let o = owas()
        .arg("replay")
        .arg(
            f.dir
                .join("out-dirs")
                .join(&f.takes[0].name)
                .join("nothing"),
        )
        .output()
        .unwrap();
    assert!(!o.status.success());
}

/// `jobs` workers computing the model ahead give the sequential replay's results, bag for
/// bag and byte for byte in the output bags, with the online clusterer carrying over from bag
/// to bag, over more bags than workers, one of them truncated.
#[test]
fn a_parallel_replay_decides_as_the_sequential_one() {
    let f = fixture("parallel_replay");
    let corpus = f.dir.join("parallel_corpus");
    std::fs::create_dir_all(&corpus).unwrap();
    // Small chunks, so that a cut leaves whole chunks in front of it.
    let opts = bag::BagWriteOptions {
        chunk_size: 16 << 10,
        zstd: true,
    };
    let mut bags = Vec::new();
    for i in 0..7 {
        let mut t = f.takes[i % 2].clone();
        t.name = format!("take{i}");
        let p = corpus.join(format!("take{i}.mcap"));
        bag::write_take_with(&p, &t, &opts).unwrap();
        bags.push(p);
    }
    // One bag cut short in the middle of the file: workers and the in-order replay salvage it
    // alike.
    let bytes = std::fs::read(&bags[3]).unwrap();
    std::fs::write(&bags[3], &bytes[..bytes.len() * 2 / 3]).unwrap();
    let cfg = RuntimeConfig::from_file(&f.config).unwrap();
    let rt = Runtime::load(&cfg, Some(&f.model)).unwrap();
    let run = |jobs: usize| {
        let out = f.dir.join(format!("parallel_out_{jobs}"));
        let res = replay_bags(
            &rt,
            &bags,
            &ReplayOptions {
                out_dir: Some(out),
                keep_features: true,
                keep_logits: true,
                jobs,
                ..Default::default()
            },
        )
        .unwrap();
        res.into_iter()
            .map(|r| {
                let written = r
                    .output_bag
                    .as_ref()
                    .map(|p| std::fs::read(p).unwrap())
                    .unwrap_or_default();
                let summary = format!(
                    "{} {:?} segments {} messages {} {:?} {:?}",
                    r.name, r.split, r.segments, r.action_messages, r.rejects, r.health
                );
                (summary, r.frames, r.features, r.logits, written)
            })
            .collect::<Vec<_>>()
    };
    let sequential = run(1);
    assert_eq!(sequential.len(), bags.len());
    assert!(
        sequential.iter().any(|s| s.1.iter().any(|x| x.novel)),
        "no frame was flagged: the clusterer is not exercised"
    );
    assert!(
        sequential[3].0.contains("Salvaged"),
        "the cut bag: {}",
        sequential[3].0
    );
    for jobs in [2, 3] {
        let parallel = run(jobs);
        assert_eq!(parallel.len(), sequential.len());
        for (i, (p, s)) in parallel.iter().zip(&sequential).enumerate() {
            assert_eq!(p.0, s.0, "jobs {jobs}, bag {i}");
            assert!(
                p.1 == s.1,
                "jobs {jobs}, bag {i}: the decided frames differ"
            );
            assert!(p.2 == s.2, "jobs {jobs}, bag {i}: the features differ");
            assert!(p.3 == s.3, "jobs {jobs}, bag {i}: the logits differ");
            assert!(p.4 == s.4, "jobs {jobs}, bag {i}: the output bags differ");
        }
    }
}

/// A parallel replay whose consumer fails part-way stops with that error, at that bag, and
/// returns (its workers joined).
#[test]
fn a_parallel_replay_stops_at_its_consumers_error() {
    let f = fixture("parallel_stop");
    let mut bags = Vec::new();
    for i in 0..6 {
        let p = f.dir.join(format!("stop{i}.mcap"));
        std::fs::copy(&f.bags[i % 2], &p).unwrap();
        bags.push(p);
    }
    let cfg = RuntimeConfig::from_file(&f.config).unwrap();
    let rt = Runtime::load(&cfg, Some(&f.model)).unwrap();
    let mut seen = 0;
    let r = owas::replay::replay_each(
        &rt,
        &bags,
        &ReplayOptions {
            jobs: 3,
            ..Default::default()
        },
        |_| {
            seen += 1;
            if seen == 2 {
                Err(owas::Error::Other("consumer gave up".into()))
            } else {
                Ok(())
            }
        },
    );
    let e = r.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("consumer gave up"), "{e}");
    assert_eq!(seen, 2);
}
