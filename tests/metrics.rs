//! Metrics: hand-computed cases, and agreement with the reference implementation
//! (`shared/reference/metrics.py`) on the seeded inputs of
//! `tests/fixtures/metrics/reference.json` (written by `scripts/make_metric_fixtures.py`).

use owas::metrics::{
    auroc, edit_score, evaluate, f1_at_k, f_score_counts, frame_accuracy, h_score, kmeans_accuracy,
    levenshtein, segments, ClassSets, EvalConfig, Evaluator, FrameRecord, Report, ScoreCounts,
    Segment, SegmentOptions, SequenceRecords, F1_OVERLAPS, UNKNOWN,
};
use rand::{Rng, SeedableRng};
use serde_json::Value;

const TOL: f64 = 1e-9;

fn quirk(on: bool) -> SegmentOptions {
    SegmentOptions {
        bg_class: vec![],
        mstcn_quirk: on,
    }
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < TOL, "{what}: got {a}, want {b}");
}

// ---------------------------------------------------------------------------------------------
// hand-computed

#[test]
fn accuracy_drops_unlabelled_frames() {
    // frame 3 is unlabelled, so only two frames count and both are right
    close(
        frame_accuracy(&[vec![0, 1, 5]], &[vec![0, 1, -1]]).unwrap(),
        100.0,
        "acc",
    );
    // labelled frames: (0,0) right, (1,0) wrong, (2,2) right, (9,2) wrong → 2 of 4
    let acc = frame_accuracy(&[vec![0, 1], vec![2, 2, 9]], &[vec![0, 0], vec![2, -1, 2]]).unwrap();
    close(acc, 50.0, "acc over sequences");
    assert!(frame_accuracy(&[vec![0]], &[vec![0, 1]]).is_err());
}

#[test]
fn segments_follow_mstcn_including_the_last_end_quirk() {
    let s = |l, start, end| Segment {
        label: l,
        start,
        end,
    };
    assert_eq!(
        segments(&[1, 1, 2], &quirk(true)),
        vec![s(1, 0, 2), s(2, 2, 2)]
    );
    assert_eq!(
        segments(&[1, 1, 2], &quirk(false)),
        vec![s(1, 0, 2), s(2, 2, 3)]
    );
    let bg = SegmentOptions {
        bg_class: vec![0],
        mstcn_quirk: false,
    };
    assert_eq!(
        segments(&[0, 3, 3, 0, 4], &bg),
        vec![s(3, 1, 3), s(4, 4, 5)]
    );
    assert!(segments(&[], &quirk(true)).is_empty());
}

#[test]
fn f1_on_a_hand_worked_example() {
    // gt: 0[0,10) 1[10,20) 2[20,29) (quirk); pred: 0[0,10) 1[10,14) 3[14,16) 1[16,20) 2[20,29)
    // IoU: 0 → 1; first 1 → 4/10; 3 → 0 (no gt of label 3); second 1 → 4/10 but already hit;
    // 2 → 1. At k ≤ 0.4: TP 3, FP 2, FN 0 → P .6, R 1, F1 75. At 0.5: TP 2, FP 3, FN 1 →
    // P .4, R 2/3, F1 50.
    let gt: Vec<i64> = [vec![0; 10], vec![1; 10], vec![2; 10]].concat();
    let pr: Vec<i64> = [vec![0; 10], vec![1; 4], vec![3; 2], vec![1; 4], vec![2; 10]].concat();
    let f1 = f1_at_k(
        std::slice::from_ref(&pr),
        std::slice::from_ref(&gt),
        &F1_OVERLAPS,
        &quirk(true),
    )
    .unwrap();
    close(f1[0], 75.0, "F1@10");
    close(f1[1], 75.0, "F1@25");
    close(f1[2], 50.0, "F1@50");
    // Summed over sequences: (pred, gt) adds TP 2/FP 3/FN 1, (gt, gt) TP 3 → P 5/8, R 5/6.
    let f1 = f1_at_k(
        &[pr.clone(), gt.clone()],
        &[gt.clone(), gt.clone()],
        &[0.5],
        &quirk(true),
    )
    .unwrap();
    let (p, r) = (5.0 / 8.0, 5.0 / 6.0);
    close(
        f1[0],
        100.0 * 2.0 * p * r / (p + r),
        "F1@50 over two sequences",
    );
    // segment labels 0 1 3 1 2 vs 0 1 2: two deletions over max length 5
    close(
        edit_score(&[pr], &[gt], &quirk(true)).unwrap(),
        100.0 * (1.0 - 2.0 / 5.0),
        "edit",
    );
}

#[test]
fn zero_length_last_segments_are_false_positives_under_the_quirk() {
    // Both last segments are [2, 2): IoU 0/0; MS-TCN counts the prediction as an FP and the gt
    // segment stays unhit.
    assert_eq!(
        f_score_counts(&[1, 1, 2], &[1, 1, 2], 0.1, &quirk(true)),
        (1, 1, 1)
    );
    assert_eq!(
        f_score_counts(&[1, 1, 2], &[1, 1, 2], 0.1, &quirk(false)),
        (2, 0, 0)
    );
}

#[test]
fn levenshtein_distances() {
    assert_eq!(levenshtein(&[], &[]), 0);
    assert_eq!(levenshtein(&[1, 2, 3], &[]), 3);
    assert_eq!(levenshtein(&[1, 2, 3], &[1, 3]), 1);
    assert_eq!(levenshtein(&[1, 2, 3], &[3, 2, 1]), 2);
}

#[test]
fn auroc_counts_ties_as_half() {
    // positives 0.35, 0.8; negatives 0.1, 0.4: pairs won 0.35>0.1, 0.8>0.1, 0.8>0.4 → 3/4
    close(
        auroc(&[false, false, true, true], &[0.1, 0.4, 0.35, 0.8]).unwrap(),
        75.0,
        "auroc",
    );
    // all scores tied → 0.5
    close(
        auroc(&[false, true, true], &[0.2, 0.2, 0.2]).unwrap(),
        50.0,
        "all tied",
    );
    // one tie (0.5 vs 0.5) and one win: (1 + 0.5) / 2
    close(
        auroc(&[false, true, true], &[0.5, 0.5, 0.9]).unwrap(),
        75.0,
        "one tie",
    );
    assert!(auroc(&[true, true], &[0.1, 0.2]).is_err(), "one class only");
    assert!(auroc(&[true, false], &[f32::NAN, 0.2]).is_err());
}

#[test]
fn h_score_is_the_harmonic_mean() {
    close(h_score(50.0, 100.0), 2.0 / (1.0 / 50.0 + 1.0 / 100.0), "h");
    assert!(
        (h_score(84.62, 84.69) - 84.65).abs() < 0.01,
        "the paper's EPGCN row"
    );
    assert_eq!(h_score(0.0, 90.0), 0.0);
}

#[test]
fn kmeans_accuracy_on_separated_blobs() {
    // three tight blobs 10 apart: every reasonable K-means finds them
    let centres = [[0.0f32, 0.0], [10.0, 0.0], [0.0, 10.0]];
    let mut feats = Vec::new();
    let mut truth = Vec::new();
    for i in 0..60 {
        let c = i % 3;
        let jitter = (i as f32 * 0.37).sin() * 0.3;
        feats.extend_from_slice(&[centres[c][0] + jitter, centres[c][1] - jitter]);
        truth.push([30, 31, 32][c]);
    }
    let (acc, map) = kmeans_accuracy(&feats, 2, &truth, 3, 0, 4).unwrap();
    close(acc, 100.0, "acc");
    let mut truths: Vec<usize> = map.iter().map(|&(_, t)| t).collect();
    truths.sort();
    assert_eq!(truths, vec![30, 31, 32]);
}

fn rec(
    truth: i64,
    pred: usize,
    novelty: f32,
    novel: bool,
    feat: Vec<f32>,
    pseudo: Option<usize>,
) -> FrameRecord {
    FrameRecord {
        truth,
        pred,
        label: None,
        novelty,
        novel,
        feat,
        pseudo,
    }
}

/// Layout ids 0 and 2 known (model classes 0, 1), 1 and 3 novel.
fn two_known_two_novel() -> ClassSets {
    ClassSets {
        known: vec![0, 2],
        novel: vec![1, 3],
    }
}

#[test]
fn evaluate_a_hand_worked_protocol() {
    let classes = two_known_two_novel();
    let a = vec![0.0, 0.0];
    let b = vec![10.0, 0.0];
    let frames = vec![
        rec(0, 0, 0.1, false, a.clone(), None),    // known, right
        rec(0, 1, 0.2, false, a.clone(), None),    // known, wrong class
        rec(2, 1, 0.7, true, b.clone(), Some(1)),  // known, wrongly flagged
        rec(1, 0, 0.9, true, a.clone(), Some(0)),  // novel, flagged
        rec(1, 0, 0.8, true, a.clone(), Some(0)),  // novel, flagged
        rec(3, 1, 0.6, true, b.clone(), Some(1)),  // novel, flagged
        rec(3, 1, 0.3, false, b.clone(), None),    // novel, missed
        rec(-1, 0, 0.5, true, a.clone(), Some(0)), // unlabelled: ignored everywhere
    ];
    let seqs = vec![SequenceRecords {
        name: "s".into(),
        frames,
    }];
    let r: Report = evaluate(&seqs, &classes, &EvalConfig::default()).unwrap();
    assert_eq!(
        (r.frames, r.known_frames, r.novel_frames, r.flagged_frames),
        (7, 3, 4, 4)
    );
    // ACC_close: known frames 0, 1, 2 → predicted layout 0, 2, 2 vs 0, 0, 2 → 2/3
    close(r.acc_close.unwrap(), 200.0 / 3.0, "acc_close");
    // open labels truth 0 0 2 U U U U, pred 0 2 U U U U 2 → right: 0, U, U, U → 4/7
    close(r.acc_open.unwrap(), 400.0 / 7.0, "acc_open");
    // AUROC: novel scores .9 .8 .6 .3 vs known .1 .2 .7: wins 3+3+2+2 = 10 of 12
    close(r.auroc.unwrap(), 1000.0 / 12.0, "auroc");
    // oracle: two blobs, each one novel class → 100
    close(r.acc_ood.unwrap(), 100.0, "acc_ood");
    // end-to-end: flagged frames are at a, a, b, b (one known): clusters {a}, {b}; the three
    // flagged novel frames are all right, the missed one is an error → 3/4
    close(r.acc_ood_e2e.unwrap(), 75.0, "acc_ood_e2e");
    close(r.acc_ood_online.unwrap(), 75.0, "acc_ood_online");
    close(r.h_score.unwrap(), h_score(1000.0 / 12.0, 100.0), "h");
    close(r.id_recall.unwrap(), 200.0 / 3.0, "id recall");
    close(r.novel_recall.unwrap(), 75.0, "novel recall");
    assert_eq!(r.table_row().split(" | ").count(), 8);
    // the report serialises
    let json = serde_json::to_string(&r).unwrap();
    assert!(json.contains("acc_ood_e2e"));
}

#[test]
fn with_features_for_a_sample_of_sequences_the_clustering_metrics_cover_that_sample() {
    let classes = two_known_two_novel();
    let (a, b) = (vec![0.0, 0.0], vec![10.0, 0.0]);
    // Sequence one: the two novel classes in two blobs, all flagged.
    let one = SequenceRecords {
        name: "one".into(),
        frames: vec![
            rec(0, 0, 0.1, false, a.clone(), None),
            rec(1, 0, 0.9, true, a.clone(), Some(0)),
            rec(1, 0, 0.8, true, a.clone(), Some(0)),
            rec(3, 1, 0.6, true, b.clone(), Some(1)),
        ],
    };
    // Sequence two: novel frames that would land in the wrong blobs, one missed.
    let mut two = SequenceRecords {
        name: "two".into(),
        frames: vec![
            rec(2, 1, 0.2, false, a.clone(), None),
            rec(1, 0, 0.7, true, b.clone(), Some(1)),
            rec(3, 1, 0.3, false, a.clone(), None),
        ],
    };
    let cfg = EvalConfig::default();
    let full = evaluate(&[one.clone(), two.clone()], &classes, &cfg).unwrap();
    assert_eq!(full.feature_sequences, 2);
    // The budget dropped sequence two's features.
    for f in &mut two.frames {
        f.feat.clear();
    }
    let sampled = evaluate(&[one.clone(), two.clone()], &classes, &cfg).unwrap();
    let alone = evaluate(std::slice::from_ref(&one), &classes, &cfg).unwrap();
    assert_eq!((sampled.sequences, sampled.feature_sequences), (2, 1));
    // Clustering metrics: those of sequence one alone (its novel frames the denominator).
    close(sampled.acc_ood.unwrap(), alone.acc_ood.unwrap(), "acc_ood");
    close(sampled.acc_ood.unwrap(), 100.0, "acc_ood");
    close(
        sampled.acc_ood_e2e.unwrap(),
        alone.acc_ood_e2e.unwrap(),
        "e2e",
    );
    assert!(
        full.acc_ood.unwrap() < 100.0,
        "the dropped sequence mattered: {full:?}"
    );
    // Everything else: all frames, as with every feature kept.
    assert_eq!(sampled.frames, full.frames);
    assert_eq!(sampled.novel_frames, full.novel_frames);
    assert_eq!(sampled.auroc, full.auroc);
    assert_eq!(sampled.acc_open, full.acc_open);
    assert_eq!(sampled.acc_ood_online, full.acc_ood_online);
    assert_eq!(sampled.clusters, full.clusters);
    // Without any features nothing is sampled: the metrics read features as missing.
    let mut none = one.clone();
    for f in &mut none.frames {
        f.feat.clear();
    }
    let r = evaluate(&[none, two], &classes, &cfg).unwrap();
    assert_eq!(r.feature_sequences, 0);
    assert!(r.acc_ood.is_none() && r.acc_ood_e2e.is_none());
}

#[test]
fn score_counts_stay_within_their_cap_and_keep_the_auroc_close() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let n = 20_000;
    let (mut pos, mut score) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let p = rng.random_bool(0.3);
        // Overlapping score clouds of both signs, as energy scores are.
        let s: f32 = rng.random_range(-3.0..2.0) + if p { 0.8 } else { 0.0 };
        pos.push(p);
        score.push(s);
    }
    let exact = auroc(&pos, &score).unwrap();
    let mut c = ScoreCounts::with_max_keys(512);
    for (&p, &s) in pos.iter().zip(&score) {
        c.add(p, s);
    }
    let bits = c
        .rounded_to_bits()
        .expect("20,000 distinct scores over 512 keys round");
    let rounded = c.auroc().unwrap();
    assert_eq!(
        c.totals(),
        (
            pos.iter().filter(|p| !**p).count() as u64,
            pos.iter().filter(|p| **p).count() as u64
        )
    );
    // Rounding to `bits` mantissa bits: ties only among scores within a relative 2^-bits, a
    // small share of the pairs here.
    assert!(bits >= 4, "rounded to {bits} bits");
    assert!(
        (rounded - exact).abs() < 0.5,
        "rounded {rounded} against exact {exact} ({bits} bits)"
    );
    // Under the cap the counts are exact, −0 and +0 one value.
    let mut e = ScoreCounts::default();
    for (&p, &s) in pos.iter().zip(&score).take(1000) {
        e.add(p, s);
    }
    assert_eq!(e.rounded_to_bits(), None);
    assert_eq!(
        e.auroc().unwrap(),
        auroc(&pos[..1000], &score[..1000]).unwrap()
    );
    close(
        auroc(&[false, true], &[-0.0, 0.0]).unwrap(),
        50.0,
        "signed zeros tie",
    );
    c.add(true, f32::NAN);
    assert!(c.auroc().is_err(), "a NaN score fails the AUROC");
}

#[test]
fn the_evaluator_needs_only_the_sequences_with_features_at_the_end() {
    let classes = two_known_two_novel();
    let (a, b) = (vec![0.0, 0.0], vec![10.0, 0.0]);
    let feats = |on: bool, v: &Vec<f32>| if on { v.clone() } else { vec![] };
    let seq = |name: &str, on: bool| SequenceRecords {
        name: name.into(),
        frames: vec![
            rec(0, 0, 0.1, false, feats(on, &a), None),
            rec(1, 0, 0.9, true, feats(on, &a), Some(0)),
            rec(1, 1, 0.4, false, feats(on, &a), None),
            rec(3, 1, 0.6, true, feats(on, &b), Some(1)),
            rec(3, 1, 0.65, true, feats(on, &b), Some(1)),
            rec(2, 1, 0.7, true, feats(on, &b), Some(1)),
            rec(-1, 0, 0.5, true, vec![], Some(0)),
        ],
    };
    let seqs = vec![seq("x", false), seq("y", true), seq("z", false)];
    let cfg = EvalConfig::default();
    let mut e = Evaluator::new(classes.clone(), cfg.clone());
    for s in &seqs {
        e.push(s).unwrap();
    }
    // Only y carries features: the clustering metrics need it alone.
    let streamed = e.finish(&seqs[1..2]).unwrap();
    assert_eq!(streamed, evaluate(&seqs, &classes, &cfg).unwrap());
    assert_eq!((streamed.sequences, streamed.feature_sequences), (3, 1));
    assert_eq!((streamed.frames, streamed.novel_frames), (18, 12));
    // The online account over the whole stream: ids 0 and 1 each stand for a novel class,
    // both open on their class's first frame.
    let online = streamed.m_online.unwrap();
    assert_eq!((online.published, online.found, online.spurious), (2, 2, 0));
    assert_eq!(online.frames_to_open, vec![(1, Some(0)), (3, Some(0))]);
    // ACC_OOD online: 9 novel frames flagged with their class's id of 12 novel frames.
    close(streamed.acc_ood_online.unwrap(), 75.0, "online");
    // A NaN score fails once the AUROC is wanted.
    let mut bad = seq("bad", false);
    bad.frames[0].novelty = f32::NAN;
    assert!(evaluate(&[bad], &classes, &cfg).is_err());
}

#[test]
fn evaluate_without_novel_frames_leaves_ood_metrics_undefined() {
    let classes = ClassSets {
        known: vec![0, 1],
        novel: vec![2],
    };
    let frames = vec![
        rec(0, 0, 0.1, false, vec![], None),
        rec(1, 0, 0.2, false, vec![], None),
    ];
    let r = evaluate(
        &[SequenceRecords {
            name: "s".into(),
            frames,
        }],
        &classes,
        &EvalConfig::default(),
    )
    .unwrap();
    assert!(r.auroc.is_none() && r.acc_ood.is_none() && r.h_score.is_none());
    close(r.acc_close.unwrap(), 50.0, "acc_close");
    assert_eq!(r.table_row().split(" | ").nth(5), Some("-"));
}

#[test]
fn evaluate_rejects_predictions_outside_the_known_classes() {
    let classes = ClassSets {
        known: vec![0],
        novel: vec![1],
    };
    let frames = vec![rec(0, 3, 0.1, false, vec![], None)];
    assert!(evaluate(
        &[SequenceRecords {
            name: "s".into(),
            frames
        }],
        &classes,
        &EvalConfig::default()
    )
    .is_err());
}

// ---------------------------------------------------------------------------------------------
// agreement with the reference implementation

fn fixture() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/metrics/reference.json"
    );
    let text = std::fs::read_to_string(path).expect("fixture file");
    serde_json::from_str(&text).expect("fixture JSON")
}

fn ints(v: &Value) -> Vec<i64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_i64().unwrap())
        .collect()
}

fn seqs(v: &Value) -> Vec<Vec<i64>> {
    v.as_array().unwrap().iter().map(ints).collect()
}

fn opts(case: &Value) -> SegmentOptions {
    SegmentOptions {
        bg_class: ints(&case["bg"]),
        mstcn_quirk: case["quirk"].as_bool().unwrap(),
    }
}

#[test]
fn reference_uses_the_same_unknown_label() {
    assert_eq!(fixture()["unknown_label"].as_i64(), Some(UNKNOWN));
}

#[test]
fn segments_agree_with_reference() {
    let f = fixture();
    let cases = f["segments"].as_array().unwrap();
    assert!(cases.len() > 10);
    for c in cases {
        let got: Vec<Vec<i64>> = segments(&ints(&c["labels"]), &opts(c))
            .iter()
            .map(|s| vec![s.label, s.start as i64, s.end as i64])
            .collect();
        assert_eq!(got, seqs(&c["out"]), "case {c}");
    }
}

#[test]
fn accuracy_f1_and_edit_agree_with_reference() {
    let f = fixture();
    let cases = f["segmental"].as_array().unwrap();
    assert!(cases.len() >= 40);
    for (i, c) in cases.iter().enumerate() {
        let (p, g, o) = (seqs(&c["preds"]), seqs(&c["gts"]), opts(c));
        close(
            frame_accuracy(&p, &g).unwrap(),
            c["acc"].as_f64().unwrap(),
            &format!("acc {i}"),
        );
        let f1 = f1_at_k(&p, &g, &F1_OVERLAPS, &o).unwrap();
        for (k, want) in c["f1"].as_array().unwrap().iter().enumerate() {
            close(
                f1[k],
                want.as_f64().unwrap(),
                &format!("case {i} F1@{}", F1_OVERLAPS[k]),
            );
        }
        close(
            edit_score(&p, &g, &o).unwrap(),
            c["edit"].as_f64().unwrap(),
            &format!("edit {i}"),
        );
    }
}

#[test]
fn auroc_agrees_with_sklearn() {
    let f = fixture();
    for (i, c) in f["auroc"].as_array().unwrap().iter().enumerate() {
        let y: Vec<bool> = ints(&c["is_ood"]).iter().map(|&v| v != 0).collect();
        let s: Vec<f32> = c["score"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let got = auroc(&y, &s).unwrap();
        assert!(
            (got - c["auroc"].as_f64().unwrap()).abs() < 1e-7,
            "case {i}: {got} vs {}",
            c["auroc"]
        );
    }
}

#[test]
fn hungarian_agrees_with_scipy() {
    let f = fixture();
    for (i, c) in f["hungarian"].as_array().unwrap().iter().enumerate() {
        let cl: Vec<usize> = ints(&c["clusters"]).iter().map(|&v| v as usize).collect();
        let tr: Vec<usize> = ints(&c["truth"]).iter().map(|&v| v as usize).collect();
        let (acc, map) = owas::openworld::hungarian_accuracy(&cl, &tr);
        close(
            100.0 * acc,
            c["acc"].as_f64().unwrap(),
            &format!("hungarian acc {i}"),
        );
        // the optimum can be shared by several mappings; the matched pair count is fixed
        assert_eq!(
            map.len(),
            c["mapping"].as_array().unwrap().len(),
            "case {i}"
        );
        if i < 3 {
            let want: Vec<(usize, usize)> = seqs(&c["mapping"])
                .iter()
                .map(|p| (p[0] as usize, p[1] as usize))
                .collect();
            assert_eq!(map, want, "hand-picked case {i}");
        }
    }
}

#[test]
fn kmeans_accuracy_agrees_with_sklearn_on_separated_blobs() {
    let f = fixture();
    for (i, c) in f["kmeans"].as_array().unwrap().iter().enumerate() {
        let feats: Vec<f32> = c["features"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let truth: Vec<usize> = ints(&c["truth"]).iter().map(|&v| v as usize).collect();
        let dim = c["dim"].as_u64().unwrap() as usize;
        let k = c["k"].as_u64().unwrap() as usize;
        let (acc, _) = kmeans_accuracy(&feats, dim, &truth, k, 0, 10).unwrap();
        close(acc, c["acc"].as_f64().unwrap(), &format!("kmeans case {i}"));
    }
}

#[test]
fn h_score_agrees_with_reference() {
    let f = fixture();
    for c in f["h_score"].as_array().unwrap() {
        let (a, b) = (c["a"].as_f64().unwrap(), c["b"].as_f64().unwrap());
        close(h_score(a, b), c["h"].as_f64().unwrap(), "h");
    }
}

#[test]
fn evaluate_agrees_with_the_reference_composition() {
    let f = fixture();
    let cases = f["evaluate"].as_array().unwrap();
    assert!(!cases.is_empty());
    for (i, c) in cases.iter().enumerate() {
        let classes = ClassSets {
            known: ints(&c["known"]).iter().map(|&v| v as usize).collect(),
            novel: ints(&c["novel"]).iter().map(|&v| v as usize).collect(),
        };
        let seqs: Vec<SequenceRecords> = serde_json::from_value(c["seqs"].clone()).unwrap();
        let r = evaluate(&seqs, &classes, &EvalConfig::default()).unwrap();
        let got = serde_json::to_value(&r).unwrap();
        for (key, want) in c["expected"].as_object().unwrap() {
            let g = got[key]
                .as_f64()
                .unwrap_or_else(|| panic!("case {i}: {key} missing"));
            let w = want.as_f64().unwrap();
            assert!((g - w).abs() < 1e-7, "case {i} {key}: got {g}, want {w}");
        }
    }
}

/// Known classes that differ in channel 1 and spread widely along channel 0; the two novel
/// classes likewise. K-means on the raw features splits along the wide channel; in the space
/// whitened by the known classes' covariance it finds the classes.
#[test]
fn acc_ood_clusters_in_the_whitened_space_of_the_model_statistics() {
    use owas::novelty::{calibrate, CalibrationOptions, Frames};
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let wide = Normal::new(0.0f32, 100.0).unwrap();
    let narrow = Normal::new(0.0f32, 1.0).unwrap();
    let mut draw = |y: f32| [wide.sample(&mut rng), y + narrow.sample(&mut rng)];
    let mut known = |n: usize| {
        let mut f = Frames::default();
        for i in 0..n {
            let c = i % 2;
            f.feats.extend(draw(10.0 * c as f32));
            f.logits
                .extend(if c == 0 { [3.0, -3.0] } else { [-3.0, 3.0] });
            f.labels.push(c);
        }
        f
    };
    let (train, val) = (known(400), known(200));
    let cal = calibrate(&train, &val, 2, 2, &CalibrationOptions::default()).unwrap();
    let classes = two_known_two_novel();
    let mut frames = Vec::new();
    for i in 0..200 {
        let (truth, y) = if i % 2 == 0 { (1, -20.0) } else { (3, 30.0) };
        frames.push(rec(truth, 0, 0.9, true, draw(y).to_vec(), None));
    }
    for i in 0..20 {
        let y = 10.0 * (i % 2) as f32;
        frames.push(rec(
            2 * (i % 2),
            (i % 2) as usize,
            0.1,
            false,
            draw(y).to_vec(),
            None,
        ));
    }
    let seqs = vec![SequenceRecords {
        name: "s".into(),
        frames,
    }];
    let with = EvalConfig {
        stats: Some(std::sync::Arc::new(cal.stats)),
        ..EvalConfig::default()
    };
    let r = evaluate(&seqs, &classes, &with).unwrap();
    assert_eq!(r.kmeans_space, owas::metrics::KmeansSpace::Whitened);
    let (w, raw) = (r.acc_ood.unwrap(), r.acc_ood_raw.unwrap());
    assert!(w > 99.0, "whitened ACC_OOD {w}");
    assert!(raw < 80.0, "raw ACC_OOD {raw}");
    assert!(r.acc_ood_e2e.unwrap() > 99.0);
    // Without statistics the features are clustered as they are.
    let r = evaluate(&seqs, &classes, &EvalConfig::default()).unwrap();
    assert_eq!(r.kmeans_space, owas::metrics::KmeansSpace::Raw);
    assert_eq!((r.acc_ood, r.acc_ood_raw), (Some(raw), None));
}
