//! `owas replay`: the online pipeline over bags, with output bags, a summary and, when the bags
//! carry ground truth, an evaluation report with plots.

use std::path::PathBuf;

use anyhow::Context;

use super::{SetArgs, Shorthands};
use owas::config::RuntimeConfig;
use owas::replay::{replay_each, ReplayOptions};
use owas::report;
use owas::runtime::Runtime;
use owas::train::find_bags;

/// Arguments of `owas replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Bags, or folders searched recursively for `*.mcap`, replayed in sorted order.
    #[arg(required = true, value_name = "BAG_OR_DIR")]
    pub inputs: Vec<PathBuf>,
    /// Model file (shorthand for `--set model=PATH`).
    #[arg(long, short)]
    pub model: Option<PathBuf>,
    /// Runtime config (YAML, see config/bimacs.yaml); defaults apply without it.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub sets: SetArgs,
    /// Output folder: one output bag per input (inputs copied, plus /owas/actions and
    /// /owas/segments), report.json, report.md and plots/.
    #[arg(long, short, default_value = "replay_out")]
    pub out: PathBuf,
    /// Also write one CSV row per frame to this file.
    #[arg(long, value_name = "frames.csv")]
    pub export_frames: Option<PathBuf>,
    /// Also write the feature vector of every labelled frame, with its truth, novelty score,
    /// flag and pseudo-class, to this safetensors file (for numpy or PyTorch).
    #[arg(long, value_name = "features.safetensors")]
    pub export_features: Option<PathBuf>,
    /// Keep features for at most this many labelled frames (0 = no limit), as
    /// `owas eval --feature-frames`: beyond it the report's clustering metrics and t-SNE run
    /// on a fixed sample of whole takes. `--export-features` keeps them all.
    #[arg(long, value_name = "N", default_value_t = owas::replay::DEFAULT_FEATURE_FRAMES)]
    pub feature_frames: usize,
    /// Novelty threshold, novel iff score > threshold (shorthand for
    /// `--set novelty.threshold=X`).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Do not draw plots (the report is still written).
    #[arg(long)]
    pub no_plots: bool,
    /// Most points in the t-SNE plot.
    #[arg(long, default_value_t = report::DEFAULT_TSNE_POINTS)]
    pub tsne_points: usize,
    /// Afterwards, publish each bag's inputs and owas's outputs on DDS (topics and QoS from the
    /// config's `node:` section), so `/owas/actions` can be echoed without a robot.
    #[arg(long)]
    pub publish: bool,
    /// Write each output bag as a rosbag2 directory (NAME/NAME_0.mcap with a metadata.yaml,
    /// what `ros2 bag info` and `ros2 bag play` open) instead of a bare .mcap file.
    #[arg(long)]
    pub rosbag2: bool,
    /// Playback speed for --publish: 1 = the bag's timing, 0 = as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Exit 0 when damaged bags were salvaged (every bag readable); without it, any damaged
    /// or unreadable bag makes the command fail after all outputs are written.
    #[arg(long)]
    pub allow_damaged: bool,
    /// Threads that compute the model ahead of the in-order replay (0 = one per core). The
    /// results are the same for any number.
    #[arg(long, short = 'j', value_name = "N", default_value_t = 0)]
    pub jobs: usize,
}

/// Runs `owas replay`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let flags = Shorthands::default()
        .flag("model", args.model.as_ref())?
        .flag("novelty.threshold", args.threshold)?;
    let cfg: RuntimeConfig = args.sets.load(args.config.as_deref(), flags)?;
    let rt = Runtime::load(&cfg, None)?;
    let bags = find_bags(&args.inputs)?;
    if bags.is_empty() {
        anyhow::bail!("no *.mcap bags in {:?}", args.inputs);
    }
    // `--export-features` writes every labelled frame's feature, and the report then covers
    // them all too.
    let feature_frames =
        (args.export_features.is_none() && args.feature_frames > 0).then_some(args.feature_frames);
    let opts = ReplayOptions {
        out_dir: Some(args.out.clone()),
        keep_features: true,
        keep_logits: false,
        // The report builder applies the budget.
        feature_frames: None,
        progress: crate::progress::Bars::shared(),
        rosbag2: args.rosbag2,
        jobs: owas::replay::jobs_or_cores(args.jobs),
    };
    // Each bag's result is digested as it comes (report, frame and feature exports), so that
    // memory does not hold every frame of the run.
    let mut builder = report::ReportBuilder::new(&rt, feature_frames, !args.no_plots);
    let mut frames_csv = match &args.export_frames {
        Some(p) => Some(
            report::FramesCsv::create(p, &rt)
                .with_context(|| format!("exporting frames to {}", p.display()))?,
        ),
        None => None,
    };
    let mut features = args
        .export_features
        .as_ref()
        .map(|_| report::FeaturesExport::new(&rt));
    let mut output_bags = Vec::new();
    replay_each(&rt, &bags, &opts, |r| {
        if let Some(w) = frames_csv.as_mut() {
            w.write(&r)?;
        }
        if let Some(x) = features.as_mut() {
            x.add(&r)?;
        }
        output_bags.extend(r.output_bag.clone());
        builder.add(r)
    })?;
    if let (Some(w), Some(csv)) = (frames_csv, &args.export_frames) {
        w.finish()
            .with_context(|| format!("exporting frames to {}", csv.display()))?;
    }
    if let (Some(x), Some(path)) = (features, &args.export_features) {
        x.write(path)
            .with_context(|| format!("exporting features to {}", path.display()))?;
    }
    let points = if args.no_plots { 0 } else { args.tsne_points };
    let (rep, figures) = report::write_built(&args.out, builder, points, &[])?;
    if !figures.is_empty() {
        crate::plot::draw_all(&args.out, &figures)?;
    }
    print!("{}", report::summary(&rep));
    println!("outputs in {}", args.out.display());
    if args.publish {
        let opts = owas::ros::publish::PublishOptions {
            speed: args.speed,
            ..Default::default()
        };
        for bag in &output_bags {
            let st = owas::ros::publish::publish_bag(bag, &cfg.node, &opts)
                .with_context(|| format!("publishing {}", bag.display()))?;
            println!(
                "published {}: {} skeleton, {} objects, {} actions, {} segments messages",
                bag.display(),
                st.skeletons,
                st.objects,
                st.actions,
                st.segments
            );
        }
    }
    if let Some(msg) = report::damage_verdict(&rep, args.allow_damaged) {
        anyhow::bail!(msg);
    }
    Ok(())
}
