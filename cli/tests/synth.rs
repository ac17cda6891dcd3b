//! Behaviour of the synthetic benchmark: reproducibility, the open-world split, the mirrored
//! left-hand sequences, rigid object carrying, message conventions, and the difficulty claim
//! (classes differ in motion, yet a per-frame centroid on raw coordinates is far from right).

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use owas::config::{load, load_str};
use owas::data::synth::{self, Hand, SynthConfig};
use owas::data::{baseline, separation};
use owas::data::{Split, Take};
use owas::stream::{assemble_take, SyncConfig};
use owas::Layout;

fn cfg(layout: &str) -> SynthConfig {
    let mut c = SynthConfig::for_layout(layout).unwrap();
    c.takes_per_task = 1;
    c
}

/// The same recordings without any nuisance, so geometry can be checked exactly.
fn clean(layout: &str) -> SynthConfig {
    let mut c = cfg(layout);
    c.noise_mm = [0.0, 0.0];
    c.dropout = 0.0;
    c.flicker = 0.0;
    c.label_jitter = 0;
    c.camera_motion = 0.0;
    c
}

fn only(c: &SynthConfig, tasks: &[&str]) -> SynthConfig {
    let mut c = c.clone();
    c.tasks = tasks.iter().map(|s| s.to_string()).collect();
    c
}

fn xyz(p: &owas::msg::Point) -> [f64; 3] {
    [p.x, p.y, p.z]
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// (class, start, end) runs of a label sequence.
fn runs(labels: &[i32]) -> Vec<(i32, usize, usize)> {
    let mut out: Vec<(i32, usize, usize)> = vec![];
    for (i, &l) in labels.iter().enumerate() {
        match out.last_mut() {
            Some(r) if r.0 == l => r.2 = i + 1,
            _ => out.push((l, i, i + 1)),
        }
    }
    out
}

fn label_ids(t: &Take) -> Vec<i32> {
    t.labels.iter().map(|l| l.label_id).collect()
}

#[test]
fn same_seed_same_data_other_seed_other_data() {
    for layout in ["bimacs", "h2o"] {
        let c = only(&cfg(layout), &synth::task_names(layout)[..2]);
        let a = synth::generate(&c).unwrap();
        let b = synth::generate(&c).unwrap();
        assert_eq!(a, b, "{layout}: generation is not deterministic");
        let mut c2 = c.clone();
        c2.seed += 1;
        let d = synth::generate(&c2).unwrap();
        assert_eq!(a.len(), d.len());
        assert_ne!(
            a[0].skeletons, d[0].skeletons,
            "{layout}: the seed has no effect"
        );
        // Any single take can be regenerated alone from its plan entry.
        let specs = synth::plan(&c).unwrap();
        let k = specs.len() - 1;
        assert_eq!(synth::generate_take(&c, &specs[k]).unwrap(), a[k]);
        // The seed and knobs are recorded.
        assert_eq!(a[0].meta["seed"], c.seed.to_string());
        let knobs: SynthConfig = serde_json::from_str(&a[0].meta["synth_config"]).unwrap();
        assert_eq!(knobs, c);
    }
}

#[test]
fn novel_classes_only_in_test_and_split_by_subject() {
    for layout in ["bimacs", "h2o"] {
        let l = Layout::by_name(layout).unwrap();
        let c = cfg(layout);
        let takes = synth::generate(&c).unwrap();
        let mut subjects: BTreeMap<Split, BTreeSet<String>> = BTreeMap::new();
        let mut seen: BTreeMap<Split, BTreeSet<i32>> = BTreeMap::new();
        for t in &takes {
            let s = t.split.unwrap();
            subjects
                .entry(s)
                .or_default()
                .insert(t.subject.clone().unwrap());
            seen.entry(s).or_default().extend(label_ids(t));
        }
        let test_subject = format!("subject_{}", c.test_subject);
        assert_eq!(
            subjects[&Split::Test],
            BTreeSet::from([test_subject.clone()]),
            "{layout}"
        );
        assert!(!subjects[&Split::Train].contains(&test_subject));
        assert!(!subjects[&Split::Val].contains(&test_subject));
        for s in [Split::Train, Split::Val] {
            for &id in &seen[&s] {
                assert!(
                    !l.novel_classes.contains(&(id as usize)),
                    "{layout}: novel class {id} in {s:?}"
                );
            }
        }
        for &n in &l.novel_classes {
            assert!(
                seen[&Split::Test].contains(&(n as i32)),
                "{layout}: novel class {n} never in test"
            );
        }
        // Every known class is trained on.
        for k in l.known_classes() {
            assert!(
                seen[&Split::Train].contains(&(k as i32)),
                "{layout}: known class {k} missing from train"
            );
        }
    }
}

#[test]
fn novel_in_train_puts_every_class_in_training_and_keeps_the_test_split() {
    let l = Layout::bimacs();
    let base = cfg("bimacs");
    let mut c = base.clone();
    c.novel_in_train = true;
    let default_takes = synth::generate(&base).unwrap();
    let takes = synth::generate(&c).unwrap();
    let mut train: BTreeSet<i32> = BTreeSet::new();
    for t in takes.iter().filter(|t| t.split == Some(Split::Train)) {
        train.extend(label_ids(t));
    }
    for &n in &l.novel_classes {
        assert!(train.contains(&(n as i32)), "novel class {n} not in train");
    }
    // The test split is the default benchmark's, take for take.
    let test = |ts: &[Take]| -> Vec<Take> {
        ts.iter()
            .filter(|t| t.split == Some(Split::Test))
            .cloned()
            .collect()
    };
    let (a, b) = (test(&default_takes), test(&takes));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.skeletons, y.skeletons, "{:?}", x.name);
        assert_eq!(label_ids(x), label_ids(y), "{:?}", x.name);
    }
    // The default config does not record the switch, so older manifests read the same.
    assert!(!base.to_json().contains("novel_in_train"));
    assert!(c.to_json().contains("\"novel_in_train\":true"));
}

#[test]
fn validation_holds_out_one_take_per_task() {
    let mut c = cfg("bimacs");
    c.takes_per_task = 2;
    let specs = synth::plan(&c).unwrap();
    let mut val: BTreeMap<String, BTreeSet<(usize, usize)>> = BTreeMap::new();
    for s in specs.iter().filter(|s| s.split == Split::Val) {
        assert_ne!(s.subject, c.test_subject);
        val.entry(s.task.clone())
            .or_default()
            .insert((s.subject, s.take));
    }
    let train_tasks: BTreeSet<String> = specs
        .iter()
        .filter(|s| s.split == Split::Train)
        .map(|s| s.task.clone())
        .collect();
    assert_eq!(val.keys().cloned().collect::<BTreeSet<_>>(), train_tasks);
    for (task, recs) in val {
        assert_eq!(recs.len(), 1, "{task}: {recs:?}");
    }
}

#[test]
fn bimacs_messages_follow_the_layout() {
    let l = Layout::bimacs();
    let c = only(&cfg("bimacs"), &["cooking"]);
    let takes = synth::generate(&c).unwrap();
    let mut missing = 0usize;
    let mut joints = 0usize;
    for t in &takes {
        assert_eq!(t.layout, "bimacs");
        assert_eq!(t.skeletons.len(), t.labels.len());
        assert_eq!(t.skeletons.len(), t.objects.len());
        let secs = t.skeletons.len() as f64 / l.fps;
        assert!((15.0..=90.0).contains(&secs), "{}: {secs} s", t.name);
        for (i, s) in t.skeletons.iter().enumerate() {
            // 15 fps from 0.
            assert_eq!(
                s.header.stamp.to_nanos(),
                (i as f64 * 1e9 / 15.0).round() as i64
            );
            assert_eq!(s.joint_names, l.node_names[..12].to_vec());
            assert_eq!(s.confidence.len(), 12);
            for (p, &cf) in s.positions.iter().zip(&s.confidence) {
                joints += 1;
                if cf == 0.0 {
                    missing += 1;
                    assert_eq!(xyz(p), [0.0; 3]);
                }
            }
            for o in &t.objects[i].objects {
                assert!(l.objects.classes().contains(&o.label));
                assert!(o.corners.is_empty());
                // In mm, on or above a table in front of the camera.
                assert!(
                    o.center.z < -800.0 && o.center.z > -2000.0,
                    "{:?}",
                    o.center
                );
            }
            assert_eq!(
                t.labels[i].label_name,
                l.class_names[t.labels[i].label_id as usize]
            );
        }
    }
    let frac = missing as f64 / joints as f64;
    assert!(
        frac > 0.3 * c.dropout && frac < 3.0 * c.dropout,
        "dropout fraction {frac}"
    );
    // Through the stream, every frame survives with 26 nodes.
    let a = assemble_take(&l, &takes[0], &SyncConfig::default()).unwrap();
    assert_eq!(a.labels.len(), takes[0].skeletons.len());
    assert_eq!(a.coords.len(), a.labels.len() * 26 * 3);
}

#[test]
fn left_hand_sequences_are_the_mirrored_scene() {
    let c = only(&clean("bimacs"), &["cooking"]);
    let takes = synth::generate(&c).unwrap();
    let specs = synth::plan(&c).unwrap();
    let l = Layout::bimacs();
    let cut = l.class_id("cut").unwrap() as i32;
    let hold = l.class_id("hold").unwrap() as i32;
    let mut checked = 0;
    for pair in specs.chunks(2) {
        assert_eq!((pair[0].hand, pair[1].hand), (Hand::Right, Hand::Left));
        let i = specs.iter().position(|s| s == &pair[0]).unwrap();
        let (r, lt) = (&takes[i], &takes[i + 1]);
        assert_eq!(r.skeletons.len(), lt.skeletons.len());
        let m = |p: [f64; 3]| [-p[0], p[1], p[2]];
        for f in (0..r.skeletons.len()).step_by(7) {
            let (a, b) = (&r.skeletons[f].positions, &lt.skeletons[f].positions);
            // Nose, Neck, MidHip mirror onto themselves; hips, eyes, ears swap sides.
            for (ja, jb) in [
                (0, 0),
                (1, 1),
                (5, 5),
                (6, 7),
                (7, 6),
                (8, 9),
                (9, 8),
                (10, 11),
                (11, 10),
            ] {
                assert!(
                    dist(m(xyz(&a[ja])), xyz(&b[jb])) < 1e-6,
                    "frame {f} joint {ja}"
                );
            }
            for (oa, ob) in r.objects[f].objects.iter().zip(&lt.objects[f].objects) {
                assert_eq!(oa.label, ob.label);
                assert!(dist(m(xyz(&oa.center)), xyz(&ob.center)) < 1e-6);
            }
        }
        // The dominant hand cuts, the other one holds the fruit: for the left-handed subject
        // the cutting shows in the left-hand sequence.
        let lefty = c.left_handed.contains(&pair[0].subject);
        let (dom, sup) = if lefty { (lt, r) } else { (r, lt) };
        assert!(label_ids(dom).contains(&cut), "{}", dom.name);
        assert!(!label_ids(sup).contains(&cut), "{}", sup.name);
        assert!(label_ids(sup).contains(&hold), "{}", sup.name);
        // Mirrored into the right-arm slots, both dominant arms work on the same side.
        let wrist_x = |t: &Take| {
            t.skeletons
                .iter()
                .map(|s| s.positions[4].x - s.positions[5].x)
                .sum::<f64>()
                / t.skeletons.len() as f64
        };
        assert!(
            wrist_x(dom) < 0.0 && wrist_x(sup) < 0.0,
            "{} {}",
            wrist_x(dom),
            wrist_x(sup)
        );
        checked += 1;
    }
    assert!(checked >= 6 && c.left_handed.iter().any(|s| *s <= c.subjects));
}

#[test]
fn bimacs_held_objects_move_with_the_wrist_and_hands_reach_their_objects() {
    let l = Layout::bimacs();
    let lift = l.class_id("lift").unwrap() as i32;
    let approach = l.class_id("approach").unwrap() as i32;
    let c = clean("bimacs");
    let mut lifts = 0;
    for t in synth::generate(&c).unwrap() {
        let labels = label_ids(&t);
        let wrist = |f: usize| xyz(&t.skeletons[f].positions[4]);
        let obj = |f: usize, name: &str| {
            t.objects[f]
                .objects
                .iter()
                .find(|o| o.label == name)
                .map(|o| xyz(&o.center))
        };
        for (cls, a, b) in runs(&labels) {
            if cls == approach {
                // The hand ends next to some object.
                let w = wrist(b - 1);
                let near = t.objects[b - 1]
                    .objects
                    .iter()
                    .map(|o| dist(w, xyz(&o.center)))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    near < 160.0,
                    "{}: approach ends {near} mm from any object",
                    t.name
                );
            }
            if cls != lift {
                continue;
            }
            let dw: Vec<f64> = (0..3).map(|k| wrist(b - 1)[k] - wrist(a)[k]).collect();
            assert!(
                dw[1] > 50.0,
                "{}: lift raises the wrist by {} mm",
                t.name,
                dw[1]
            );
            // Exactly one object is carried: it moves by the wrist's displacement.
            let carried: Vec<&String> = t.objects[a]
                .objects
                .iter()
                .filter(|o| {
                    let (Some(p0), Some(p1)) = (obj(a, &o.label), obj(b - 1, &o.label)) else {
                        return false;
                    };
                    (0..3).all(|k| ((p1[k] - p0[k]) - dw[k]).abs() < 1e-6)
                })
                .map(|o| &o.label)
                .collect();
            assert_eq!(
                carried.len(),
                1,
                "{} frames {a}..{b}: carried {carried:?}",
                t.name
            );
            lifts += 1;
        }
    }
    assert!(lifts > 20);
}

#[test]
fn h2o_corners_form_a_rigid_box_carried_by_the_hand() {
    let l = Layout::h2o();
    let c = only(&clean("h2o"), &["milk", "lotion"]);
    let pour = l.class_id("pour milk").unwrap() as i32;
    let mut rigid_checks = 0;
    for t in synth::generate(&c).unwrap() {
        assert_eq!(t.skeletons[1].header.stamp.to_nanos(), 33_333_333);
        let labels = label_ids(&t);
        for (f, o) in t.objects.iter().enumerate() {
            assert_eq!(o.objects.len(), 1);
            let ob = &o.objects[0];
            assert_eq!(ob.label, t.meta["task"]);
            assert_eq!(ob.corners.len(), 8);
            let k: Vec<[f64; 3]> = ob.corners.iter().map(xyz).collect();
            // Corner k sits at bits ((k>>2)&1, (k>>1)&1, k&1): edges from corner 0 along the
            // three bits are orthogonal and the far corner is their sum.
            let e = |i: usize| [k[i][0] - k[0][0], k[i][1] - k[0][1], k[i][2] - k[0][2]];
            let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
            let (ex, ey, ez) = (e(4), e(2), e(1));
            assert!(
                dot(ex, ey).abs() < 1e-9 && dot(ex, ez).abs() < 1e-9 && dot(ey, ez).abs() < 1e-9,
                "frame {f}"
            );
            let far = e(7);
            assert!((0..3).all(|i| (far[i] - ex[i] - ey[i] - ez[i]).abs() < 1e-9));
            let mean: Vec<f64> = (0..3)
                .map(|i| k.iter().map(|p| p[i]).sum::<f64>() / 8.0)
                .collect();
            assert!(dist([mean[0], mean[1], mean[2]], xyz(&ob.center)) < 1e-9);
            // Metres, in front of the camera.
            assert!(ob.center.z > 0.1 && ob.center.z < 1.0, "{:?}", ob.center);
        }
        // While the milk is poured, the pouring hand's wrist keeps its distance to every corner
        // (rigid grip) although the box turns.
        for (cls, a, b) in runs(&labels) {
            if cls != pour {
                continue;
            }
            let lefty = c
                .left_handed
                .contains(&t.subject.as_deref().unwrap()[8..].parse::<usize>().unwrap());
            let w = if lefty { 0 } else { 21 };
            let d = |f: usize, k: usize| {
                dist(
                    xyz(&t.skeletons[f].positions[w]),
                    xyz(&t.objects[f].objects[0].corners[k]),
                )
            };
            for f in a..b {
                for k in 0..8 {
                    assert!(
                        (d(f, k) - d(a, k)).abs() < 1e-6,
                        "{}: frame {f} corner {k}",
                        t.name
                    );
                }
            }
            let up = |f: usize| {
                let k = &t.objects[f].objects[0].corners;
                [k[2].x - k[0].x, k[2].y - k[0].y, k[2].z - k[0].z]
            };
            let (u0, u1) = (up(a), up((a + b) / 2));
            let cos = (u0[0] * u1[0] + u0[1] * u1[1] + u0[2] * u1[2])
                / (dist(u0, [0.0; 3]) * dist(u1, [0.0; 3]));
            assert!(
                cos < 0.5,
                "{}: the box does not tilt while pouring (cos {cos})",
                t.name
            );
            rigid_checks += 1;
        }
    }
    assert!(rigid_checks >= 2);
}

/// Per-segment wrist statistics: mean velocity and velocity spread per axis, wrist height.
fn motion_features(t: &Take, a: usize, b: usize, fps: f64) -> Vec<f64> {
    let p = |f: usize| {
        let s = &t.skeletons[f].positions;
        [s[4].x - s[5].x, s[4].y - s[5].y, s[4].z - s[5].z]
    };
    let n = (b - a - 1).max(1) as f64;
    let mut mean = [0.0; 3];
    let mut sq = [0.0; 3];
    for f in a..b - 1 {
        for k in 0..3 {
            let v = (p(f + 1)[k] - p(f)[k]) * fps;
            mean[k] += v / n;
            sq[k] += v * v / n;
        }
    }
    let mut out: Vec<f64> = mean.to_vec();
    out.extend((0..3).map(|k| (sq[k] - mean[k] * mean[k]).max(0.0).sqrt()));
    out.push((a..b).map(|f| p(f)[1]).sum::<f64>() / (b - a) as f64);
    out
}

#[test]
fn classes_differ_in_motion_but_a_frame_centroid_is_far_from_perfect() {
    let l = Layout::bimacs();
    // 1) Motion statistics of ground-truth segments separate the classes (noise-free
    //    sensors, default overlap): a segment-level centroid on them is mostly right.
    let c = clean("bimacs");
    let takes = synth::generate(&c).unwrap();
    let mut feats: Vec<(Split, usize, Vec<f64>)> = vec![];
    for t in &takes {
        for (cls, a, b) in runs(&label_ids(t)) {
            if b - a >= 4 {
                feats.push((
                    t.split.unwrap(),
                    cls as usize,
                    motion_features(t, a, b, l.fps),
                ));
            }
        }
    }
    let dim = feats[0].2.len();
    let train: Vec<&(Split, usize, Vec<f64>)> =
        feats.iter().filter(|f| f.0 == Split::Train).collect();
    let (mu, sd): (Vec<f64>, Vec<f64>) = (0..dim)
        .map(|k| {
            let m = train.iter().map(|f| f.2[k]).sum::<f64>() / train.len() as f64;
            let v = train.iter().map(|f| (f.2[k] - m).powi(2)).sum::<f64>() / train.len() as f64;
            (m, v.sqrt().max(1e-9))
        })
        .unzip();
    let z = |x: &[f64]| -> Vec<f32> { (0..dim).map(|k| ((x[k] - mu[k]) / sd[k]) as f32).collect() };
    let mut acc = baseline::CentroidAccumulator::new(l.num_classes(), dim);
    for f in &train {
        acc.add(&z(&f.2), &[f.1 as i64]).unwrap();
    }
    let seg_model = acc.finish().unwrap();
    let mut seg = baseline::Accuracy::default();
    for f in feats.iter().filter(|f| f.0 == Split::Test) {
        seg_model
            .score(&z(&f.2), &[f.1 as i64], &l.novel_classes, &mut seg)
            .unwrap();
    }
    assert!(
        seg.id.rate() > 0.75,
        "segment motion statistics: {:.3}",
        seg.id.rate()
    );

    // 2) At the default difficulty, the per-frame centroid on raw coordinates is far off.
    let report = baseline::evaluate_takes(&l, &synth::generate(&cfg("bimacs")).unwrap()).unwrap();
    assert!(report.test.id.total > 1000);
    assert!(report.test_id_accuracy < 0.6, "{report:?}");
    assert!(report.test_all_accuracy <= report.test_id_accuracy);
    // …but it learns something: better than always guessing one class.
    assert!(
        report.test_id_accuracy > 1.0 / l.known_classes().len() as f64,
        "{report:?}"
    );
    eprintln!(
        "segment-level motion centroid {:.3}; frame centroid test ID {:.3}, all {:.3}",
        seg.id.rate(),
        report.test_id_accuracy,
        report.test_all_accuracy
    );
}

#[test]
fn h2o_frame_centroid_is_far_from_perfect() {
    let l = Layout::h2o();
    let report = baseline::evaluate_takes(&l, &synth::generate(&cfg("h2o")).unwrap()).unwrap();
    assert!(report.test.id.total > 1000);
    assert!(report.test_id_accuracy < 0.6, "{report:?}");
    assert!(report.test_all_accuracy < report.test_id_accuracy);
    eprintln!(
        "h2o frame centroid test ID {:.3}, all {:.3}",
        report.test_id_accuracy, report.test_all_accuracy
    );
}

#[test]
fn yaml_config_overlays_layout_defaults_and_rejects_unknown_keys() {
    let yaml = |text: &str| load_str::<SynthConfig>(text, "synth.yaml", &[]);
    let c = yaml("layout: h2o\nseed: 3\n").unwrap();
    assert_eq!(c.seed, 3);
    assert_eq!(c.subjects, SynthConfig::for_layout("h2o").unwrap().subjects);
    assert_eq!(
        yaml("").unwrap(),
        SynthConfig::for_layout("bimacs").unwrap()
    );
    assert!(yaml("nosie_mm: [1, 2]\n").is_err());
    assert!(yaml("test_subject: 9\n").is_err());
    assert!(yaml("tasks: [juggling]\n").is_err());
    // The shipped config files parse and equal the documented defaults.
    for layout in ["bimacs", "h2o"] {
        let path = format!("{}/config/synth_{layout}.yaml", common::root().display());
        assert_eq!(
            load::<SynthConfig>(Some(Path::new(&path)), &[]).unwrap(),
            SynthConfig::for_layout(layout).unwrap(),
            "{path}"
        );
    }
}

#[test]
fn cli_set_overrides_the_config_and_names_unknown_keys() {
    let owas = |args: &[&str]| common::owas().arg("synth").args(args).output().unwrap();
    let config = format!("{}/config/synth_h2o.yaml", common::root().display());
    let o = owas(&[
        "--config",
        &config,
        "--seed",
        "5",
        "--set",
        "noise_mm=[2, 4]",
        "--set",
        "seed=11",
        "--print-config",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed = String::from_utf8_lossy(&o.stdout);
    let c = load_str::<SynthConfig>(&printed, "printed", &[]).unwrap();
    // `--set` comes after the shorthand `--seed`, so it wins; other keys stay the file's.
    let mut want = SynthConfig::for_layout("h2o").unwrap();
    want.seed = 11;
    want.noise_mm = [2.0, 4.0];
    assert_eq!(c, want);

    let o = owas(&[
        "--config",
        &config,
        "--set",
        "nosie_mm=[1, 2]",
        "--print-config",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("synth_h2o.yaml")
            && err.contains("--set nosie_mm")
            && err.contains("`nosie_mm`"),
        "{err}"
    );
}

#[test]
fn written_data_set_reads_back_and_gives_the_same_baseline() {
    let mut c = cfg("bimacs");
    c.subjects = 2;
    c.tasks = vec!["hammering".into()];
    let dir = tempfile::tempdir().unwrap();
    let synth_into = |dir: &Path| {
        common::owas()
            .args(["synth", "--layout", "bimacs", "--subjects", "2"])
            .args(["--takes-per-task", "1", "--tasks", "hammering", "--out"])
            .arg(dir)
            .output()
            .unwrap()
    };
    let o = synth_into(dir.path());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A second run into the same folder must not silently overwrite it.
    let again = synth_into(dir.path());
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    let takes = synth::generate(&c).unwrap();
    for t in &takes {
        let split = t.split.unwrap().as_str();
        let back =
            owas::bag::read_take(&dir.path().join(split).join(format!("{}.mcap", t.name))).unwrap();
        assert_eq!(&back, t);
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["takes"].as_array().unwrap().len(), takes.len());
    assert_eq!(manifest["layout"], "bimacs");
    let l = Layout::bimacs();
    assert_eq!(
        baseline::evaluate_dir(&l, dir.path()).unwrap(),
        baseline::evaluate_takes(&l, &takes).unwrap()
    );
}

#[test]
fn every_bimacs_novel_class_is_its_own_motion_but_not_trivially_told_apart() {
    // A small set: the tasks with novel actions and those with their nearest known classes
    // (hold, pour), 3 subjects, 2 recordings each.
    let mut c = only(
        &cfg("bimacs"),
        &[
            "pouring",
            "hard_drive",
            "free_hard_drive",
            "wiping",
            "cereals",
        ],
    );
    c.subjects = 3;
    c.takes_per_task = 2;
    let l = Layout::bimacs();
    let r = separation::evaluate_takes(&l, &synth::generate(&c).unwrap()).unwrap();
    assert_eq!(r.novel.len(), l.novel_classes.len(), "{r:?}");
    for n in &r.novel {
        eprintln!(
            "{}: nearest known {} {:.3} ({} vs {} windows)",
            n.novel, n.nearest_known, n.pairwise_accuracy, n.novel_windows, n.known_windows
        );
        assert!(n.novel_windows >= 4, "{n:?}");
        // Distinct in motion (well above chance), yet not a give-away.
        assert!(
            (0.6..=0.97).contains(&n.pairwise_accuracy),
            "{}: pairwise separation from {} is {:.3}",
            n.novel,
            n.nearest_known,
            n.pairwise_accuracy
        );
    }
}
