//! Open-world pieces: novelty scores, threshold calibration, K-means, Hungarian matching and
//! the streaming clusterer.

use owas::openworld::{
    hungarian_accuracy, kmeans, score_frame, ClusterConfig, ClusterM, NoveltyDetector, ScoreKind,
    StreamingClusterer, DEFAULT_TARGET_ID_RECALL,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

#[test]
fn scores_by_hand() {
    // logits (0, ln 3): softmax (1/4, 3/4)
    let l = [0.0, 3f32.ln()];
    let s = score_frame(&l, ScoreKind::MaxSoftmax);
    assert_eq!(s.class, 1);
    assert!((s.known_confidence - 0.75).abs() < 1e-6);
    assert!((s.novelty - 0.25).abs() < 1e-6);
    let e = score_frame(&l, ScoreKind::Energy);
    assert!(
        (e.novelty + 4f32.ln()).abs() < 1e-6,
        "−logsumexp = −ln 4, got {}",
        e.novelty
    );
    assert!((e.known_confidence - 0.75).abs() < 1e-6);
    let m = score_frame(&l, ScoreKind::MaxLogit);
    assert!((m.novelty + 3f32.ln()).abs() < 1e-6);
}

#[test]
fn scores_are_stable_for_large_logits() {
    let s = score_frame(&[1000.0, 0.0, -1000.0], ScoreKind::MaxSoftmax);
    assert!(s.known_confidence.is_finite() && (s.known_confidence - 1.0).abs() < 1e-6);
    let e = score_frame(&[1000.0, 1000.0], ScoreKind::Energy);
    assert!(
        (e.novelty + 1000.0 + 2f32.ln()).abs() < 1e-3,
        "{}",
        e.novelty
    );
}

#[test]
fn score_kind_serialises_in_snake_case() {
    assert_eq!(
        serde_json::to_string(&ScoreKind::MaxSoftmax).unwrap(),
        "\"max_softmax\""
    );
    assert_eq!(
        serde_json::from_str::<ScoreKind>("\"energy\"").unwrap(),
        ScoreKind::Energy
    );
    assert_eq!(ScoreKind::default(), ScoreKind::MaxSoftmax);
}

#[test]
fn calibration_keeps_the_target_share_of_id_frames() {
    // 0.00, 0.01, …, 0.99 shuffled: keeping 95 of 100 needs threshold 0.94
    let mut v: Vec<f32> = (0..100).map(|i| i as f32 / 100.0).collect();
    v.reverse();
    let d =
        NoveltyDetector::calibrate(ScoreKind::MaxSoftmax, &v, DEFAULT_TARGET_ID_RECALL).unwrap();
    assert_eq!(d.threshold, 0.94);
    let kept = v
        .iter()
        .filter(|&&n| {
            !d.is_novel(&owas::openworld::FrameScore {
                class: 0,
                known_confidence: 0.0,
                novelty: n,
            })
        })
        .count();
    assert_eq!(kept, 95);
    // recall 1 keeps everything
    let d = NoveltyDetector::calibrate(ScoreKind::Energy, &v, 1.0).unwrap();
    assert_eq!(d.threshold, 0.99);
    assert_eq!(d.kind, ScoreKind::Energy);
}

#[test]
fn calibration_with_ties_never_drops_below_target() {
    let v = [0.1f32, 0.5, 0.5, 0.5, 0.9];
    let d = NoveltyDetector::calibrate(ScoreKind::MaxSoftmax, &v, 0.5).unwrap();
    // the 3rd smallest is 0.5; all three 0.5 frames stay known: recall 4/5 ≥ 0.5
    assert_eq!(d.threshold, 0.5);
}

#[test]
fn calibration_rejects_bad_input() {
    assert!(NoveltyDetector::calibrate(ScoreKind::MaxSoftmax, &[], 0.95).is_err());
    assert!(NoveltyDetector::calibrate(ScoreKind::MaxSoftmax, &[0.1], 0.0).is_err());
    assert!(NoveltyDetector::calibrate(ScoreKind::MaxSoftmax, &[0.1], 1.5).is_err());
    assert!(NoveltyDetector::calibrate(ScoreKind::MaxSoftmax, &[0.1, f32::NAN], 0.9).is_err());
}

fn blobs(centres: &[Vec<f32>], per: usize, noise: f32, seed: u64) -> (Vec<f32>, Vec<usize>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let n = Normal::new(0.0f32, noise).unwrap();
    let (mut data, mut truth) = (Vec::new(), Vec::new());
    for i in 0..per * centres.len() {
        let c = rng.random_range(0..centres.len());
        let _ = i;
        data.extend(centres[c].iter().map(|&x| x + n.sample(&mut rng)));
        truth.push(c);
    }
    (data, truth)
}

#[test]
fn kmeans_finds_separated_blobs_and_is_deterministic() {
    let centres = vec![
        vec![0.0, 0.0, 0.0],
        vec![8.0, 0.0, 1.0],
        vec![0.0, 9.0, -3.0],
        vec![5.0, 5.0, 8.0],
    ];
    let (data, truth) = blobs(&centres, 30, 0.5, 1);
    let a = kmeans(&data, 3, 4, 7, 5).unwrap();
    let b = kmeans(&data, 3, 4, 7, 5).unwrap();
    assert_eq!(a, b, "same seed, same result");
    assert!(a.labels.iter().all(|&l| l < 4));
    let (acc, _) = hungarian_accuracy(&a.labels, &truth);
    assert_eq!(acc, 1.0);
    // Lloyd's fixed point: each centroid is the mean of its points, the inertia their spread
    let mut inertia = 0f64;
    for j in 0..4 {
        let pts: Vec<&[f32]> = data
            .chunks(3)
            .zip(&a.labels)
            .filter(|(_, &l)| l == j)
            .map(|(p, _)| p)
            .collect();
        for d in 0..3 {
            let mean = pts.iter().map(|p| p[d] as f64).sum::<f64>() / pts.len() as f64;
            assert!((mean - a.centroids[j * 3 + d] as f64).abs() < 1e-4);
        }
        for p in pts {
            inertia += (0..3)
                .map(|d| ((p[d] - a.centroids[j * 3 + d]) as f64).powi(2))
                .sum::<f64>();
        }
    }
    assert!((inertia - a.inertia).abs() < 1e-3 * inertia.max(1.0));
}

#[test]
fn kmeans_restarts_never_increase_inertia() {
    let centres = vec![
        vec![0.0, 0.0],
        vec![1.0, 0.0],
        vec![0.0, 1.0],
        vec![1.0, 1.0],
        vec![0.5, 0.5],
    ];
    let (data, _) = blobs(&centres, 20, 0.3, 2);
    let one = kmeans(&data, 2, 5, 3, 1).unwrap();
    let many = kmeans(&data, 2, 5, 3, 8).unwrap();
    // the first restart of `many` is the run of `one` (same seed), so the best of eight is no worse
    assert!(many.inertia <= one.inertia + 1e-9);
}

#[test]
fn kmeans_handles_duplicates_and_rejects_bad_input() {
    let data = [1.0f32, 1.0, 1.0, 1.0, 2.0, 2.0];
    let r = kmeans(&data, 2, 3, 0, 2).unwrap();
    assert!(r.inertia.abs() < 1e-12);
    assert!(
        kmeans(&data, 2, 4, 0, 1).is_err(),
        "more clusters than points"
    );
    assert!(kmeans(&data, 2, 0, 0, 1).is_err());
    assert!(kmeans(&data[..5], 2, 1, 0, 1).is_err(), "ragged data");
    assert!(kmeans(&[f32::NAN, 0.0], 2, 1, 0, 1).is_err());
}

#[test]
fn hungarian_by_hand() {
    // contingency (clusters 7, 8, 9 × truth 0, 1, 2): [[2,1,0],[0,2,0],[1,0,2]] → diagonal, 6/8
    let (acc, map) = hungarian_accuracy(&[7, 7, 7, 8, 8, 9, 9, 9], &[0, 0, 1, 1, 1, 2, 2, 0]);
    assert!((acc - 0.75).abs() < 1e-12);
    assert_eq!(map, vec![(7, 0), (8, 1), (9, 2)]);
    // more clusters than classes: two clusters stay unmatched, their frames are wrong
    let (acc, map) = hungarian_accuracy(&[0, 1, 2, 3, 0, 1], &[4, 4, 5, 5, 4, 5]);
    assert!((acc - 3.0 / 6.0).abs() < 1e-12, "{acc}");
    assert_eq!(map.len(), 2);
    // more classes than clusters
    let (acc, map) = hungarian_accuracy(&[0, 0, 0, 0], &[1, 1, 2, 3]);
    assert!((acc - 0.5).abs() < 1e-12);
    assert_eq!(map, vec![(0, 1)]);
    assert_eq!(hungarian_accuracy(&[], &[]), (0.0, vec![]));
}

/// A segmented stream: `order` lists (class, frames) blocks, as novel actions arrive on a robot.
fn stream(centres: &[Vec<f32>], order: &[(usize, usize)], seed: u64) -> Vec<(usize, Vec<f32>)> {
    let mut rng = StdRng::seed_from_u64(seed);
    let n = Normal::new(0.0f32, 0.5).unwrap();
    let mut out = Vec::new();
    for &(c, len) in order {
        for _ in 0..len {
            out.push((
                c,
                centres[c].iter().map(|&x| x + n.sample(&mut rng)).collect(),
            ));
        }
    }
    out
}

fn majority(ids: &[usize], m: usize) -> (usize, f64) {
    let mut counts = vec![0usize; m];
    for &i in ids {
        counts[i] += 1;
    }
    let (best, n) = counts
        .iter()
        .enumerate()
        .max_by_key(|(_, &n)| n)
        .map(|(i, &n)| (i, n))
        .unwrap();
    (best, n as f64 / ids.len() as f64)
}

#[test]
fn streaming_ids_become_consistent_and_stay_stable() {
    let dim = 8;
    let centres: Vec<Vec<f32>> = (0..3)
        .map(|c| (0..dim).map(|d| if d == c { 10.0 } else { 0.0 }).collect())
        .collect();
    let cfg = ClusterConfig {
        m: ClusterM::Fixed(3),
        seed: 5,
        memory: 128,
        recent: 64,
        warmup: 16,
        refit_every: 64,
        ..Default::default()
    };
    let mut sc = StreamingClusterer::new(&cfg, dim);
    // first cycle: the classes arrive one after the other
    for (_, x) in stream(&centres, &[(0, 150), (1, 150), (2, 150)], 1) {
        let id = sc.assign(&x);
        assert!(id < 3);
    }
    // second and third cycles: each class must get one id, the same in both cycles
    let mut seen = Vec::new();
    for cycle in 0..2 {
        let mut ids_of = vec![Vec::new(); 3];
        for (c, x) in stream(&centres, &[(0, 60), (2, 60), (1, 60), (0, 30)], 10 + cycle) {
            ids_of[c].push(sc.assign(&x));
        }
        let ids: Vec<usize> = ids_of
            .iter()
            .map(|v| {
                let (id, share) = majority(v, 3);
                assert!(share >= 0.95, "cycle {cycle}: purity {share}");
                id
            })
            .collect();
        let mut distinct = ids.clone();
        distinct.sort();
        distinct.dedup();
        assert_eq!(distinct.len(), 3, "one id per class: {ids:?}");
        seen.push(ids);
    }
    assert_eq!(seen[0], seen[1], "pseudo-class ids changed between cycles");
    assert!(sc.buffered() <= 128 + 64, "memory is bounded");
    assert_eq!(sc.seen(), 450 + 2 * 210);
}

#[test]
fn streaming_tolerates_bad_features() {
    let cfg = ClusterConfig {
        m: ClusterM::Fixed(2),
        warmup: 2,
        refit_every: 3,
        ..Default::default()
    };
    let mut sc = StreamingClusterer::new(&cfg, 3);
    for x in [
        vec![1.0, 2.0],
        vec![f32::NAN, 0.0, 0.0, 9.0],
        vec![],
        vec![1.0, 1.0, 1.0],
        vec![5.0, 5.0, 5.0],
    ] {
        assert!(sc.assign(&x) < 2);
    }
    assert_eq!(sc.centroids().len(), 2 * 3);
    assert!(sc.centroids().iter().all(|v| v.is_finite()));
}

#[test]
fn streaming_memory_is_bounded_on_long_streams() {
    let cfg = ClusterConfig {
        m: ClusterM::Fixed(3),
        memory: 50,
        recent: 20,
        warmup: 10,
        refit_every: 500,
        n_init: 1,
        ..Default::default()
    };
    let mut sc = StreamingClusterer::new(&cfg, 4);
    let mut rng = StdRng::seed_from_u64(3);
    for _ in 0..5000 {
        let x: Vec<f32> = (0..4).map(|_| rng.random::<f32>()).collect();
        assert!(sc.assign(&x) < 3);
    }
    assert_eq!(sc.buffered(), 70);
}

#[test]
fn streaming_is_deterministic_for_a_seed() {
    let centres: Vec<Vec<f32>> = vec![vec![0.0, 0.0], vec![6.0, 0.0], vec![0.0, 6.0]];
    let s = stream(&centres, &[(0, 40), (1, 40), (2, 40), (1, 20)], 4);
    let cfg = ClusterConfig {
        m: ClusterM::Fixed(3),
        warmup: 8,
        refit_every: 16,
        ..Default::default()
    };
    let run = || {
        let mut sc = StreamingClusterer::new(&cfg, 2);
        s.iter().map(|(_, x)| sc.assign(x)).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn detector_and_cluster_config_round_trip_through_serde() {
    let d = NoveltyDetector {
        kind: ScoreKind::MaxLogit,
        threshold: -3.5,
    };
    let json = serde_json::to_string(&d).unwrap();
    assert_eq!(serde_json::from_str::<NoveltyDetector>(&json).unwrap(), d);
    // missing knobs take their defaults
    let c: ClusterConfig = serde_json::from_str(r#"{"m": 8}"#).unwrap();
    assert_eq!(c.m, ClusterM::Fixed(8));
    assert_eq!(c.memory, ClusterConfig::default().memory);
    let c: ClusterConfig = serde_json::from_str(r#"{"m": "auto"}"#).unwrap();
    assert_eq!(c.m, ClusterM::Auto);
    let back: ClusterConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(back, c);
    assert!(serde_json::from_str::<ClusterConfig>(r#"{"m": -2}"#).is_err());
}

#[test]
fn streaming_gives_a_late_class_its_own_id() {
    let dim = 4;
    let centres: Vec<Vec<f32>> = (0..3)
        .map(|c| (0..dim).map(|d| if d == c { 10.0 } else { 0.0 }).collect())
        .collect();
    let cfg = ClusterConfig {
        m: ClusterM::Fixed(3),
        memory: 64,
        recent: 32,
        warmup: 16,
        refit_every: 32,
        n_init: 3,
        ..Default::default()
    };
    let mut sc = StreamingClusterer::new(&cfg, dim);
    // a long history of two classes, then a third one appears
    let history: Vec<(usize, usize)> = (0..20).flat_map(|_| [(0, 50), (1, 50)]).collect();
    let mut last_ids = vec![Vec::new(); 3];
    for (c, x) in stream(&centres, &history, 6) {
        let id = sc.assign(&x);
        last_ids[c].push(id);
    }
    let late = stream(&centres, &[(2, 150), (0, 40), (1, 40)], 7);
    let mut ids_of = vec![Vec::new(); 3];
    for (i, (c, x)) in late.iter().enumerate() {
        let id = sc.assign(x);
        // judge the third class once the ring has had time to hold it and a re-fit ran
        if i >= 80 {
            ids_of[*c].push(id);
        }
    }
    let (c_id, c_share) = majority(&ids_of[2], 3);
    assert!(c_share >= 0.95, "late class purity {c_share}");
    for old in [0, 1] {
        let (id, share) = majority(&ids_of[old], 3);
        assert!(share >= 0.95, "class {old} purity {share}");
        assert_ne!(id, c_id, "late class shares an id with class {old}");
    }
}
