//! `owas node`: the ROS 2 node.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;

use super::{SetArgs, Shorthands};
use owas::config::RuntimeConfig;
use owas::runtime::Runtime;

/// Arguments of `owas node`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Runtime config (YAML, e.g. config/bimacs.yaml); its `node:` section configures the node.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub sets: SetArgs,
    /// Model file (shorthand for `--set model=PATH`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Node name (shorthand for `--set node.name=NAME`).
    #[arg(long)]
    pub name: Option<String>,
    /// Node namespace (shorthand for `--set node.namespace=NS`).
    #[arg(long)]
    pub namespace: Option<String>,
    /// Topic remap `from:=to` (repeatable; added to `node.remap`).
    #[arg(long = "remap", value_name = "FROM:=TO")]
    pub remap: Vec<String>,
    /// DDS domain, before ROS_DOMAIN_ID (shorthand for `--set node.domain_id=N`).
    #[arg(long)]
    pub domain_id: Option<u16>,
    /// Print the effective node config as YAML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// ROS 2 arguments, as `ros2 run` and launch files pass them (everything after it):
    /// `-p NAME:=VALUE`, `--params-file FILE` (ROS 2 YAML parameters, as `ros2 param dump`
    /// writes them), `-r FROM:=TO`, `-r __node:=NAME`, `-r __ns:=NS`. Parameter names are
    /// the config's dotted keys (`ros2 param list /owas`); applied after `--set`.
    #[arg(long = "ros-args", num_args = 0.., allow_hyphen_values = true, value_name = "ARGS")]
    pub ros_args: Option<Vec<String>>,
}

/// The runtime config with the command line applied.
pub fn effective_config(args: &Args) -> anyhow::Result<RuntimeConfig> {
    let flags = Shorthands::default()
        .flag("model", args.model.as_ref())?
        .flag("node.name", args.name.as_ref())?
        .flag("node.namespace", args.namespace.as_ref())?
        .flag("node.domain_id", args.domain_id)?;
    let mut cfg: RuntimeConfig = args.sets.load(args.config.as_deref(), flags)?;
    let mut ros_remaps = Vec::new();
    if let Some(ros) = &args.ros_args {
        // A parameters file picks its sections by the node's name, so the name comes first.
        let r = owas::ros::args::parse_ros_args(ros, &cfg.node.name, &cfg.node.namespace)?;
        let mut sets = args.sets.set.clone();
        let flags = Shorthands::default()
            .flag("model", args.model.as_ref())?
            .flag("node.name", args.name.as_ref())?
            .flag("node.namespace", args.namespace.as_ref())?
            .flag("node.domain_id", args.domain_id)?;
        for (key, value) in r.sets {
            sets.push(owas::config::Override::new(&key, value)?);
        }
        if let Some(name) = &r.name {
            sets.push(owas::config::Override::new("node.name", name)?);
        }
        if let Some(ns) = &r.namespace {
            sets.push(owas::config::Override::new("node.namespace", ns)?);
        }
        cfg = super::SetArgs { set: sets }.load(args.config.as_deref(), flags)?;
        ros_remaps = r.remaps;
    }
    let n = &mut cfg.node;
    n.add_remaps(args.remap.iter().map(String::as_str))?;
    n.add_remaps(ros_remaps.iter().map(String::as_str))?;
    if n.frame_id.is_empty() {
        n.frame_id = cfg.frame_id.clone();
    }
    cfg.node.validate()?;
    Ok(cfg)
}

/// Runs `owas node` until SIGINT or SIGTERM.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = effective_config(&args)?;
    if args.print_config {
        print!("{}", serde_norway::to_string(&cfg.node)?);
        return Ok(());
    }
    if cfg.protocol != owas::config::Protocol::Online {
        anyhow::bail!(
            "protocol: {} decides whole sequences at once (replay and eval only); the node runs \
             the online protocol",
            cfg.protocol.name()
        );
    }
    let rt = Runtime::load(&cfg, None)?;
    let pipeline = rt.pipeline()?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())
            .with_context(|| format!("installing the handler for signal {sig}"))?;
    }
    let report = owas::ros::run_node(&cfg.node, &rt.layout, pipeline, stop, None)?;
    eprintln!("{}", serde_json::to_string(&report)?);
    Ok(())
}
