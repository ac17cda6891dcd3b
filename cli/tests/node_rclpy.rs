//! The owas node against real ROS 2 Jazzy (rclpy, Fast DDS): an rclpy publisher sends a
//! synthetic bag's skeleton and objects messages, rclpy echoes `/owas/actions`,
//! `/owas/segments`, `/owas/markers` and `/diagnostics`, and the decisions must be identical,
//! frame by frame, to `owas replay` on the same bag (node-versus-replay parity). The node is
//! stopped with SIGTERM and must exit cleanly.
//!
//! Speaks DDS, so it runs only inside a loopback-only network namespace
//! (`scripts/ci_ros.sh`); outside one it refuses, failing when `OWAS_REQUIRE_DDS=1` and
//! otherwise reporting the skip. It needs the rclpy venv of `scripts/ros_venv.sh`
//! (`OWAS_ROS_VENV`, default `/work/venvs/ros`).

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use owas::bag::{self, BagReader, Decoded};
use owas::data::synth;
use owas::msg::FrameAction;

/// `None` (with the reason printed) when the test must not run here.
fn dds_allowed() -> Option<PathBuf> {
    let required = std::env::var("OWAS_REQUIRE_DDS").is_ok_and(|v| v == "1");
    let refuse = |why: &str| {
        if required {
            panic!("{why}");
        }
        eprintln!("skipped: {why} (run scripts/ci_ros.sh)");
        None
    };
    if !owas::ros::in_loopback_namespace() {
        return refuse("not inside a loopback-only network namespace");
    }
    let venv =
        PathBuf::from(std::env::var("OWAS_ROS_VENV").unwrap_or_else(|_| "/work/venvs/ros".into()));
    if !venv.join("bin/python").exists() {
        return refuse("no rclpy venv (scripts/ros_venv.sh)");
    }
    Some(venv)
}

/// The DDS domain of test number `k`: `ROS_DOMAIN_ID` (default 77) plus `k`. The tests of this
/// file run in parallel and use the same node and topic names, so each gets its own domain
/// (still inside the loopback-only namespace).
fn test_domain(k: u16) -> u16 {
    let base: u16 = std::env::var("ROS_DOMAIN_ID")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&d| d != 0)
        .unwrap_or(77);
    base + k
}

/// One synthetic take cut to `frames` frames.
fn synth_take(frames: usize) -> owas::take::Take {
    let cfg = common::pouring(1);
    let spec = &synth::plan(&cfg).unwrap()[0];
    let mut t = synth::generate_take(&cfg, spec).unwrap();
    t.skeletons.truncate(frames);
    let last = t.skeletons.last().unwrap().header.stamp;
    t.objects.retain(|o| o.header.stamp <= last);
    t.labels.retain(|l| l.stamp <= last);
    t
}

/// One synthetic take cut to `frames` frames, as a bag.
fn synth_bag(dir: &Path, frames: usize) -> PathBuf {
    let p = dir.join("take.mcap");
    bag::write_take(&p, &synth_take(frames)).unwrap();
    p
}

fn write_config(dir: &Path, threshold: f32, domain: u16) -> PathBuf {
    write_config_with(dir, "node.yaml", threshold, domain, "")
}

/// A runtime config named `name`, with `node_extra` (indented YAML) added to its node section.
fn write_config_with(
    dir: &Path,
    name: &str,
    threshold: f32,
    domain: u16,
    node_extra: &str,
) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!(
            "frame_id: camera\n\
             pipeline: {{window: 32, hop: 4}}\n\
             novelty: {{threshold: {threshold}}}\n\
             node:\n  \
               name: owas_test\n  \
               domain_id: {domain}\n  \
               input_qos: {{reliability: reliable, depth: 100}}\n  \
               stream_gap_s: 1.0\n  \
               diagnostics_period_s: 0.5\n{node_extra}"
        ),
    )
    .unwrap();
    p
}

/// `owas replay` on the bag; returns its decisions and the number of closed segments.
fn replay(dir: &Path, cfg: &Path, model: &Path, bag_path: &Path) -> (Vec<FrameAction>, usize) {
    let out = dir.join(format!(
        "replay-{}",
        cfg.file_stem().unwrap().to_string_lossy()
    ));
    let st = common::owas()
        .args(["replay", "--no-plots", "-c"])
        .arg(cfg)
        .arg("-m")
        .arg(model)
        .arg("-o")
        .arg(&out)
        .arg(bag_path)
        .status()
        .unwrap();
    assert!(st.success(), "owas replay failed");
    let mut frames = Vec::new();
    let mut segments = 0;
    for m in BagReader::open(&out.join("take.mcap")).unwrap() {
        match m.unwrap().msg {
            Decoded::Actions(a) => frames.extend(a.frames),
            Decoded::Segment(_) => segments += 1,
            _ => {}
        }
    }
    (frames, segments)
}

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn echo(venv: &Path, dir: &Path, topic: &str, ty: &str, extra: &[&str], domain: u16) -> Kill {
    let tag = topic.trim_start_matches('/').replace('/', "_");
    let child = Command::new(venv.join("bin/python"))
        .arg(common::root().join("tests/ros/echo.py"))
        .arg(topic)
        .args(["--type", ty, "--timeout", "90", "--jsonl"])
        .arg(dir.join(format!("{tag}.jsonl")))
        .args(extra)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .stdout(std::fs::File::create(dir.join(format!("{tag}.yaml"))).unwrap())
        .spawn()
        .unwrap();
    Kill(child)
}

fn wait_exit(c: &mut Kill, timeout: Duration) -> Option<std::process::ExitStatus> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if let Some(s) = c.0.try_wait().unwrap() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

/// Sends `bag`'s skeleton and objects messages from rclpy at 60 fps once each of `topics` has
/// a publisher and a subscriber (30 s at most); fails the test if the publisher fails.
fn publish_at_60fps(venv: &Path, bag: &Path, domain: u16, topics: &[&str]) {
    let mut cmd = Command::new(venv.join("bin/python"));
    cmd.arg(common::root().join("tests/ros/publish_bag.py"))
        .arg(bag)
        .args(["--fps", "60", "--wait", "30"])
        .env("ROS_DOMAIN_ID", domain.to_string());
    for t in topics {
        cmd.args(["--wait-topic", t]);
    }
    let st = status_within(&mut cmd, "publish_bag.py", SCRIPT_LIMIT);
    assert!(st.success(), "publisher failed");
}

/// How long a harness script (publisher, parameter client, `ros2 param`) may take.
const SCRIPT_LIMIT: Duration = Duration::from_secs(120);

/// Runs a harness script to its end, its output going to the test's; past `limit` the script
/// is killed and the test fails. A script stuck in its middleware's shutdown must fail this
/// test, not stall the whole suite.
fn status_within(cmd: &mut Command, what: &str, limit: Duration) -> ExitStatus {
    let mut child = Kill(cmd.spawn().unwrap());
    wait_exit(&mut child, limit).unwrap_or_else(|| panic!("{what} still running after {limit:?}"))
}

/// As [`status_within`], with the script's stdout and stderr captured.
fn output_within(cmd: &mut Command, what: &str, limit: Duration) -> Output {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = r.read_to_end(&mut v);
            v
        })
    };
    let stdout = drain(Box::new(child.stdout.take().unwrap()));
    let stderr = drain(Box::new(child.stderr.take().unwrap()));
    let mut child = Kill(child);
    let status = wait_exit(&mut child, limit)
        .unwrap_or_else(|| panic!("{what} still running after {limit:?}"));
    Output {
        status,
        stdout: stdout.join().unwrap(),
        stderr: stderr.join().unwrap(),
    }
}

fn jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn frame_of(v: &serde_json::Value) -> FrameAction {
    FrameAction {
        stamp: owas::msg::Time {
            sec: v["stamp"]["sec"].as_i64().unwrap() as i32,
            nanosec: v["stamp"]["nanosec"].as_u64().unwrap() as u32,
        },
        label_id: v["label_id"].as_i64().unwrap() as i32,
        label_name: v["label_name"].as_str().unwrap().to_string(),
        novel: v["novel"].as_bool().unwrap(),
        // rclpy widens float32 to a double holding the same value: the cast is exact.
        novelty_score: v["novelty_score"].as_f64().unwrap() as f32,
        known_confidence: v["known_confidence"].as_f64().unwrap() as f32,
        pseudo_class: v["pseudo_class"].as_i64().unwrap() as i32,
    }
}

/// Starts `owas node` on `cfg` and `model` with `extra` arguments, its stderr in `log`;
/// `filter` is its `OWAS_LOG` (`None`: the default filter).
fn start_node(cfg: &Path, model: &Path, extra: &[&str], log: &Path, filter: Option<&str>) -> Kill {
    let mut cmd = common::owas();
    cmd.args(["node", "--config"])
        .arg(cfg)
        .arg("--model")
        .arg(model)
        .args(extra)
        .stderr(std::fs::File::create(log).unwrap());
    match filter {
        Some(f) => cmd.env("OWAS_LOG", f),
        None => cmd.env_remove("OWAS_LOG"),
    };
    Kill(cmd.spawn().unwrap())
}

/// Stops a node with SIGTERM, as a service manager would, and checks that it exits cleanly.
fn stop_node(node: &mut Kill, log: impl Fn() -> String) {
    assert!(Command::new("kill")
        .args(["-TERM", &node.0.id().to_string()])
        .status()
        .unwrap()
        .success());
    let st = wait_exit(node, Duration::from_secs(20)).expect("node did not stop on SIGTERM");
    assert!(st.success(), "node exit status {st:?}:\n{}", log());
}

/// The key-value pairs of the first status of a diagnostics message as rclpy echoed it.
fn status_values(msg: &serde_json::Value) -> std::collections::BTreeMap<String, String> {
    msg["status"][0]["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|kv| {
            (
                kv["key"].as_str().unwrap().to_string(),
                kv["value"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// Every frame of the `/owas/actions` messages an echo wrote to `path`.
fn echoed_frames(path: &Path) -> Vec<FrameAction> {
    jsonl(path)
        .iter()
        .flat_map(|m| {
            m["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(frame_of)
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn rclpy_publisher_to_node_matches_replay() {
    let Some(venv) = dds_allowed() else { return };
    let domain = test_domain(0);
    let dir = common::tempdir("node-rclpy");
    // A random-weight model without a threshold: the configs give one.
    let model = common::tiny_model(&dir.join("model.safetensors"), "bimacs", None);
    let bag_path = synth_bag(&dir, 90);

    // A threshold at the median novelty of this model on this bag, so that both known and
    // novel decisions are compared.
    let probe = write_config(&dir, 0.5, domain);
    let (probe_frames, _) = replay(&dir, &probe, &model, &bag_path);
    let mut scores: Vec<f32> = probe_frames.iter().map(|f| f.novelty_score).collect();
    scores.sort_by(f32::total_cmp);
    let median = scores[scores.len() / 2];
    let cfg = write_config(&dir, median, domain);
    let (expected, expected_segments) = replay(&dir, &cfg, &model, &bag_path);
    assert!(expected.len() >= 80, "{} frames replayed", expected.len());
    assert!(expected.iter().any(|f| f.novel) && expected.iter().any(|f| !f.novel));

    let n = expected.len().to_string();
    let mut actions = echo(
        &venv,
        &dir,
        "/owas/actions",
        "owas_msgs/msg/ActionSegmentation",
        &["--frames", &n],
        domain,
    );
    let mut markers = echo(
        &venv,
        &dir,
        "/owas/markers",
        "visualization_msgs/msg/MarkerArray",
        &["--count", "1", "--quiet"],
        domain,
    );
    let _segments = echo(
        &venv,
        &dir,
        "/owas/segments",
        "owas_msgs/msg/ActionSegment",
        &["--quiet"],
        domain,
    );
    let _diagnostics = echo(
        &venv,
        &dir,
        "/diagnostics",
        "diagnostic_msgs/msg/DiagnosticArray",
        &["--quiet"],
        domain,
    );
    let mut node = start_node(&cfg, &model, &[], &dir.join("node.log"), Some("info"));
    publish_at_60fps(
        &venv,
        &bag_path,
        domain,
        &[
            "/owas/actions",
            "/owas/markers",
            "/owas/segments",
            "/diagnostics",
        ],
    );

    // The last frames are decided when the stream ends: no input for stream_gap_s.
    let st =
        wait_exit(&mut actions, Duration::from_secs(60)).expect("echo of /owas/actions timed out");
    let node_log_text = || std::fs::read_to_string(dir.join("node.log")).unwrap_or_default();
    assert!(
        st.success(),
        "echo did not get all frames; node log:\n{}",
        node_log_text()
    );
    assert!(wait_exit(&mut markers, Duration::from_secs(10)).is_some_and(|s| s.success()));
    // Let a diagnostics period pass, then stop the node as a service manager would.
    std::thread::sleep(Duration::from_millis(800));
    stop_node(&mut node, node_log_text);
    std::thread::sleep(Duration::from_millis(500));

    let got = echoed_frames(&dir.join("owas_actions.jsonl"));
    assert_eq!(got.len(), expected.len());
    for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
        assert_eq!(g, e, "frame {i} differs");
    }
    let msgs = jsonl(&dir.join("owas_actions.jsonl"));
    assert!(msgs.iter().all(|m| m["header"]["frame_id"] == "camera"));
    let yaml = std::fs::read_to_string(dir.join("owas_actions.yaml")).unwrap();
    assert!(yaml.contains("frames:\n- stamp:\n    sec: ") && yaml.contains("\n---\n"));

    // Segments: as many as the replay closed.
    let segs = jsonl(&dir.join("owas_segments.jsonl"));
    assert_eq!(segs.len(), expected_segments);
    // Markers: joint spheres over the skeleton and a text label.
    let mk = jsonl(&dir.join("owas_markers.jsonl"));
    let m = &mk[0]["markers"];
    assert_eq!(m[0]["type"], 7);
    assert_eq!(m[0]["points"].as_array().unwrap().len(), 12);
    assert_eq!(m[1]["type"], 9);
    assert!(m[1]["text"].as_str().unwrap().contains("novelty"));
    // Diagnostics: decoded by rclpy, with the counters of the run.
    let diags = jsonl(&dir.join("diagnostics.jsonl"));
    let last = diags.last().expect("no diagnostics received");
    let values = status_values(last);
    assert_eq!(values["frames_decided"], n);
    assert_eq!(values["frames_skipped_backpressure"], "0");
    assert!(values["input_rate_hz"].parse::<f64>().unwrap() > 0.0);
    assert!(values.contains_key("input.wrong_joint_count"));
    let log = node_log_text();
    assert!(log.contains("owas node stopped"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// rclpy's parameter client (what `ros2 param list/get/describe/set` use) against the node:
/// every key is listed with its type and description, values given with `--ros-args -p` and
/// `--params-file` are in effect, a live set changes the decisions of the frames that follow,
/// and sets that cannot apply are refused with a reason and counted in `/diagnostics`.
#[test]
fn rclpy_parameter_client_lists_gets_and_sets() {
    let Some(venv) = dds_allowed() else { return };
    let domain = test_domain(1);
    let dir = common::tempdir("node-rclpy-params");
    let model = common::tiny_model(&dir.join("model.safetensors"), "bimacs", None);
    let bag_path = synth_bag(&dir, 60);
    // Threshold 2: the max-softmax score never exceeds 1, so without the live set below no
    // frame would be novel.
    let cfg = write_config(&dir, 2.0, domain);
    let params_file = dir.join("params.yaml");
    std::fs::write(
        &params_file,
        "/**:\n  ros__parameters:\n    node:\n      stream_gap_s: 1.5\n\
         /owas_test:\n  ros__parameters:\n    pipeline:\n      smoothing:\n        novel_exit: 3\n",
    )
    .unwrap();

    // The node's own log lines arrive on /rosout too.
    let _rosout = echo(
        &venv,
        &dir,
        "/rosout",
        "rcl_interfaces/msg/Log",
        &["--quiet"],
        domain,
    );
    let params_arg = params_file.to_string_lossy().to_string();
    // The default filter: owas at info, its dependencies at warn.
    let mut node = start_node(
        &cfg,
        &model,
        &[
            "--ros-args",
            "-p",
            "pipeline.smoothing.min_frames:=2",
            "--params-file",
            &params_arg,
        ],
        &dir.join("node.log"),
        None,
    );
    let node_log_text = || std::fs::read_to_string(dir.join("node.log")).unwrap_or_default();
    let out = output_within(
        Command::new(venv.join("bin/python"))
            .arg(common::root().join("tests/ros/params.py"))
            .arg("/owas_test")
            .args(["--timeout", "40"])
            .args(["--set", "novelty.threshold=-1.0"])
            .args(["--set", "pipeline.window=60"])
            .args(["--set", "pipeline.smoothing.novel_enter=0"])
            .args(["--set", "node.backpressure.policy=drop_oldest"])
            .args(["--set", "use_sim_time=true"])
            .env("ROS_DOMAIN_ID", domain.to_string()),
        "params.py",
        SCRIPT_LIMIT,
    );
    assert!(
        out.status.success(),
        "parameter client failed: {}\nnode log:\n{}",
        String::from_utf8_lossy(&out.stderr),
        node_log_text()
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = r["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap())
        .collect();
    for n in [
        "pipeline.window",
        "pipeline.smoothing.min_frames",
        "novelty.threshold",
        "novelty.score",
        "cluster.m",
        "node.backpressure.policy",
        "node.topics.actions",
        "use_sim_time",
    ] {
        assert!(names.contains(&n), "{n} not listed: {names:?}");
    }
    let v = &r["values"];
    assert_eq!(v["pipeline.window"], 32);
    assert_eq!(v["pipeline.smoothing.min_frames"], 2, "-p not applied");
    assert_eq!(
        v["pipeline.smoothing.novel_exit"], 3,
        "--params-file not applied"
    );
    assert_eq!(v["node.stream_gap_s"], 1.5, "--params-file /** not applied");
    assert_eq!(v["novelty.threshold"], 2.0);
    assert_eq!(v["node.name"], "owas_test");
    let d = &r["descriptors"];
    assert_eq!(d["pipeline.window"]["read_only"], true);
    assert_eq!(d["pipeline.window"]["type"], 2);
    assert_eq!(d["novelty.threshold"]["read_only"], false);
    assert_eq!(d["novelty.threshold"]["type"], 3);
    for n in &names {
        let text = d[n]["description"].as_str().unwrap();
        assert!(
            !text.is_empty() && !text.contains("not implemented"),
            "{n}: {text}"
        );
    }
    let sets = r["sets"].as_array().unwrap();
    let ok: Vec<bool> = sets
        .iter()
        .map(|s| s["successful"].as_bool().unwrap())
        .collect();
    assert_eq!(ok, [true, false, false, true, true], "{sets:?}");
    assert!(
        sets[1]["reason"].as_str().unwrap().contains("restart"),
        "{sets:?}"
    );
    assert!(
        sets[2]["reason"].as_str().unwrap().contains(">= 1"),
        "{sets:?}"
    );
    let after = &r["after"];
    assert_eq!(after["novelty.threshold"], -1.0);
    assert_eq!(after["pipeline.window"], 32);
    assert_eq!(after["pipeline.smoothing.novel_enter"], 1);
    assert_eq!(after["node.backpressure.policy"], "drop_oldest");
    assert_eq!(after["use_sim_time"], true);

    // Under use_sim_time the node's own messages carry /clock's time.
    let _clock = Kill(
        Command::new(venv.join("bin/python"))
            .arg(common::root().join("tests/ros/clock.py"))
            .args(["4242", "--for", "60"])
            .env("ROS_DOMAIN_ID", domain.to_string())
            .spawn()
            .unwrap(),
    );

    // The live threshold decides the frames published from now on: every one is novel.
    let n = "60";
    let mut actions = echo(
        &venv,
        &dir,
        "/owas/actions",
        "owas_msgs/msg/ActionSegmentation",
        &["--frames", n],
        domain,
    );
    let _diagnostics = echo(
        &venv,
        &dir,
        "/diagnostics",
        "diagnostic_msgs/msg/DiagnosticArray",
        &["--quiet"],
        domain,
    );
    publish_at_60fps(&venv, &bag_path, domain, &["/owas/actions", "/diagnostics"]);
    let st =
        wait_exit(&mut actions, Duration::from_secs(60)).expect("echo of /owas/actions timed out");
    assert!(
        st.success(),
        "echo did not get all frames:\n{}",
        node_log_text()
    );
    std::thread::sleep(Duration::from_millis(800));
    stop_node(&mut node, node_log_text);
    std::thread::sleep(Duration::from_millis(500));

    let frames = echoed_frames(&dir.join("owas_actions.jsonl"));
    assert_eq!(frames.len(), 60);
    assert!(
        frames.iter().all(|f| f.novel),
        "the live threshold was not applied"
    );
    let diags = jsonl(&dir.join("diagnostics.jsonl"));
    let last = diags.last().expect("no diagnostics received");
    let values = status_values(last);
    let kv = |k: &str| values.get(k).cloned();
    assert_eq!(kv("parameter_sets_refused").as_deref(), Some("2"));
    assert_eq!(kv("parameter_sets_applied").as_deref(), Some("3"));
    assert_eq!(
        last["header"]["stamp"]["sec"], 4242,
        "diagnostics not on /clock"
    );
    let log = node_log_text();
    assert!(log.contains("parameter set refused"), "{log}");
    assert!(
        !log.contains("\u{1b}["),
        "colour codes in a log that is not a terminal"
    );
    assert!(
        log.contains("owas node running") && log.contains("owas node stopped"),
        "{log}"
    );
    for noise in ["ros2_client", "Message size", "[rosout]"] {
        assert!(!log.contains(noise), "`{noise}` in the default log:\n{log}");
    }
    let rosout = jsonl(&dir.join("rosout.jsonl"));
    let refused: Vec<&serde_json::Value> = rosout
        .iter()
        .filter(|m| m["name"] == "owas_test" && m["level"] == 30)
        .filter(|m| m["msg"].as_str().unwrap().contains("parameter set refused"))
        .collect();
    assert_eq!(refused.len(), 2, "/rosout: {rosout:?}");
    assert!(rosout
        .iter()
        .any(|m| m["level"] == 20 && m["msg"].as_str().unwrap().contains("parameter set")));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The real `ros2 param` command line (ros2cli Jazzy over the rclpy wheels) against the node,
/// and `ros2 param dump` fed back through `--ros-args --params-file`: a restarted node comes
/// up with the values the running one had.
#[test]
fn ros2_param_cli_sets_and_dump_restarts_the_node_as_it_was() {
    let Some(venv) = dds_allowed() else { return };
    let ros2 = venv.join("bin/ros2");
    if !ros2.exists() {
        eprintln!("skipped: no ros2 command line in the venv (scripts/ros_venv.sh installs it from the shared tools)");
        return;
    }
    let domain = test_domain(2);
    let dir = common::tempdir("node-ros2cli");
    let model = common::tiny_model(&dir.join("model.safetensors"), "bimacs", None);
    let cfg = write_config(&dir, 0.5, domain);
    let start = |extra: &[&str], log: &str| start_node(&cfg, &model, extra, &dir.join(log), None);
    let ros2_cmd = |args: &[&str]| -> String {
        let out = output_within(
            Command::new(&ros2)
                .args(["param"])
                .args(args)
                .arg("--no-daemon")
                .env("ROS_DOMAIN_ID", domain.to_string()),
            "ros2 param",
            SCRIPT_LIMIT,
        );
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    };
    // `ros2 param` gives up quickly when the node is not discovered yet: retry until it is.
    let until_listed = || {
        let end = Instant::now() + Duration::from_secs(40);
        loop {
            let text = ros2_cmd(&["list", "/owas_test"]);
            if text.contains("novelty.threshold") || Instant::now() > end {
                return text;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    };
    let log = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();

    let mut node = start(&[], "node1.log");
    let list = until_listed();
    assert!(
        list.contains("pipeline.smoothing.novel_enter") && list.contains("use_sim_time"),
        "{list}"
    );
    let set = ros2_cmd(&["set", "/owas_test", "novelty.threshold", "0.25"]);
    assert!(set.contains("Set parameter successful"), "{set}");
    let set = ros2_cmd(&["set", "/owas_test", "pipeline.smoothing.min_frames", "5"]);
    assert!(set.contains("Set parameter successful"), "{set}");
    let refused = ros2_cmd(&["set", "/owas_test", "pipeline.window", "16"]);
    assert!(
        refused.contains("Setting parameter failed") && refused.contains("restart"),
        "{refused}"
    );
    let described = ros2_cmd(&["describe", "/owas_test", "pipeline.hop"]);
    assert!(
        described.contains("Type: integer") && described.contains("Read only: true"),
        "{described}"
    );
    let dump = ros2_cmd(&["dump", "/owas_test"]);
    assert!(dump.contains("ros__parameters"), "{dump}");
    let dump_file = dir.join("dump.yaml");
    std::fs::write(&dump_file, &dump).unwrap();
    stop_node(&mut node, || log("node1.log"));

    let dump_arg = dump_file.to_string_lossy().to_string();
    let mut node = start(&["--ros-args", "--params-file", &dump_arg], "node2.log");
    assert!(until_listed().contains("novelty.threshold"));
    let got = ros2_cmd(&["get", "/owas_test", "novelty.threshold"]);
    assert!(got.contains("0.25"), "{got}");
    let got = ros2_cmd(&["get", "/owas_test", "pipeline.smoothing.min_frames"]);
    assert!(got.contains("Integer value is: 5"), "{got}");
    stop_node(&mut node, || log("node2.log"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// What the node sees of a take sent by a tracker: with `metres` each joint coordinate
/// through metres and back (`x · 0.001 · 1000`, as the publisher and the node compute it),
/// with `mid_hip_from_hips` the layout's MidHip as the mean of the hips (a tracker without a
/// mid-hip joint, such as the Azure Kinect). Objects' centres go through metres when they are
/// sent as poses.
fn as_tracker_sends(
    take: &owas::take::Take,
    metres: bool,
    mid_hip_from_hips: bool,
    poses: bool,
) -> owas::take::Take {
    let m = |v: f64| v * 0.001 * 1000.0;
    let through = |p: &owas::msg::Point| owas::msg::Point {
        x: m(p.x),
        y: m(p.y),
        z: m(p.z),
    };
    let mut t = take.clone();
    for s in &mut t.skeletons {
        if metres {
            for p in &mut s.positions {
                *p = through(p);
            }
        }
        if mid_hip_from_hips {
            let at = |n: &str| s.joint_names.iter().position(|j| j == n).unwrap();
            let (mid, r, l) = (at("MidHip"), at("RHip"), at("LHip"));
            if s.confidence[r] > 0.0 && s.confidence[l] > 0.0 {
                let (pl, pr) = (s.positions[l], s.positions[r]);
                // The node's mean: 0 + left/2 + right/2 (the map lists HIP_LEFT first).
                s.positions[mid] = owas::msg::Point {
                    x: 0.0 + pl.x / 2.0 + pr.x / 2.0,
                    y: 0.0 + pl.y / 2.0 + pr.y / 2.0,
                    z: 0.0 + pl.z / 2.0 + pr.z / 2.0,
                };
                s.confidence[mid] = 1.0;
            } else {
                s.confidence[mid] = 0.0;
            }
        }
    }
    if poses {
        for o in t.objects.iter_mut().flat_map(|o| o.objects.iter_mut()) {
            o.center = through(&o.center);
        }
    }
    t
}

/// Skeletons as a body tracker publishes them (TF frames per joint with OpenPose names, or an
/// Azure Kinect body-tracking MarkerArray), objects as a PoseArray, with a second person
/// farther away: the node follows the nearest body and decides every frame exactly as `owas
/// replay` decides the same frames sent as owas_msgs, and reports the body in `/diagnostics`.
#[test]
fn tracker_sources_decide_as_the_same_frames_in_owas_msgs() {
    let Some(venv) = dds_allowed() else { return };
    let domain = test_domain(3);
    let dir = common::tempdir("node-rclpy-sources");
    let model = common::tiny_model(&dir.join("model.safetensors"), "bimacs", None);
    let take = synth_take(60);
    let bag_path = dir.join("take.mcap");
    bag::write_take(&bag_path, &take).unwrap();
    let joints = owas::layout::BIMACS_JOINTS.join(",");
    let labels = owas::layout::BIMACS_OBJECTS.join(",");
    let maps = common::root().join("config/joint_maps");

    let cases = [
        (
            "tf",
            "  sources:\n    skeleton: {format: tf, joint_map: openpose_body25, tf_parent_frame: camera}\n    objects:\n      format: pose_array\n      labels: [LABELS]\n",
            maps.join("openpose_body25.yaml"),
            (true, false, true),
        ),
        (
            "markers",
            "  sources:\n    skeleton: {format: markers, joint_map: azure_kinect, body: nearest}\n",
            maps.join("azure_kinect.yaml"),
            (true, true, false),
        ),
        // owas_msgs/Skeleton in the Azure Kinect's joint names (in the layout's unit).
        (
            "named",
            "  sources:\n    skeleton: {format: owas, joint_map: azure_kinect}\n",
            maps.join("azure_kinect.yaml"),
            (false, true, false),
        ),
    ];
    for (k, (form, extra, map, (metres, mid_hip, poses))) in cases.into_iter().enumerate() {
        let extra = extra.replace("LABELS", &labels);
        let sub = dir.join(form);
        std::fs::create_dir_all(&sub).unwrap();
        let seen = sub.join("take.mcap");
        bag::write_take(&seen, &as_tracker_sends(&take, metres, mid_hip, poses)).unwrap();
        let d = domain + 10 * k as u16;
        // A threshold at the median novelty, so that known and novel decisions are compared.
        let probe = write_config_with(&dir, &format!("probe-{form}.yaml"), 0.5, d, &extra);
        let (probe_frames, _) = replay(&dir, &probe, &model, &seen);
        let mut scores: Vec<f32> = probe_frames.iter().map(|f| f.novelty_score).collect();
        scores.sort_by(f32::total_cmp);
        let cfg = write_config_with(
            &dir,
            &format!("{form}.yaml"),
            scores[scores.len() / 2],
            d,
            &extra,
        );
        let (expected, _) = replay(&dir, &cfg, &model, &seen);
        assert!(expected.len() >= 50, "{form}: {} frames", expected.len());
        assert!(expected.iter().any(|f| f.novel) && expected.iter().any(|f| !f.novel));

        let n = expected.len().to_string();
        let mut actions = echo(
            &venv,
            &sub,
            "/owas/actions",
            "owas_msgs/msg/ActionSegmentation",
            &["--frames", &n],
            d,
        );
        let _diagnostics = echo(
            &venv,
            &sub,
            "/diagnostics",
            "diagnostic_msgs/msg/DiagnosticArray",
            &["--quiet"],
            d,
        );
        let log = sub.join("node.log");
        let mut node = start_node(&cfg, &model, &[], &log, Some("info"));
        let mut publish = Command::new(venv.join("bin/python"));
        publish
            .arg(common::root().join("tests/ros/publish_bag.py"))
            .arg(&bag_path)
            .args(["--fps", "30", "--wait", "30"])
            .args(["--scale", if metres { "0.001" } else { "1" }])
            .args(["--skeleton-form", form]);
        if form != "named" {
            publish.arg("--second-body");
        }
        publish
            .arg("--joint-map")
            .arg(&map)
            .args(["--layout", "bimacs", "--layout-joints", &joints])
            .args([
                "--wait-topic",
                "/owas/actions",
                "--wait-topic",
                "/diagnostics",
            ])
            .env("ROS_DOMAIN_ID", d.to_string());
        if poses {
            publish.args(["--objects-form", "poses", "--labels", &labels]);
        }
        assert!(
            status_within(&mut publish, "publish_bag.py", SCRIPT_LIMIT).success(),
            "{form}: publisher failed"
        );
        let node_log_text = || std::fs::read_to_string(&log).unwrap_or_default();
        let st = wait_exit(&mut actions, Duration::from_secs(60)).expect("echo timed out");
        assert!(
            st.success(),
            "{form}: echo did not get all frames; node log:\n{}",
            node_log_text()
        );
        std::thread::sleep(Duration::from_millis(800));
        stop_node(&mut node, node_log_text);
        std::thread::sleep(Duration::from_millis(500));

        let got = echoed_frames(&sub.join("owas_actions.jsonl"));
        assert_eq!(got.len(), expected.len(), "{form}");
        for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
            assert_eq!(g, e, "{form}: frame {i} differs");
        }
        let diags = jsonl(&sub.join("diagnostics.jsonl"));
        let last = diags.last().expect("no diagnostics received");
        let values = status_values(last);
        if form == "named" {
            assert!(
                !values.contains_key("body_rule"),
                "one body per owas skeleton"
            );
        } else {
            assert_eq!(values["body_rule"], "nearest", "{form}");
            assert_eq!(values["body_followed"], "1", "{form}");
            assert_eq!(values["bodies_in_view"], "2", "{form}");
            assert_eq!(values["body_switches"], "0", "{form}");
        }
        assert_eq!(values["source_skeletons_made"], n, "{form}");
        assert_eq!(values["frames_decided"], n, "{form}");
        if form == "tf" {
            // The robot's own frame, once per skeleton.
            assert_eq!(values["tf_transforms_ignored"], n, "{form}");
            assert_eq!(values["tf_transforms_late"], "0");
            assert_eq!(values["poses_unlabelled"], "0");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
