//! The node's soak test: the shipped model in an in-process node, fed the layout's sample
//! bags in a loop at a steady rate for a long time, with faults injected along the way; RSS,
//! decided and skipped frames and the decision latency are reported per block.
//!
//! Faults (with `faults` on, at fixed fractions of the run):
//! - a burst at ten times the rate for five seconds;
//! - the publisher dies (its participant is dropped) and a new one comes back after longer
//!   than the node's stream gap;
//! - QoS-incompatible peers: a best-effort skeleton publisher against the node's reliable
//!   reader, and a transient-local actions subscriber against its volatile writer;
//! - a stream of garbage CDR on the skeleton topic.
//!
//! The latency of a decision is from publishing the skeleton of the newest frame in an
//! actions message to receiving that message: it includes the configured lookahead and the
//! hop (the node decides a frame only once that many later frames have arrived). RSS is the
//! whole process's (node and peers). Speaks DDS: [`run`] refuses outside a loopback-only
//! namespace.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use owas::bag::{BagReader, Decoded};
use owas::config::RuntimeConfig;
use owas::error::{Error, Result};
use owas::msg::std_msgs::DiagnosticArray;
use owas::msg::{ActionSegmentation, Objects, RosMessage, Skeleton, Time};
use owas::ros::{NodeHandle, NodeReport, QosConfig, Reliability};
use owas::runtime::Runtime;

use super::node::percentile;

/// Soak settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SoakOptions {
    /// Runtime config (its model is the one soaked).
    pub config: PathBuf,
    /// Sample bags fed in a loop (files or folders).
    pub bags: Vec<PathBuf>,
    /// Length of the run, s.
    pub seconds: f64,
    /// Steady input rate, frames/s.
    pub fps: f64,
    /// Length of a report block, s.
    pub block_s: f64,
    /// Blocks left out of the RSS trend (allocator and caches warming up).
    pub warmup_blocks: usize,
    /// Inject the faults.
    pub faults: bool,
    /// DDS domain.
    pub domain_id: u16,
}

impl Default for SoakOptions {
    fn default() -> Self {
        SoakOptions {
            config: "config/bimacs.yaml".into(),
            bags: vec!["bags/bimacs/test".into()],
            seconds: 3600.0,
            fps: 15.0,
            block_s: 300.0,
            warmup_blocks: 1,
            faults: true,
            domain_id: 75,
        }
    }
}

/// One report block.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Block {
    /// Start and end, s since the feed began.
    pub start_s: f64,
    pub end_s: f64,
    /// Faults injected in this block.
    pub faults: Vec<String>,
    /// Skeleton messages published.
    pub frames_sent: u64,
    /// Frames received decided.
    pub frames_decided: u64,
    /// Frames skipped by back-pressure in this block (the node's count).
    pub frames_skipped: u64,
    /// Input rejected in this block, every reason (the node's count).
    pub rejected: u64,
    /// Undecodable samples in this block.
    pub decode_errors: u64,
    /// Decision latency p50 / p99, ms.
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    /// Resident set size at the block's end, MiB.
    pub rss_mib: f64,
}

/// What one fault did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// Its name.
    pub name: String,
    /// When it began, s since the feed began.
    pub at_s: f64,
    /// Messages it sent.
    pub messages: u64,
    /// The node's counts that changed from just before the fault to 5 s after it ended
    /// (diagnostic key: change).
    pub counted: BTreeMap<String, u64>,
    /// Frames decided in the 5 s after the fault ended: the node goes on.
    pub decided_after: u64,
}

/// The soak's results.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SoakReport {
    /// Settings.
    pub options: SoakOptions,
    /// The model soaked.
    pub model: String,
    /// Lookahead and hop of the pipeline, frames.
    pub lookahead: usize,
    pub hop: usize,
    /// Report blocks.
    pub blocks: Vec<Block>,
    /// Faults.
    pub faults: Vec<Fault>,
    /// RSS trend after warm-up, MiB per hour (least squares over the blocks' end values).
    pub rss_growth_mib_per_hour: f64,
    /// Frames skipped by back-pressure outside the burst's blocks.
    pub steady_frames_skipped: u64,
    /// The node's own report at the end.
    pub node: NodeReport,
    /// Each pass/fail check, with whether it held.
    pub checks: Vec<(String, bool)>,
}

impl SoakReport {
    /// Whether every check held.
    pub fn passed(&self) -> bool {
        self.checks.iter().all(|c| c.1)
    }
}

/// Bytes that claim to be an `owas_msgs/Skeleton`: what a broken publisher sends.
#[derive(Debug, Serialize, Deserialize)]
struct Garbage(Vec<u8>);

impl RosMessage for Garbage {
    const TYPE_NAME: &'static str = <Skeleton as RosMessage>::TYPE_NAME;
}

/// The frames of the sample bags, in order (each skeleton with its objects).
fn load_frames(bags: &[PathBuf]) -> Result<Vec<(Skeleton, Option<Objects>)>> {
    let mut frames = Vec::new();
    for b in owas::bag::find_bags(bags)? {
        let mut objs: HashMap<Time, Objects> = HashMap::new();
        let mut skels = Vec::new();
        for m in BagReader::open(&b)?.flatten() {
            match m.msg {
                Decoded::Skeleton(s) => skels.push(s),
                Decoded::Objects(o) => {
                    objs.insert(o.header.stamp, o);
                }
                _ => {}
            }
        }
        for s in skels {
            let o = objs.remove(&s.header.stamp);
            frames.push((s, o));
        }
    }
    if frames.is_empty() {
        return Err(Error::Input(
            "no skeleton messages in the soak's bags".into(),
        ));
    }
    Ok(frames)
}

fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn reliable(depth: usize) -> QosConfig {
    QosConfig {
        reliability: Reliability::Reliable,
        depth,
    }
}

/// The publishing peer: it can die and come back.
struct Feeder {
    node: ros2_client::Node,
    skel: ros2_client::Publisher<Skeleton>,
    objs: ros2_client::Publisher<Objects>,
    _spinner: std::thread::JoinHandle<()>,
    _ctx: ros2_client::Context,
}

impl Feeder {
    fn new(domain: u16, ns: &str) -> Result<Feeder> {
        let ctx = owas::ros::context(domain)?;
        let mut node = owas::ros::new_node(&ctx, "/", "owas_soak_feeder")?;
        let spinner = owas::ros::spawn_spinner(&mut node)?;
        let skel = owas::ros::publisher(&mut node, &format!("{ns}/owas/skeleton"), &reliable(100))?;
        let objs = owas::ros::publisher(&mut node, &format!("{ns}/owas/objects"), &reliable(100))?;
        let f = Feeder {
            node,
            skel,
            objs,
            _spinner: spinner,
            _ctx: ctx,
        };
        let ok = owas::ros::wait_until(Duration::from_secs(20), || {
            f.skel.get_subscription_count(&f.node) > 0 && f.objs.get_subscription_count(&f.node) > 0
        });
        if !ok {
            return Err(Error::Ros("soak feeder did not match the node".into()));
        }
        // The node's readers match the feeder's writers a moment after this side sees them.
        std::thread::sleep(Duration::from_millis(500));
        Ok(f)
    }
}

/// The listening peer: actions and diagnostics.
struct Watcher {
    node: ros2_client::Node,
    actions: ros2_client::Subscription<ActionSegmentation>,
    diags: ros2_client::Subscription<DiagnosticArray>,
    /// Newest diagnostics values.
    values: BTreeMap<String, String>,
    _spinner: std::thread::JoinHandle<()>,
    _ctx: ros2_client::Context,
}

impl Watcher {
    fn new(domain: u16, ns: &str) -> Result<Watcher> {
        let ctx = owas::ros::context(domain)?;
        let mut node = owas::ros::new_node(&ctx, "/", "owas_soak_watcher")?;
        let spinner = owas::ros::spawn_spinner(&mut node)?;
        let actions =
            owas::ros::subscription(&mut node, &format!("{ns}/owas/actions"), &reliable(200))?;
        let diags = owas::ros::subscription(&mut node, "/diagnostics", &reliable(10))?;
        let w = Watcher {
            node,
            actions,
            diags,
            values: BTreeMap::new(),
            _spinner: spinner,
            _ctx: ctx,
        };
        let ok = owas::ros::wait_until(Duration::from_secs(20), || {
            w.actions.get_publisher_count(&w.node) > 0
        });
        if !ok {
            return Err(Error::Ros("soak watcher did not match the node".into()));
        }
        Ok(w)
    }

    fn count(&self, key: &str) -> u64 {
        self.values
            .get(key)
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    }

    /// Every input reject the node counted, all reasons.
    fn rejected(&self) -> u64 {
        self.count("input_rejected")
    }
}

/// A scheduled fault.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FaultKind {
    Burst,
    PublisherRestart,
    IncompatibleQos,
    GarbageCdr,
}

impl FaultKind {
    fn name(self) -> &'static str {
        match self {
            FaultKind::Burst => "10x input-rate burst (5 s)",
            FaultKind::PublisherRestart => "publisher dies, back after 4 s",
            FaultKind::IncompatibleQos => "QoS-incompatible peers (10 s)",
            FaultKind::GarbageCdr => "garbage CDR on the skeleton topic (200 messages)",
        }
    }
}

/// The soak loop's state.
struct Soak<'a> {
    opts: &'a SoakOptions,
    frames: Vec<(Skeleton, Option<Objects>)>,
    ns: String,
    feeder: Option<Feeder>,
    watcher: Watcher,
    /// Frames published so far, and the next stamp.
    sent: u64,
    next_stamp_ns: i64,
    /// Publish time by stamp, for the latency (pruned as decisions arrive).
    published: BTreeMap<Time, Instant>,
    t0: Instant,
    // The current block's tallies.
    block_sent: u64,
    block_decided: u64,
    block_lat: Vec<f64>,
}

impl Soak<'_> {
    fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Publishes the next frame, stamped `period` after the previous one.
    fn publish(&mut self, period: f64) -> Result<()> {
        let (mut s, o) = self.frames[(self.sent as usize) % self.frames.len()].clone();
        let stamp = Time::from_nanos(self.next_stamp_ns);
        self.next_stamp_ns += (period * 1e9) as i64;
        s.header.stamp = stamp;
        let Some(f) = &self.feeder else {
            return Ok(());
        };
        let at = Instant::now();
        f.skel.publish(s).map_err(|e| Error::ros("publish", e))?;
        if let Some(mut o) = o {
            o.header.stamp = stamp;
            f.objs.publish(o).map_err(|e| Error::ros("publish", e))?;
        }
        self.published.insert(stamp, at);
        self.sent += 1;
        self.block_sent += 1;
        Ok(())
    }

    /// Takes what arrived: decisions (timed) and diagnostics.
    fn drain(&mut self) {
        while let Ok(Some((m, _))) = self.watcher.actions.take() {
            let at = Instant::now();
            self.block_decided += m.frames.len() as u64;
            if let Some(last) = m.frames.last() {
                if let Some(p) = self.published.get(&last.stamp) {
                    self.block_lat.push((at - *p).as_secs_f64() * 1e3);
                }
                // Everything up to the newest decided frame is done with.
                let keep = self.published.split_off(&last.stamp);
                self.published = keep;
            }
        }
        while let Ok(Some((d, _))) = self.watcher.diags.take() {
            if let Some(st) = d.status.first() {
                for kv in &st.values {
                    self.watcher.values.insert(kv.key.clone(), kv.value.clone());
                }
            }
        }
    }

    /// Feeds at `rate` frames/s (stamps `1/rate` apart) until `until` (s since start),
    /// draining between frames.
    fn feed(&mut self, rate: f64, until: f64) -> Result<()> {
        let period = 1.0 / rate;
        let start = Instant::now();
        let mut k = 0u32;
        while self.now_s() < until {
            let due = start + Duration::from_secs_f64(period * k as f64);
            loop {
                self.drain();
                let now = Instant::now();
                if now >= due {
                    break;
                }
                std::thread::sleep((due - now).min(Duration::from_millis(2)));
            }
            self.publish(period)?;
            k += 1;
        }
        Ok(())
    }

    /// Waits `secs` draining, without feeding.
    fn idle(&mut self, secs: f64) {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        while Instant::now() < end {
            self.drain();
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Runs the soak (see the module docs), logging each block as it ends.
pub fn run(opts: &SoakOptions) -> Result<SoakReport> {
    owas::ros::require_loopback_namespace()?;
    let mut cfg: RuntimeConfig = owas::config::load(Some(&opts.config), &[])?;
    let ns = "/soak".to_string();
    cfg.node.namespace = ns.clone();
    // The config's absolute topic names would ignore the namespace.
    cfg.node.topics = owas::ros::TopicsConfig::relative();
    cfg.node.domain_id = Some(opts.domain_id);
    // Reliable input: a frame lost on the way would show as a missing decision.
    cfg.node.input_qos = reliable(100);
    if cfg.node.frame_id.is_empty() {
        cfg.node.frame_id = cfg.frame_id.clone();
    }
    let rt = Runtime::load(&cfg, None)?;
    let pipeline = rt.pipeline()?;
    let (lookahead, hop) = (pipeline.config().lookahead, pipeline.config().hop);
    let frames = load_frames(&opts.bags)?;
    tracing::info!(
        model = %rt.model_path.display(),
        frames = frames.len(),
        seconds = opts.seconds,
        fps = opts.fps,
        "soak starting"
    );
    let node = NodeHandle::spawn(cfg.node.clone(), rt.layout.clone(), pipeline)?;
    let watcher = Watcher::new(opts.domain_id, &ns)?;
    let feeder = Feeder::new(opts.domain_id, &ns)?;
    let mut s = Soak {
        opts,
        frames,
        ns: ns.clone(),
        feeder: Some(feeder),
        watcher,
        sent: 0,
        next_stamp_ns: 1_000_000_000,
        published: BTreeMap::new(),
        t0: Instant::now(),
        block_sent: 0,
        block_decided: 0,
        block_lat: Vec::new(),
    };
    let schedule: Vec<(f64, FaultKind)> = if opts.faults {
        vec![
            (0.3, FaultKind::Burst),
            (0.45, FaultKind::PublisherRestart),
            (0.6, FaultKind::IncompatibleQos),
            (0.75, FaultKind::GarbageCdr),
        ]
    } else {
        Vec::new()
    };
    let mut pending: Vec<(f64, FaultKind)> = schedule
        .iter()
        .map(|&(f, k)| (f * opts.seconds, k))
        .collect();
    let mut report = SoakReport {
        options: opts.clone(),
        model: rt.model_path.display().to_string(),
        lookahead,
        hop,
        ..Default::default()
    };
    let mut burst_blocks = Vec::new();
    let mut block_start = 0.0;
    let mut last = (0u64, 0u64, 0u64); // skipped, rejected, decode errors at the block start
    let mut block_faults: Vec<String> = Vec::new();
    while s.now_s() < opts.seconds {
        let block_end = (block_start + opts.block_s).min(opts.seconds);
        while s.now_s() < block_end {
            let next_fault = pending.first().map_or(f64::INFINITY, |p| p.0);
            s.feed(opts.fps, block_end.min(next_fault))?;
            if s.now_s() >= next_fault {
                let (_, kind) = pending.remove(0);
                block_faults.push(kind.name().to_string());
                if kind == FaultKind::Burst {
                    burst_blocks.push(report.blocks.len());
                }
                let f = inject(&mut s, kind)?;
                tracing::info!(?f, "fault");
                report.faults.push(f);
            }
        }
        s.drain();
        let w = &s.watcher;
        let now = (
            w.count("frames_skipped_backpressure"),
            w.rejected(),
            w.count("decode_errors"),
        );
        let b = Block {
            start_s: block_start,
            end_s: s.now_s(),
            faults: std::mem::take(&mut block_faults),
            frames_sent: s.block_sent,
            frames_decided: s.block_decided,
            frames_skipped: now.0.saturating_sub(last.0),
            rejected: now.1.saturating_sub(last.1),
            decode_errors: now.2.saturating_sub(last.2),
            latency_p50_ms: percentile(&mut s.block_lat, 50.0),
            latency_p99_ms: percentile(&mut s.block_lat, 99.0),
            rss_mib: rss_mib(),
        };
        tracing::info!(?b, "soak block");
        last = now;
        s.block_sent = 0;
        s.block_decided = 0;
        s.block_lat.clear();
        report.blocks.push(b);
        block_start = s.now_s();
    }
    // The feeder leaves; the node ends the stream after its gap and decides the tail.
    s.feeder = None;
    s.idle(cfg.node.stream_gap_s + 2.0);
    node.stop();
    report.node = node.join()?;
    report.steady_frames_skipped = report
        .blocks
        .iter()
        .enumerate()
        .filter(|(i, _)| !burst_blocks.contains(i))
        .map(|(_, b)| b.frames_skipped)
        .sum();
    report.rss_growth_mib_per_hour = rss_trend(&report.blocks, opts.warmup_blocks);
    report.checks = checks(&report, s.sent);
    Ok(report)
}

/// What must hold after a soak: nothing skipped at the steady rate, every frame sent either
/// decided or counted as skipped, the node deciding after every fault, each fault counted.
fn checks(r: &SoakReport, sent: u64) -> Vec<(String, bool)> {
    let mut c = vec![
        (
            format!(
                "no frame skipped at the steady rate ({} skipped)",
                r.steady_frames_skipped
            ),
            r.steady_frames_skipped == 0,
        ),
        (
            format!(
                "every frame sent decided or counted: {sent} sent, {} decided, {} skipped, {} rejected",
                r.node.pipeline.frames_decided,
                r.node.queue.frames_skipped_backpressure,
                r.node.rejects.skeletons_rejected()
            ),
            r.node.pipeline.frames_decided
                + r.node.queue.frames_skipped_backpressure
                + r.node.rejects.skeletons_rejected()
                == sent,
        ),
        (
            format!("no inference error ({})", r.node.node.inference_errors),
            r.node.node.inference_errors == 0,
        ),
    ];
    for f in &r.faults {
        c.push((
            format!(
                "{}: the node decides after it ({} frames)",
                f.name, f.decided_after
            ),
            f.decided_after > 0,
        ));
        let n = |k: &str| f.counted.get(k).copied().unwrap_or(0);
        if f.name == FaultKind::GarbageCdr.name() {
            c.push((
                format!(
                    "{}: each message counted ({} undecodable, {} rejected of {})",
                    f.name,
                    n("decode_errors"),
                    n("input_rejected"),
                    f.messages
                ),
                n("decode_errors") + n("input_rejected") >= f.messages,
            ));
        }
        if f.name == FaultKind::PublisherRestart.name() {
            c.push((
                format!("{}: the stream ended and a new one began", f.name),
                n("streams_ended") >= 1,
            ));
        }
        if f.name == FaultKind::IncompatibleQos.name() {
            c.push((
                format!(
                    "{}: the incompatible publisher counted ({})",
                    f.name,
                    n("incompatible_qos_publishers")
                ),
                n("incompatible_qos_publishers") >= 1,
            ));
            c.push((
                format!(
                    "{}: the incompatible subscription counted ({})",
                    f.name,
                    n("incompatible_qos_subscriptions")
                ),
                n("incompatible_qos_subscriptions") >= 1,
            ));
        }
    }
    c
}

/// Least-squares slope of RSS over the blocks after warm-up, MiB per hour.
fn rss_trend(blocks: &[Block], warmup: usize) -> f64 {
    let pts: Vec<(f64, f64)> = blocks
        .iter()
        .skip(warmup)
        .map(|b| (b.end_s / 3600.0, b.rss_mib))
        .collect();
    if pts.len() < 2 {
        return f64::NAN;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    sxy / sxx
}

/// Injects one fault while the steady feed goes on (where it can), and measures what the
/// node counted.
fn inject(s: &mut Soak, kind: FaultKind) -> Result<Fault> {
    s.drain();
    let before = s.watcher.values.clone();
    let at = s.now_s();
    let sent0 = s.sent;
    let mut messages = 0u64;
    match kind {
        FaultKind::Burst => {
            s.feed(s.opts.fps * 10.0, at + 5.0)?;
            messages = s.sent - sent0;
        }
        FaultKind::PublisherRestart => {
            // rustdds discards a departed reliable writer's samples that the reader has not
            // taken yet: the publisher falls silent, then dies, so that no frame it sent is lost
            // unaccounted.
            s.idle(0.5);
            s.feeder = None;
            s.idle(4.0);
            s.feeder = Some(Feeder::new(s.opts.domain_id, &s.ns)?);
        }
        FaultKind::IncompatibleQos => {
            let ctx = owas::ros::context(s.opts.domain_id)?;
            let mut node = owas::ros::new_node(&ctx, "/", "owas_soak_incompatible")?;
            let _spinner = owas::ros::spawn_spinner(&mut node)?;
            let best_effort = QosConfig {
                reliability: Reliability::BestEffort,
                depth: 10,
            };
            let skel: ros2_client::Publisher<Skeleton> =
                owas::ros::publisher(&mut node, &format!("{}/owas/skeleton", s.ns), &best_effort)?;
            // Asks for the history of a writer that keeps none: no match, on either side.
            let late_joiner = reliable(10)
                .profile()
                .durability(ros2_client::qos::Durability::TransientLocal);
            let topic = node
                .create_topic(
                    &ros2_client::Name::parse(&format!("{}/owas/actions", s.ns))
                        .map_err(|e| Error::Ros(format!("{e:?}")))?,
                    ros2_client::MessageTypeName::new("owas_msgs", "ActionSegmentation"),
                    &late_joiner,
                )
                .map_err(|e| Error::ros("creating the incompatible topic", e))?;
            let _sub = node
                .create_subscription::<ActionSegmentation>(&topic, Some(late_joiner))
                .map_err(|e| Error::ros("creating the incompatible subscription", e))?;
            let end = s.now_s() + 10.0;
            let mut k = 0usize;
            while s.now_s() < end {
                s.feed(s.opts.fps, (s.now_s() + 0.2).min(end))?;
                let (mut m, _) = s.frames[k % s.frames.len()].clone();
                m.header.stamp = Time::from_nanos(s.next_stamp_ns);
                let _ = skel.publish(m);
                messages += 1;
                k += 1;
            }
        }
        FaultKind::GarbageCdr => {
            let ctx = owas::ros::context(s.opts.domain_id)?;
            let mut node = owas::ros::new_node(&ctx, "/", "owas_soak_garbage")?;
            let _spinner = owas::ros::spawn_spinner(&mut node)?;
            let pubg: ros2_client::Publisher<Garbage> = owas::ros::publisher(
                &mut node,
                &format!("{}/owas/skeleton", s.ns),
                &reliable(100),
            )?;
            owas::ros::wait_until(Duration::from_secs(10), || {
                pubg.get_subscription_count(&node) > 0
            });
            std::thread::sleep(Duration::from_millis(500));
            let mut rng_state = 0x9E37_79B9_7F4A_7C15u64;
            let end = s.now_s() + 20.0;
            while messages < 200 && s.now_s() < end {
                s.feed(s.opts.fps, s.now_s() + 0.05)?;
                let bytes: Vec<u8> = (0..64)
                    .map(|_| {
                        rng_state ^= rng_state << 13;
                        rng_state ^= rng_state >> 7;
                        rng_state ^= rng_state << 17;
                        (rng_state >> 56) as u8
                    })
                    .collect();
                let _ = pubg.publish(Garbage(bytes));
                messages += 1;
            }
            // The garbage publisher stays until the node has taken all it sent (see above).
            s.feed(s.opts.fps, s.now_s() + 0.5)?;
        }
    }
    // Five seconds of steady feed after the fault: the node must go on deciding.
    let decided0 = s.block_decided;
    s.feed(s.opts.fps, s.now_s() + 5.0)?;
    s.drain();
    let decided_after = s.block_decided.saturating_sub(decided0);
    let mut counted = BTreeMap::new();
    for (k, v) in &s.watcher.values {
        let (Ok(now), Some(Ok(then))) = (v.parse::<u64>(), before.get(k).map(|b| b.parse::<u64>()))
        else {
            continue;
        };
        // The input tallies (messages in, frames out, missing joints) are not faults.
        let tally = matches!(
            k.as_str(),
            "input.skeletons_in"
                | "input.objects_in"
                | "input.frames_out"
                | "input.objects_paired"
                | "input.zero_confidence_joints"
        );
        let interesting = (k.starts_with("input.") && !tally)
            || matches!(
                k.as_str(),
                "input_rejected"
                    | "frames_skipped_backpressure"
                    | "objects_skipped_backpressure"
                    | "decode_errors"
                    | "streams_ended"
                    | "stamp_resets"
                    | "inference_errors"
                    | "incompatible_qos_publishers"
                    | "incompatible_qos_subscriptions"
            );
        if interesting && now > then {
            counted.insert(k.clone(), now - then);
        }
    }
    Ok(Fault {
        name: kind.name().to_string(),
        at_s: at,
        messages,
        counted,
        decided_after,
    })
}

/// The report as Markdown.
pub fn markdown(r: &SoakReport) -> String {
    let o = &r.options;
    let mut s = format!(
        "Soak: {}, {:.0} s at {} fps, {} s blocks; lookahead {} frames and hop {} (in the latency).\n\n\
         | block | s | faults | sent | decided | skipped | rejected | undecodable | latency p50 ms | p99 ms | RSS MiB |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
        r.model, o.seconds, o.fps, o.block_s, r.lookahead, r.hop
    );
    for (i, b) in r.blocks.iter().enumerate() {
        s.push_str(&format!(
            "| {} | {:.0}–{:.0} | {} | {} | {} | {} | {} | {} | {:.0} | {:.0} | {:.1} |\n",
            i + 1,
            b.start_s,
            b.end_s,
            if b.faults.is_empty() {
                "—".to_string()
            } else {
                b.faults.join("; ")
            },
            b.frames_sent,
            b.frames_decided,
            b.frames_skipped,
            b.rejected,
            b.decode_errors,
            b.latency_p50_ms,
            b.latency_p99_ms,
            b.rss_mib
        ));
    }
    s.push_str(&format!(
        "\nRSS after warm-up: {:+.2} MiB per hour. Frames skipped by back-pressure outside the burst: {}. \
         Frames decided in all: {}, skipped in all: {}.\n",
        r.rss_growth_mib_per_hour,
        r.steady_frames_skipped,
        r.node.pipeline.frames_decided,
        r.node.queue.frames_skipped_backpressure
    ));
    s.push('\n');
    for (what, ok) in &r.checks {
        s.push_str(&format!("- {} {what}\n", if *ok { "PASS" } else { "FAIL" }));
    }
    if !r.faults.is_empty() {
        s.push_str("\n| fault | at s | messages | counted by the node | decided in the 5 s after |\n|---|---|---|---|---|\n");
        for f in &r.faults {
            let counted = if f.counted.is_empty() {
                "nothing".to_string()
            } else {
                f.counted
                    .iter()
                    .map(|(k, v)| format!("{k} +{v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            s.push_str(&format!(
                "| {} | {:.0} | {} | {} | {} |\n",
                f.name, f.at_s, f.messages, counted, f.decided_after
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(end_s: f64, rss_mib: f64) -> Block {
        Block {
            end_s,
            rss_mib,
            ..Default::default()
        }
    }

    #[test]
    fn rss_trend_is_the_slope_after_warm_up() {
        // Warm-up jump, then 1 MiB per 300 s = 12 MiB per hour.
        let b: Vec<Block> = [(300.0, 40.0), (600.0, 60.0), (900.0, 61.0), (1200.0, 62.0)]
            .iter()
            .map(|&(t, r)| block(t, r))
            .collect();
        assert!((rss_trend(&b, 1) - 12.0).abs() < 1e-9);
        assert!(rss_trend(&b, 3).is_nan(), "one point has no slope");
    }

    #[test]
    fn checks_fail_on_a_skip_a_lost_frame_or_an_uncounted_fault() {
        let mut r = SoakReport::default();
        r.node.pipeline.frames_decided = 100;
        r.faults.push(Fault {
            name: FaultKind::GarbageCdr.name().into(),
            messages: 10,
            counted: [("decode_errors".to_string(), 10)].into(),
            decided_after: 5,
            ..Default::default()
        });
        assert!(checks(&r, 100).iter().all(|c| c.1));
        assert!(
            !checks(&r, 101).iter().all(|c| c.1),
            "a frame neither decided nor counted"
        );
        r.steady_frames_skipped = 1;
        assert!(!checks(&r, 100).iter().all(|c| c.1));
        r.steady_frames_skipped = 0;
        r.faults[0].counted.insert("decode_errors".into(), 9);
        assert!(
            !checks(&r, 100).iter().all(|c| c.1),
            "a garbage message not counted"
        );
        r.faults[0].counted.insert("decode_errors".into(), 10);
        r.faults[0].decided_after = 0;
        assert!(
            !checks(&r, 100).iter().all(|c| c.1),
            "the node stopped deciding"
        );
    }
}
