//! `owas eval`: the test split only, the Table I row, and the same numbers as a replay of the
//! same bags (one implementation).

mod common;

use std::path::{Path, PathBuf};

use common::{cut, tempdir};
use owas::bag;
use owas::data::synth;
use owas::data::Split;
use owas::metrics::TABLE_HEADER;
use owas::report;

/// Two test takes of the test subject (with the novel `drink`), one validation and one
/// training take of the other subject, as bags under `dir/data/<split>/`.
fn data(dir: &Path) -> (PathBuf, Vec<(Split, PathBuf)>) {
    let cfg = common::pouring(2);
    let root = dir.join("data");
    let takes = synth::plan(&cfg).unwrap().into_iter().map(|spec| {
        let mut t = synth::generate_take(&cfg, &spec).unwrap();
        cut(&mut t, 120);
        t
    });
    let out = common::write_split_bags(&root, takes);
    (root, out)
}

fn config(dir: &Path) -> PathBuf {
    let p = dir.join("rt.yaml");
    std::fs::write(
        &p,
        "layout: bimacs\npipeline:\n  window: 32\n  hop: 16\ncluster:\n  warmup: 8\n",
    )
    .unwrap();
    p
}

fn owas(args: &[&std::ffi::OsStr]) -> std::process::Output {
    common::owas().args(args).output().unwrap()
}

/// The tiny model of these tests, with a threshold that flags almost nothing.
fn tiny_model(dir: &Path) -> PathBuf {
    common::tiny_model(&dir.join("tiny_bimacs.safetensors"), "bimacs", Some(1e-6))
}

/// The arguments that point a command at the tiny model, the data and the config.
fn model_data_config<'a>(
    model: &'a Path,
    root: &'a Path,
    cfg: &'a Path,
) -> [&'a std::ffi::OsStr; 6] {
    [
        "--model".as_ref(),
        model.as_os_str(),
        "--data".as_ref(),
        root.as_os_str(),
        "--config".as_ref(),
        cfg.as_os_str(),
    ]
}

#[test]
fn eval_runs_the_protocol_on_the_test_split() {
    let dir = tempdir("protocol");
    let (root, bags) = data(&dir);
    let model = tiny_model(&dir);
    let cfg = config(&dir);
    let out = dir.join("eval");
    let mut args = vec!["eval".as_ref()];
    args.extend(model_data_config(&model, &root, &cfg));
    args.extend(["--out".as_ref(), out.as_os_str()]);
    let o = owas(&args);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let rep = report::read_json(&out.join("report.json")).unwrap();
    let tests: Vec<&PathBuf> = bags
        .iter()
        .filter(|(s, _)| *s == Split::Test)
        .map(|(_, p)| p)
        .collect();
    assert_eq!(tests.len(), 2);
    assert_eq!(rep.sequences.len(), tests.len(), "only the test split");
    assert!(rep
        .sequences
        .iter()
        .all(|s| s.split.as_deref() == Some("test")));
    let m = rep.metrics.clone().expect("metrics");
    // M = the model's novel classes (screw, drink, wipe), whatever occurs in the data.
    assert_eq!(m.clusters, 3);
    assert!(m.novel_frames > 0 && m.known_frames > 0, "{m:?}");
    // The bags name their task: both test takes record `pouring`, which has a novel step.
    let by = rep
        .id_recall_by_task
        .clone()
        .expect("the synthetic bags name their task");
    assert_eq!(by.with_novel.tasks, ["pouring"], "{by:?}");
    assert!(by.known_only.tasks.is_empty(), "{by:?}");
    assert_eq!(by.with_novel.known_frames, m.known_frames);
    let (a, b) = (by.with_novel.id_recall.unwrap(), m.id_recall.unwrap());
    assert!((a - b).abs() < 1e-9, "{a} against {b}");
    // The printed table is the report's row (the online protocol only: the model has no
    // offline threshold).
    assert!(
        stdout.contains(&format!("model | protocol | {TABLE_HEADER}")),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("tiny_bimacs | online | {} |", m.table_row())),
        "{stdout}"
    );
    assert!(rep.protocols.is_empty(), "{:?}", rep.protocols);
    assert!(out.join("report.md").exists() && out.join("plots/confusion.png").exists());
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("ID recall by task"), "{md}");

    // One implementation: a replay of the same bags gives the same metrics.
    let replay = |out: &Path, extra: &[&std::ffi::OsStr]| {
        let mut args: Vec<&std::ffi::OsStr> = vec!["replay".as_ref()];
        args.extend(tests.iter().map(|p| p.as_os_str()));
        args.extend([
            "--model".as_ref(),
            model.as_os_str(),
            "--config".as_ref(),
            cfg.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
            "--no-plots".as_ref(),
        ]);
        args.extend(extra);
        let o = owas(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        report::read_json(&out.join("report.json")).unwrap()
    };
    let r = replay(&dir.join("replay"), &[]);
    assert_eq!(r.metrics, rep.metrics);

    // --all takes every bag.
    let o = owas(&[
        "eval".as_ref(),
        "--model".as_ref(),
        model.as_os_str(),
        "--data".as_ref(),
        root.as_os_str(),
        "--config".as_ref(),
        cfg.as_os_str(),
        "--out".as_ref(),
        dir.join("all").as_os_str(),
        "--all".as_ref(),
        "--no-plots".as_ref(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let all = report::read_json(&dir.join("all/report.json")).unwrap();
    assert_eq!(all.sequences.len(), bags.len());

    // A feature budget of the larger take's frames keeps one take's features of the two:
    // the clustering metrics cover it, the others every frame.
    assert_eq!(m.feature_sequences, 2);
    let budget = rep
        .sequences
        .iter()
        .map(|s| s.labelled_frames)
        .max()
        .unwrap();
    let bout = dir.join("budget");
    let mut args = vec!["eval".as_ref()];
    args.extend(model_data_config(&model, &root, &cfg));
    let n = budget.to_string();
    args.extend([
        "--out".as_ref(),
        bout.as_os_str(),
        "--no-plots".as_ref(),
        "--feature-frames".as_ref(),
        n.as_ref(),
    ]);
    let o = owas(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let b = report::read_json(&bout.join("report.json")).unwrap();
    let bm = b.metrics.expect("metrics");
    assert_eq!((bm.sequences, bm.feature_sequences), (2, 1));
    assert_eq!(
        (bm.frames, bm.auroc, bm.acc_open, bm.f1_50),
        (m.frames, m.auroc, m.acc_open, m.f1_50)
    );
    let md = std::fs::read_to_string(bout.join("report.md")).unwrap();
    assert!(md.contains("cover the 1 of 2 sequences"), "{md}");
    // The replay of the same takes under the same budget samples the same take.
    let rb = replay(
        &dir.join("replay_budget"),
        &["--feature-frames".as_ref(), n.as_ref()],
    );
    assert_eq!(rb.metrics.as_ref(), Some(&bm));
}

#[test]
fn eval_without_test_bags_says_so() {
    let dir = tempdir("notest");
    let (root, _) = data(&dir);
    std::fs::remove_dir_all(root.join("test")).unwrap();
    let model = tiny_model(&dir);
    let o = owas(&[
        "eval".as_ref(),
        "--model".as_ref(),
        model.as_os_str(),
        "--data".as_ref(),
        root.as_os_str(),
        "--out".as_ref(),
        dir.join("out").as_os_str(),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("no test bags") && e.contains("--all"), "{e}");
}

#[test]
fn eval_goes_on_past_a_damaged_test_bag() {
    let dir = tempdir("damaged");
    let (root, bags) = data(&dir);
    let tests: Vec<PathBuf> = bags
        .iter()
        .filter(|(s, _)| *s == Split::Test)
        .map(|(_, p)| p.clone())
        .collect();
    assert_eq!(tests.len(), 2);
    // The first test bag, rewritten in small chunks and cut in the middle of one.
    let take = bag::read_take(&tests[0]).unwrap();
    let opts = bag::BagWriteOptions {
        chunk_size: 16 << 10,
        zstd: false,
    };
    bag::write_take_with(&tests[0], &take, &opts).unwrap();
    let bytes = std::fs::read(&tests[0]).unwrap();
    std::fs::write(&tests[0], &bytes[..bytes.len() / 2]).unwrap();
    let (salvaged, salvage) = bag::read_take_salvaged(&tests[0]).unwrap();
    assert!(salvage.is_damaged() && !salvaged.skeletons.is_empty());

    let model = tiny_model(&dir);
    let cfg = config(&dir);
    let out = dir.join("eval");
    let args = |extra: &'static str| -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = vec![
            "eval".into(),
            "--model".into(),
            model.clone().into(),
            "--data".into(),
            root.clone().into(),
            "--config".into(),
            cfg.clone().into(),
            "--out".into(),
            out.clone().into(),
            "--no-plots".into(),
        ];
        if !extra.is_empty() {
            v.push(extra.into());
        }
        v
    };
    let a = args("");
    let o = owas(&a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>());
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr
            .lines()
            .last()
            .unwrap_or_default()
            .contains("1 of 2 bags damaged"),
        "{stderr}"
    );
    let rep = report::read_json(&out.join("report.json")).unwrap();
    assert_eq!(rep.sequences.len(), 2);
    let damaged = rep
        .sequences
        .iter()
        .find(|q| {
            q.bag
                .ends_with(&*tests[0].file_name().unwrap().to_string_lossy())
        })
        .expect("the damaged bag is reported");
    assert_eq!(damaged.bag_status.status, bag::BagStatus::Salvaged);
    let n = salvaged.skeletons.len() + salvaged.objects.len() + salvaged.labels.len();
    assert_eq!(damaged.bag_status.messages_salvaged, n as u64);
    assert!(damaged.cut_short && damaged.labelled_frames > 0);
    assert_eq!(rep.totals.bags_ok, 1);
    assert!(rep.metrics.is_some());

    let a = args("--allow-damaged");
    let o = owas(&a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The take of `tests/session_parity.rs`, logged plainly and as a robot records it (log times
/// other than the stamps, file order shuffled): `owas eval` gives the same report.
#[test]
fn a_bag_logged_out_of_stamp_order_evaluates_as_the_plain_one() {
    let dir = tempdir("eval-skewed");
    let model = common::tiny_model(&dir.join("m.safetensors"), "bimacs", Some(1e-4));
    let cfg = config(&dir);
    let take = common::pouring_test_take(240);
    let report_of = |name: &str, skewed: bool| {
        let bag = dir.join(name).join("test/take.mcap");
        std::fs::create_dir_all(bag.parent().unwrap()).unwrap();
        if skewed {
            common::write_skewed(&bag, &take);
        } else {
            bag::write_take(&bag, &take).unwrap();
        }
        let out = dir.join(format!("eval-{name}"));
        let o = owas(&[
            "eval".as_ref(),
            "--model".as_ref(),
            model.as_os_str(),
            "--data".as_ref(),
            dir.join(name).as_os_str(),
            "--config".as_ref(),
            cfg.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
            "--no-plots".as_ref(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = std::fs::read_to_string(out.join("report.json")).unwrap();
        serde_json::from_str::<serde_json::Value>(&text).unwrap()
    };
    let plain = report_of("plain", false);
    let skewed = report_of("skewed", true);
    assert_eq!(plain["metrics"], skewed["metrics"]);
    assert_eq!(plain["confusion"], skewed["confusion"]);
    let (a, b) = (&plain["sequences"][0], &skewed["sequences"][0]);
    for key in [
        "frames",
        "labelled_frames",
        "flagged_frames",
        "segments",
        "action_messages",
        "acc_open",
        "rejects",
        "out_of_order_messages",
    ] {
        assert_eq!(a[key], b[key], "{key}");
    }
    assert!(a["frames"].as_u64().unwrap() > 200, "{a}");
}

#[test]
fn eval_reports_the_online_and_the_offline_protocol() {
    let dir = tempdir("protocols");
    let (root, _) = data(&dir);
    let model = tiny_model(&dir);
    // An offline threshold, as `owas calibrate` stores it.
    let mut loaded = owas::checkpoint::load(&model, &candle_core::Device::Cpu).unwrap();
    loaded.meta.offline_thresholds = vec![owas::openworld::NoveltyDetector {
        kind: owas::openworld::ScoreKind::MaxSoftmax,
        threshold: 2e-6,
    }];
    owas::checkpoint::save(&model, &loaded.model, &loaded.meta, &[]).unwrap();
    let cfg = config(&dir);
    let run = |out: &Path, protocol: &str| {
        let o = owas(&[
            "eval".as_ref(),
            "--model".as_ref(),
            model.as_os_str(),
            "--data".as_ref(),
            root.as_os_str(),
            "--config".as_ref(),
            cfg.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
            "--no-plots".as_ref(),
            "--protocol".as_ref(),
            protocol.as_ref(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (
            report::read_json(&out.join("report.json")).unwrap(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
        )
    };
    let (both, stdout) = run(&dir.join("both"), "both");
    let names: Vec<&str> = both.protocols.iter().map(|p| p.protocol.name()).collect();
    assert_eq!(names, ["online", "offline"]);
    let (on, off) = (&both.protocols[0], &both.protocols[1]);
    assert_eq!(
        on.metrics, both.metrics,
        "the report is the online protocol's"
    );
    assert_eq!(on.pipeline.window, 32);
    assert_eq!(off.pipeline.window, owas::stream::OFFLINE_WINDOW);
    assert_eq!(off.detector.threshold, 2e-6, "the offline threshold");
    let (mon, moff) = (on.metrics.as_ref().unwrap(), off.metrics.as_ref().unwrap());
    assert_eq!(
        (mon.frames, mon.novel_frames),
        (moff.frames, moff.novel_frames),
        "the same frames"
    );
    assert!(
        stdout.contains(&format!("| offline | {} |", moff.table_row())),
        "{stdout}"
    );
    let md = std::fs::read_to_string(dir.join("both/report.md")).unwrap();
    assert!(
        md.contains("| online |") && md.contains("| offline |"),
        "{md}"
    );

    // The offline protocol alone gives the same offline row.
    let (alone, _) = run(&dir.join("offline"), "offline");
    assert_eq!(alone.protocol, owas::config::Protocol::Offline);
    assert_eq!(alone.metrics, off.metrics);
}

/// `owas eval --table` trains the systems that have no model, evaluates each under both
/// protocols and writes Table I as markdown and JSON, the paper's rows beside it.
#[test]
fn table_trains_evaluates_and_writes_table_one() {
    let dir = common::tempdir("cli-table");
    let data = dir.join("data");
    common::write_split_bags(
        &data,
        owas::data::synth::generate(&common::cooking_and_pouring(3)).unwrap(),
    );
    let out = dir.join("table");
    let table = |extra: &[&str]| {
        common::owas()
            .arg("eval")
            .arg("--data")
            .arg(&data)
            .arg("--table")
            .arg(common::root().join("config/compare/stgcn_tpp.yaml"))
            .arg(common::root().join("config/train_bimacs_small.yaml"))
            .arg("--runs")
            .arg(dir.join("runs"))
            .args(["--train-set", "model.encoder_widths=[4,4,8]"])
            .args([
                "--train-set",
                "model.jpu_width=4",
                "--train-set",
                "model.teu_width=8",
            ])
            .args([
                "--train-set",
                "optim.epochs=1",
                "--train-set",
                "data.window=32",
            ])
            .args(["--train-set", "data.stride=32"])
            .args(["--set", "pipeline.window=32", "--set", "pipeline.hop=8"])
            .args(["--set", "pipeline.lookahead=0"])
            .arg("--out")
            .arg(&out)
            .args(extra)
            // Training configs name their calibration runtime relative to the checkout.
            .current_dir(common::root())
            .env("OWAS_LOG", "warn")
            .output()
            .unwrap()
    };
    let o = table(&[]);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("stgcn_tpp: training"), "{stdout}");
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    for row in [
        "| stgcn_tpp | stgcn | pgcn |",
        "| train_bimacs_small | pgcn | teu |",
    ] {
        assert_eq!(md.matches(row).count(), 2, "{row} once per protocol:\n{md}");
    }
    assert!(
        md.contains("| ST-GCN+TPP (paper) | 5.05 M | 74.16 |"),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        assert_eq!(r["trained"], true);
        assert!(r["params"].as_u64().unwrap() > 0);
        let system = r["system"].as_str().unwrap();
        assert!(out.join(system).join("report.json").is_file(), "{system}");
        for p in r["protocols"].as_array().unwrap() {
            let m = &p["metrics"];
            assert!(m["frames"].as_u64().unwrap() > 0, "{p}");
            assert!(m["f1_50"].as_f64().is_some(), "{p}");
        }
    }
    // A second run loads what the first trained.
    let o = table(&[]);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("stgcn_tpp: using"), "{stdout}");
    assert!(!stdout.contains("training"), "{stdout}");
}

#[test]
fn bench_replay_runs_each_corpus_multiple_in_its_own_eval() {
    let dir = tempdir("bench_replay");
    let (root, bags) = data(&dir);
    let model = tiny_model(&dir);
    let cfg = config(&dir);
    let json = dir.join("bench.json");
    let mut args = vec!["bench".as_ref(), "replay".as_ref()];
    args.extend(model_data_config(&model, &root, &cfg));
    args.extend([
        "--scales".as_ref(),
        "1".as_ref(),
        "3".as_ref(),
        "--jobs".as_ref(),
        "1".as_ref(),
        "2".as_ref(),
        "--json".as_ref(),
        json.as_os_str(),
    ]);
    let o = owas(&args);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("| ×3 |"), "{stdout}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let all_runs = j["owas"]["runs"].as_array().unwrap();
    // Each scale at 1 and at 2 threads, scale by scale; both count the same work.
    assert_eq!(all_runs.len(), 4);
    let jobs: Vec<u64> = all_runs
        .iter()
        .map(|r| r["jobs"].as_u64().unwrap())
        .collect();
    assert_eq!(jobs, [1, 2, 1, 2]);
    for pair in all_runs.chunks(2) {
        for key in ["scale", "bags", "frames", "windows"] {
            assert_eq!(pair[0][key], pair[1][key], "{key}");
        }
    }
    let runs: Vec<&serde_json::Value> = all_runs.iter().step_by(2).collect();
    let test_bags = bags.iter().filter(|(s, _)| *s == Split::Test).count() as u64;
    assert_eq!(runs[0]["bags"].as_u64(), Some(test_bags));
    assert_eq!(runs[1]["bags"].as_u64(), Some(3 * test_bags));
    let f1 = runs[0]["frames"].as_u64().unwrap();
    assert!(f1 > 0);
    // The copies are the same takes again: three times the frames and the windows.
    assert_eq!(runs[1]["frames"].as_u64(), Some(3 * f1));
    assert_eq!(
        runs[1]["windows"].as_u64(),
        Some(3 * runs[0]["windows"].as_u64().unwrap())
    );
    // hop 16 in this config: at least one window per 16 frames.
    assert!(runs[0]["windows"].as_u64().unwrap() * 16 >= f1);
    for r in all_runs {
        assert!(r["peak_rss_mb"].as_f64().unwrap() > 1.0, "{r}");
        assert!(r["wall_s"].as_f64().unwrap() > 0.0);
    }
    assert!(j["pytorch"].as_array().unwrap().is_empty());
}

#[test]
fn bench_replay_refuses_a_zero_multiple() {
    let dir = tempdir("bench_replay_zero");
    let (root, _) = data(&dir);
    let o = owas(&[
        "bench".as_ref(),
        "replay".as_ref(),
        "--data".as_ref(),
        root.as_os_str(),
        "--scales".as_ref(),
        "0".as_ref(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--scales"), "{err}");
}
