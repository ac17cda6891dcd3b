//! Publishing a bag on DDS: its inputs (skeleton, objects) and owas's outputs (actions,
//! segments), so `/owas/actions` can be echoed, plotted or recorded without a robot.
//!
//! `owas replay --publish` calls [`publish_bag`] on each output bag it wrote (those hold the
//! copied inputs and the decisions, with the log times at which the node would have sent
//! them), so what appears on the wire is what the node would have published.

use std::path::Path;
use std::time::{Duration, Instant};

use ros2_client::Publisher;
use serde::{Deserialize, Serialize};

use crate::bag::{BagReader, Decoded};
use crate::error::Result;
use crate::msg::{ActionSegment, ActionSegmentation, Objects, Skeleton};

use super::{new_node, publisher, spawn_spinner, NodeConfig};

/// How to publish a bag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PublishOptions {
    /// Playback speed: 1 = the bag's own timing, 2 = twice as fast, 0 = as fast as possible.
    pub speed: f64,
    /// Longest wait for a first subscriber before publishing anyway, seconds (volatile QoS:
    /// what is sent before a subscriber matched is lost).
    pub wait_for_subscriber_s: f64,
    /// Publish the inputs (skeleton, objects) too, not only the outputs.
    pub inputs: bool,
}

impl Default for PublishOptions {
    fn default() -> Self {
        PublishOptions {
            speed: 1.0,
            wait_for_subscriber_s: 5.0,
            inputs: true,
        }
    }
}

/// What [`publish_bag`] sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PublishStats {
    /// Skeleton messages published.
    pub skeletons: u64,
    /// Objects messages published.
    pub objects: u64,
    /// `/owas/actions` messages published.
    pub actions: u64,
    /// `/owas/segments` messages published.
    pub segments: u64,
    /// Messages of other topics, not published.
    pub other: u64,
    /// Messages that failed to decode or publish.
    pub errors: u64,
}

/// Publishes a bag's skeleton, objects, actions and segments messages on the topics of `cfg`
/// (remaps applied), on `cfg`'s DDS domain, paced by log time (see [`PublishOptions`]).
pub fn publish_bag(bag: &Path, cfg: &NodeConfig, opts: &PublishOptions) -> Result<PublishStats> {
    cfg.validate()?;
    let ctx = super::context(cfg.domain()?)?;
    let mut node = new_node(&ctx, &cfg.namespace, &format!("{}_replay", cfg.name))?;
    let _spinner = spawn_spinner(&mut node)?;
    let t = &cfg.topics;
    let q = &cfg.output_qos;
    let skel: Publisher<Skeleton> = publisher(&mut node, &cfg.resolve(&t.skeleton), q)?;
    let objs: Publisher<Objects> = publisher(&mut node, &cfg.resolve(&t.objects), q)?;
    let acts: Publisher<ActionSegmentation> = publisher(&mut node, &cfg.resolve(&t.actions), q)?;
    let segs: Publisher<ActionSegment> = publisher(&mut node, &cfg.resolve(&t.segments), q)?;

    let wait = Duration::from_secs_f64(opts.wait_for_subscriber_s.max(0.0));
    let matched = super::wait_until(wait, || {
        acts.get_subscription_count(&node) > 0
            || (opts.inputs && skel.get_subscription_count(&node) > 0)
    });
    if !matched {
        tracing::warn!(
            "no subscriber after {:.1} s; publishing anyway",
            wait.as_secs_f64()
        );
    }

    let mut st = PublishStats::default();
    let mut first: Option<(u64, Instant)> = None;
    for m in BagReader::open(bag)? {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                st.errors += 1;
                tracing::warn!("{}: {e}", bag.display());
                // The reader goes on after damage with what is still readable.
                continue;
            }
        };
        if opts.speed > 0.0 {
            let (t0, w0) = *first.get_or_insert((m.log_time_ns, Instant::now()));
            let due = w0
                + Duration::from_secs_f64(
                    m.log_time_ns.saturating_sub(t0) as f64 * 1e-9 / opts.speed,
                );
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let ok = match m.msg {
            Decoded::Skeleton(s) if opts.inputs => {
                st.skeletons += 1;
                skel.publish(s).is_ok()
            }
            Decoded::Objects(o) if opts.inputs => {
                st.objects += 1;
                objs.publish(o).is_ok()
            }
            Decoded::Actions(a) => {
                st.actions += 1;
                acts.publish(a).is_ok()
            }
            Decoded::Segment(s) => {
                st.segments += 1;
                segs.publish(s).is_ok()
            }
            _ => {
                st.other += 1;
                true
            }
        };
        if !ok {
            st.errors += 1;
        }
    }
    // Reliable samples still in flight are delivered by the DDS thread; give it a moment.
    std::thread::sleep(Duration::from_millis(300));
    tracing::info!(
        bag = %bag.display(),
        actions = st.actions,
        skeletons = st.skeletons,
        "bag published"
    );
    Ok(st)
}
