//! The node's end-to-end latency benchmark: a peer publishes skeleton and objects messages at
//! a fixed rate to an in-process node running the full-size EPGCN, and timestamps the
//! `/owas/actions` messages it gets back.
//!
//! Two latencies per action message:
//! - **trigger**: from publishing the input message that made the frames decidable (the
//!   objects message of the frame after the newest decided one: the time sync resolves a
//!   skeleton once objects later than its stamp + slop arrived) to receiving the decision;
//!   this is the node's own cost (transport, sync, inference, publishing);
//! - **frame**: from publishing the newest decided frame's skeleton to receiving its
//!   decision; it adds the one-frame sync wait.
//!
//! The sustained rate is the highest offered rate (frames/s) at which no frame was skipped by
//! back-pressure. Speaks DDS: [`run`] refuses to start outside a loopback-only namespace.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use owas::checkpoint::ModelMeta;
use owas::config::{Engine, NoveltyConfig, RuntimeConfig};
use owas::error::{Error, Result};
use owas::layout::{Layout, ObjectNodes};
use owas::model::{Config, Model};
use owas::msg::{ActionSegmentation, Header, Object, Objects, Point, Skeleton, Time};
use owas::openworld::{ClusterConfig, ScoreKind};
use owas::runtime::Runtime;
use owas::stream::PipelineConfig;

use owas::ros::{NodeConfig, NodeHandle, QosConfig, Reliability};

/// Benchmark settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BenchOptions {
    /// Layout (`bimacs`, `h2o`).
    pub layout: String,
    /// Pipeline window T.
    pub window: usize,
    /// Offered frame rates for the latency runs.
    pub fps: Vec<f64>,
    /// Hops for the latency runs.
    pub hops: Vec<usize>,
    /// Seconds per latency run.
    pub seconds: f64,
    /// Rates tried (ascending) for the sustained-rate search, per hop.
    pub sustained_fps: Vec<f64>,
    /// Seconds per sustained-rate step.
    pub sustained_seconds: f64,
    /// DDS domain.
    pub domain_id: u16,
    /// Forward-pass implementation (the node's default: `fast`).
    pub engine: Engine,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            layout: "bimacs".into(),
            window: 120,
            fps: vec![15.0, 30.0],
            hops: vec![1, 4],
            seconds: 8.0,
            sustained_fps: vec![5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0, 120.0],
            sustained_seconds: 4.0,
            domain_id: 74,
            engine: Engine::default(),
        }
    }
}

/// Latency figures of one run, milliseconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyRun {
    /// Offered rate, frames/s.
    pub fps: f64,
    /// Pipeline hop.
    pub hop: usize,
    /// Frames published.
    pub frames_sent: u64,
    /// Frames received decided.
    pub frames_received: u64,
    /// Frames skipped by back-pressure.
    pub frames_skipped: u64,
    /// Action messages timed.
    pub messages: usize,
    /// Trigger latency p50 / p99.
    pub trigger_p50_ms: f64,
    pub trigger_p99_ms: f64,
    /// Frame latency p50 / p99.
    pub frame_p50_ms: f64,
    pub frame_p99_ms: f64,
    /// Inference step alone (pipeline push that ran the model), p50 / p99, ms.
    pub inference_p50_ms: f64,
    pub inference_p99_ms: f64,
}

impl LatencyRun {
    /// Whether the node kept up: nothing skipped, and all but the frames still waiting for
    /// their hop or their sync partner were decided during the run.
    pub fn kept_up(&self) -> bool {
        self.frames_skipped == 0 && self.frames_received + self.hop as u64 + 2 >= self.frames_sent
    }
}

/// Sustained rate without drops, per hop: the highest offered rate at which the node kept up
/// ([`LatencyRun::kept_up`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Sustained {
    /// Pipeline hop.
    pub hop: usize,
    /// Highest offered rate with no skipped frame (0 if even the lowest dropped).
    pub fps_without_drops: f64,
    /// The first rate that dropped frames, if any was tried.
    pub first_dropping_fps: Option<f64>,
}

/// The benchmark's results.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// Latency runs.
    pub runs: Vec<LatencyRun>,
    /// Sustained rates.
    pub sustained: Vec<Sustained>,
    /// Model parameters.
    pub model_params: usize,
    /// Window length.
    pub window: usize,
}

/// The `p`-th percentile (nearest rank) of `v`, sorting it; NaN when empty.
pub(crate) fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[(((p / 100.0) * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

/// A full-size EPGCN with random weights (latency does not depend on the weights).
/// The full-size EPGCN for `layout`, untrained, as the node would run it: through the
/// runtime, with the configured engine, max-softmax novelty at 0.5; and its parameter count.
fn full_runtime(layout: &Layout, engine: Engine) -> Result<(Runtime, usize)> {
    let names: Vec<String> = layout
        .known_classes()
        .iter()
        .map(|&i| layout.class_names[i].clone())
        .collect();
    let cfg = Config::epgcn(&layout.name, names);
    let m = Model::init(&cfg, &Device::Cpu)?;
    let params = m.num_params();
    let rc = RuntimeConfig {
        engine,
        novelty: NoveltyConfig {
            score: Some(ScoreKind::MaxSoftmax),
            threshold: Some(0.5),
        },
        cluster: ClusterConfig::default(),
        ..RuntimeConfig::default()
    };
    let origin = PathBuf::from(format!("untrained full-size EPGCN ({})", layout.name));
    let rt = Runtime::from_model(&rc, m, ModelMeta::new(cfg), None, origin)?;
    Ok((rt, params))
}

fn frame_msgs(layout: &Layout, i: u64, fps: f64) -> (Skeleton, Objects) {
    let stamp = Time::from_nanos(1_000_000_000 + (i as f64 * 1e9 / fps) as i64);
    let header = Header {
        stamp,
        frame_id: "camera".into(),
    };
    let phase = i as f64 * 0.1;
    let s = Skeleton {
        header: header.clone(),
        joint_names: vec![],
        positions: (0..layout.num_joints)
            .map(|j| Point {
                x: 100.0 * (phase + j as f64).sin(),
                y: 50.0 * j as f64,
                z: -1000.0 + 30.0 * (phase * 0.7).cos(),
            })
            .collect(),
        confidence: vec![],
    };
    let center = Point {
        x: 10.0 * phase.cos(),
        y: 0.0,
        z: -900.0,
    };
    // A box-corner layout (H2O) takes an object only with its 8 corners.
    let corners = match &layout.objects {
        ObjectNodes::BoxCorners { .. } => (0..8)
            .map(|k| Point {
                x: center.x + if k & 4 != 0 { 40.0 } else { -40.0 },
                y: center.y + if k & 2 != 0 { 40.0 } else { -40.0 },
                z: center.z + if k & 1 != 0 { 40.0 } else { -40.0 },
            })
            .collect(),
        ObjectNodes::Centres { .. } => Vec::new(),
    };
    let o = Objects {
        header,
        objects: vec![Object {
            label: layout.objects.classes()[0].clone(),
            center,
            corners,
            confidence: 0.9,
            ..Default::default()
        }],
    };
    (s, o)
}

struct Peer {
    node: ros2_client::Node,
    skel: ros2_client::Publisher<Skeleton>,
    objs: ros2_client::Publisher<Objects>,
    actions: ros2_client::Subscription<ActionSegmentation>,
    _spinner: std::thread::JoinHandle<()>,
    _ctx: ros2_client::Context,
}

fn peer(domain: u16, ns: &str) -> Result<Peer> {
    let ctx = owas::ros::context(domain)?;
    let mut node = owas::ros::new_node(&ctx, "/", "owas_bench_peer")?;
    let spinner = owas::ros::spawn_spinner(&mut node)?;
    let q = QosConfig {
        reliability: Reliability::Reliable,
        depth: 100,
    };
    let skel = owas::ros::publisher(&mut node, &format!("{ns}/owas/skeleton"), &q)?;
    let objs = owas::ros::publisher(&mut node, &format!("{ns}/owas/objects"), &q)?;
    let actions = owas::ros::subscription(&mut node, &format!("{ns}/owas/actions"), &q)?;
    let p = Peer {
        node,
        skel,
        objs,
        actions,
        _spinner: spinner,
        _ctx: ctx,
    };
    let ok = owas::ros::wait_until(Duration::from_secs(20), || {
        p.skel.get_subscription_count(&p.node) > 0
            && p.objs.get_subscription_count(&p.node) > 0
            && p.actions.get_publisher_count(&p.node) > 0
    });
    if !ok {
        return Err(Error::Ros("benchmark peer did not match the node".into()));
    }
    Ok(p)
}

/// One run: a node at `hop`, frames offered at `fps` for `seconds`.
fn one_run(
    opts: &BenchOptions,
    layout: &Layout,
    rt: &Runtime,
    fps: f64,
    hop: usize,
    seconds: f64,
    tag: usize,
) -> Result<LatencyRun> {
    let ns = format!("/bench{tag}");
    let pipeline = rt.pipeline_with(&PipelineConfig {
        window: opts.window,
        hop,
        ..Default::default()
    })?;
    let cfg = NodeConfig {
        name: "owas_bench".into(),
        namespace: ns.clone(),
        domain_id: Some(opts.domain_id),
        topics: owas::ros::TopicsConfig::relative(),
        input_qos: QosConfig {
            reliability: Reliability::Reliable,
            depth: 100,
        },
        frame_id: "camera".into(),
        ..Default::default()
    };
    let node = NodeHandle::spawn(cfg, layout.clone(), pipeline)?;
    let p = peer(opts.domain_id, &ns)?;

    let n = (fps * seconds).round() as u64;
    let period = Duration::from_secs_f64(1.0 / fps);
    // Publish times by frame stamp: skeleton and objects.
    let mut sent: HashMap<Time, (Instant, Instant)> = HashMap::new();
    let mut stamps: Vec<Time> = Vec::with_capacity(n as usize);
    let mut trig = Vec::new();
    let mut frame = Vec::new();
    let mut received = 0u64;
    let mut handle = |m: ActionSegmentation,
                      at: Instant,
                      sent: &HashMap<Time, (Instant, Instant)>,
                      stamps: &[Time]| {
        received += m.frames.len() as u64;
        let Some(last) = m.frames.last() else { return };
        let Ok(k) = stamps.binary_search(&last.stamp) else {
            return;
        };
        if let Some((s, _)) = sent.get(&last.stamp) {
            frame.push((at - *s).as_secs_f64() * 1e3);
        }
        // The objects message of the next frame resolved the newest decided one.
        if let Some((_, o)) = stamps.get(k + 1).and_then(|t| sent.get(t)) {
            if at >= *o {
                trig.push((at - *o).as_secs_f64() * 1e3);
            }
        }
    };
    let t0 = Instant::now();
    for i in 0..n {
        let due = t0 + period * i as u32;
        loop {
            while let Ok(Some((m, _))) = p.actions.take() {
                handle(m, Instant::now(), &sent, &stamps);
            }
            let now = Instant::now();
            if now >= due {
                break;
            }
            std::thread::sleep((due - now).min(Duration::from_micros(300)));
        }
        let (s, o) = frame_msgs(layout, i, fps);
        let stamp = s.header.stamp;
        stamps.push(stamp);
        let ts = Instant::now();
        p.skel.publish(s).map_err(|e| Error::ros("publish", e))?;
        let to = Instant::now();
        p.objs.publish(o).map_err(|e| Error::ros("publish", e))?;
        sent.insert(stamp, (ts, to));
    }
    // Collect what is still in flight (the tail is decided at the node's shutdown flush and
    // is not timed).
    let end = Instant::now() + Duration::from_millis(500);
    while Instant::now() < end {
        match p.actions.take() {
            Ok(Some((m, _))) => handle(m, Instant::now(), &sent, &stamps),
            _ => std::thread::sleep(Duration::from_micros(300)),
        }
    }
    let report = node.join()?;
    Ok(LatencyRun {
        fps,
        hop,
        frames_sent: n,
        frames_received: received,
        frames_skipped: report.queue.frames_skipped_backpressure,
        messages: trig.len(),
        trigger_p50_ms: percentile(&mut trig, 50.0),
        trigger_p99_ms: percentile(&mut trig, 99.0),
        frame_p50_ms: percentile(&mut frame, 50.0),
        frame_p99_ms: percentile(&mut frame, 99.0),
        inference_p50_ms: report.inference_ms.map_or(f64::NAN, |x| x.0),
        inference_p99_ms: report.inference_ms.map_or(f64::NAN, |x| x.1),
    })
}

/// Runs the benchmark (see the module docs); logs each result as it comes.
pub fn run(opts: &BenchOptions) -> Result<BenchReport> {
    owas::ros::require_loopback_namespace()?;
    let layout = Layout::by_name(&opts.layout)?;
    let (rt, params) = full_runtime(&layout, opts.engine)?;
    let mut rep = BenchReport {
        model_params: params,
        window: opts.window,
        ..Default::default()
    };
    let mut tag = 0;
    for &hop in &opts.hops {
        for &fps in &opts.fps {
            tag += 1;
            let r = one_run(opts, &layout, &rt, fps, hop, opts.seconds, tag)?;
            tracing::info!(?r, "latency run");
            rep.runs.push(r);
        }
    }
    for &hop in &opts.hops {
        let mut s = Sustained {
            hop,
            ..Default::default()
        };
        for &fps in &opts.sustained_fps {
            tag += 1;
            let r = one_run(opts, &layout, &rt, fps, hop, opts.sustained_seconds, tag)?;
            tracing::info!(fps, hop, skipped = r.frames_skipped, "sustained step");
            if r.kept_up() {
                s.fps_without_drops = fps;
            } else {
                s.first_dropping_fps = Some(fps);
                break;
            }
        }
        rep.sustained.push(s);
    }
    Ok(rep)
}

/// The report as a Markdown table.
pub fn markdown(r: &BenchReport) -> String {
    let mut s = format!(
        "Full-size EPGCN ({} parameters), window {}, CPU.\n\n\
         | fps | hop | frames sent | decided in run | skipped | trigger p50 ms | trigger p99 ms | frame p50 ms | frame p99 ms | inference p50 ms |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        r.model_params, r.window
    );
    for x in &r.runs {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            x.fps,
            x.hop,
            x.frames_sent,
            x.frames_received,
            x.frames_skipped,
            x.trigger_p50_ms,
            x.trigger_p99_ms,
            x.frame_p50_ms,
            x.frame_p99_ms,
            x.inference_p50_ms
        ));
    }
    s.push_str("\n| hop | sustained fps without drops | first rate with drops |\n|---|---|---|\n");
    for x in &r.sustained {
        s.push_str(&format!(
            "| {} | {} | {} |\n",
            x.hop,
            x.fps_without_drops,
            x.first_dropping_fps
                .map_or("none tried".to_string(), |f| f.to_string())
        ));
    }
    s
}
