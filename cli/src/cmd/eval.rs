//! `owas eval`: the paper's protocol in one command.
//!
//! The test takes (split `test` in the bags' metadata; every bag when none states a split) are
//! run through the replay's code, i.e. the same online [`owas::stream::Pipeline`] the node
//! runs, take after take, without writing output bags. One implementation serves the replay,
//! the node and the evaluation, so the numbers are the ones a robot gets with the same config.
//! The metrics then cover the closed-set test (arg-max over the known classes on known-class
//! frames), the open-set test (novel frames read as "unknown"), segmental F1, AUROC, and the
//! OOD test with K-means, M = the number of novel classes, on the novel frames (oracle) and on
//! the flagged frames (end-to-end). `--hop` trades the node's latency setting for speed:
//! `--hop` equal to the window decides every frame from one non-overlapping window.

use std::path::PathBuf;

use super::{SetArgs, Shorthands};
use owas::config::{Protocol, RuntimeConfig};
use owas::metrics::TABLE_HEADER;
use owas::replay::{replay_each, test_bags, ReplayOptions};
use owas::report;
use owas::runtime::Runtime;
use owas::train::find_bags;

/// Arguments of `owas eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model file (shorthand for `--set model=PATH`).
    #[arg(long, short)]
    pub model: Option<PathBuf>,
    /// Folder of bags (searched recursively); its test-split takes are evaluated.
    #[arg(long, short)]
    pub data: PathBuf,
    /// Runtime config (YAML); defaults apply without it.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub sets: SetArgs,
    /// Folder for report.json, report.md and plots/.
    #[arg(long, short, default_value = "eval_out")]
    pub out: PathBuf,
    /// Evaluate every bag, not only the test split.
    #[arg(long)]
    pub all: bool,
    /// Pipeline window in frames (shorthand for `--set pipeline.window=N`).
    #[arg(long)]
    pub window: Option<usize>,
    /// Pipeline hop, frames between inferences (shorthand for `--set pipeline.hop=N`).
    #[arg(long)]
    pub hop: Option<usize>,
    /// Novelty threshold (shorthand for `--set novelty.threshold=X`).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Protocol: online (the node's pipeline, frame by frame), offline (the paper's: each
    /// sequence through the model at once) or both (the report and plots are the online
    /// protocol's; report.json and report.md carry both Table I rows).
    #[arg(long, value_enum, default_value_t = ProtocolArg::Both)]
    pub protocol: ProtocolArg,
    /// Do not draw plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Keep features for at most this many labelled frames (0 = no limit). Beyond it, the
    /// ACC_OOD variants, the estimate of M and the t-SNE plot run on a fixed sample of whole
    /// sequences (the report says which share), so the memory the features take stays
    /// bounded on any corpus.
    #[arg(long, value_name = "N", default_value_t = owas::replay::DEFAULT_FEATURE_FRAMES)]
    pub feature_frames: usize,
    /// Exit 0 when damaged bags were salvaged (every bag readable); without it, any damaged
    /// or unreadable bag makes the command fail after all outputs are written.
    #[arg(long)]
    pub allow_damaged: bool,
    /// Threads that compute the model ahead of the in-order replay (0 = one per core). The
    /// results are the same for any number.
    #[arg(long, short = 'j', value_name = "N", default_value_t = 0)]
    pub jobs: usize,
    /// Table I: evaluate the system of each of these training configs (its
    /// `<output>/best.safetensors`, trained first when missing) on `--data` (whose `train/`
    /// and `val/` folders, when present, are the training data) and write `table.md` and
    /// `table.json` to `--out`, with each system's report in `<out>/<system>/`.
    #[arg(long, num_args = 1.., value_name = "TRAIN_CONFIG", conflicts_with = "model")]
    pub table: Vec<PathBuf>,
    /// With --table: an override for every training config (e.g.
    /// `--train-set optim.epochs=5`), after the data set's splits.
    #[arg(long = "train-set", value_name = "KEY=VALUE", value_parser = super::parse_override)]
    pub train_set: Vec<owas::config::Override>,
    /// With --table: train every system again, even where its model exists.
    #[arg(long)]
    pub retrain: bool,
    /// With --table: each system's training output goes to `RUNS/<system>/` instead of its
    /// config's `output`.
    #[arg(long, value_name = "RUNS")]
    pub runs: Option<PathBuf>,
}

/// `--protocol`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProtocolArg {
    /// The node's pipeline.
    Online,
    /// Whole sequences.
    Offline,
    /// Both, online first.
    Both,
}

impl ProtocolArg {
    fn protocols(self) -> &'static [Protocol] {
        match self {
            ProtocolArg::Online => &[Protocol::Online],
            ProtocolArg::Offline => &[Protocol::Offline],
            ProtocolArg::Both => &[Protocol::Online, Protocol::Offline],
        }
    }
}

/// Runs `owas eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let flags = Shorthands::default()
        .flag("model", args.model.as_ref())?
        .flag("pipeline.window", args.window)?
        .flag("pipeline.hop", args.hop)?
        .flag("novelty.threshold", args.threshold)?;
    // A table's systems take the same runtime overrides, each after its own model.
    let mut runtime_sets = flags.0.clone();
    runtime_sets.extend(args.sets.set.iter().cloned());
    let mut cfg: RuntimeConfig = args.sets.load(args.config.as_deref(), flags)?;
    let protocols = args.protocol.protocols();
    cfg.protocol = protocols[0];
    let feature_frames = (args.feature_frames > 0).then_some(args.feature_frames);
    let all = find_bags(std::slice::from_ref(&args.data))?;
    let bags = if args.all {
        all.clone()
    } else {
        test_bags(&all)?
    };
    if bags.is_empty() {
        anyhow::bail!(
            "no test bags under {} ({} bags in all; --all evaluates every bag)",
            args.data.display(),
            all.len()
        );
    }
    if !args.table.is_empty() {
        super::table::run(&super::table::TableRequest {
            configs: &args.table,
            data: &args.data,
            bags: &bags,
            runtime_config: args.config.as_deref(),
            runtime_sets: &runtime_sets,
            train_sets: &args.train_set,
            retrain: args.retrain,
            runs: args.runs.as_deref(),
            protocols,
            out: &args.out,
            feature_frames,
            jobs: args.jobs,
        })?;
        return Ok(());
    }
    let points = if args.no_plots {
        0
    } else {
        report::DEFAULT_TSNE_POINTS
    };
    let rep = evaluate(
        &cfg,
        protocols,
        &bags,
        &args.out,
        points,
        feature_frames,
        args.jobs,
    )?;
    let verdict = report::damage_verdict(&rep, args.allow_damaged);
    let Some(m) = &rep.metrics else {
        if let Some(msg) = verdict {
            anyhow::bail!("no ground truth to evaluate (/owas/labels); {msg}");
        }
        anyhow::bail!("the test bags carry no ground truth (/owas/labels): nothing to evaluate");
    };
    let name = std::path::Path::new(&rep.model.path)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    println!(
        "{} test sequences ({}), {} labelled frames ({} known, {} novel)",
        rep.sequences.len(),
        rep.totals.bag_counts(),
        m.frames,
        m.known_frames,
        m.novel_frames
    );
    println!("model | protocol | {TABLE_HEADER} | ACC_OOD e2e | h e2e");
    let own = [rep.protocol_metrics()];
    let rows = if rep.protocols.is_empty() {
        &own[..]
    } else {
        &rep.protocols[..]
    };
    let opt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
    for pm in rows {
        if let Some(pm_m) = &pm.metrics {
            println!(
                "{name} | {} | {} | {} | {}",
                pm.protocol.name(),
                pm_m.table_row(),
                opt(pm_m.acc_ood_e2e),
                opt(pm_m.h_score_e2e)
            );
        }
    }
    println!("edit {:.2} ({} protocol)", m.edit, rep.protocol.name());
    println!("report in {}", args.out.join("report.md").display());
    if let Some(msg) = verdict {
        anyhow::bail!(msg);
    }
    Ok(())
}

/// Evaluates `bags` under `protocols` (the first one's report, plots when `points > 0`, the
/// others' Table I rows beside it) and writes report.json and report.md to `out`; `jobs` as
/// `--jobs`.
pub fn evaluate(
    cfg: &RuntimeConfig,
    protocols: &[Protocol],
    bags: &[PathBuf],
    out: &std::path::Path,
    points: usize,
    feature_frames: Option<usize>,
    jobs: usize,
) -> anyhow::Result<report::EvalReport> {
    let mut cfg = cfg.clone();
    cfg.protocol = protocols.first().copied().unwrap_or(Protocol::Online);
    let rt = Runtime::load(&cfg, None)?;
    tracing::info!(bags = bags.len(), "evaluating");
    let opts = ReplayOptions {
        out_dir: None,
        keep_features: true,
        keep_logits: false,
        // The report builder applies the budget.
        feature_frames: None,
        progress: crate::progress::Bars::shared(),
        rosbag2: false,
        jobs: owas::replay::jobs_or_cores(jobs),
    };
    // Each bag's result is digested as it comes: memory holds the sequences' summaries and
    // the features the budget keeps, not every frame.
    let mut builder = report::ReportBuilder::new(&rt, feature_frames, points > 0);
    replay_each(&rt, bags, &opts, |r| builder.add(r))?;
    // The other protocols over the same bags: their Table I rows join the report.
    let mut others = Vec::new();
    for &p in protocols.iter().skip(1) {
        let mut c = cfg.clone();
        c.protocol = p;
        if p == Protocol::Offline
            && c.novelty.threshold.is_none()
            && rt.meta.offline_thresholds.is_empty()
        {
            tracing::warn!(
                "{} has no offline-protocol threshold (calibrated before there was one): only \
                 the online protocol is evaluated; `owas calibrate` adds it",
                rt.model_path.display()
            );
            continue;
        }
        let rt_p = Runtime::load(&c, None)?;
        tracing::info!(protocol = p.name(), "evaluating");
        let mut b = report::ReportBuilder::new(&rt_p, feature_frames, false);
        replay_each(&rt_p, bags, &opts, |r| b.add(r))?;
        others.push(b.finish(0)?.0.protocol_metrics());
    }
    let (r, figures) = report::write_built(out, builder, points, &others)?;
    if !figures.is_empty() {
        crate::plot::draw_all(out, &figures)?;
    }
    Ok(r)
}
