//! `owas synth`: write the synthetic open-world benchmark as MCAP bags, and run the
//! nearest-centroid baseline and the novel-class separation check on it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use super::{SetArgs, Shorthands};
use owas::data::baseline::{self, BaselineReport};
use owas::data::separation::{self, SeparationReport};
use owas::data::synth::{self, SynthConfig};
use owas::fsutil::write_atomic;
use owas::layout::Layout;

/// Arguments of `owas synth`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Layout to generate (shorthand for `--set layout=NAME`); default: the config's, else
    /// bimacs. Keys that the config and the overrides leave out take this layout's defaults.
    #[arg(long)]
    pub layout: Option<String>,
    /// Output folder: `<split>/<take>.mcap` (or rosbag2 directories) and `manifest.json`
    /// are written there.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// YAML config (see `config/synth_<layout>.yaml`); missing keys take the layout defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Master seed (shorthand for `--set seed=N`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Number of subjects (shorthand for `--set subjects=N`).
    #[arg(long)]
    pub subjects: Option<usize>,
    /// Recordings per task and subject (shorthand for `--set takes_per_task=N`).
    #[arg(long)]
    pub takes_per_task: Option<usize>,
    /// Comma-separated task names to generate (default: all; shorthand for
    /// `--set tasks=[a,b]`).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Option<Vec<String>>,
    #[command(flatten)]
    pub sets: SetArgs,
    /// Replace an existing output folder's contents.
    #[arg(long)]
    pub force: bool,
    /// Run the nearest-centroid baseline and the novel-class separation check on a data set
    /// folder (default: the `--out` folder after generating it) and write `baseline.json` there.
    #[arg(long, num_args = 0..=1, value_name = "DIR")]
    pub baseline: Option<Option<PathBuf>>,
    /// Print the effective config as YAML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Write each take as a rosbag2 directory (`<split>/<take>/<take>_0.mcap` with a
    /// `metadata.yaml`, what `ros2 bag info` and `ros2 bag play` open).
    #[arg(long)]
    pub rosbag2: bool,
}

/// Runs `owas synth`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = effective_config(&args)?;
    if args.print_config {
        print!("{}", serde_norway::to_string(&cfg)?);
        return Ok(());
    }
    if let Some(out) = &args.out {
        generate_to(&cfg, out, args.force, args.rosbag2)?;
    }
    match (&args.baseline, &args.out) {
        (Some(Some(dir)), _) => run_baseline(dir, &cfg.layout)?,
        (Some(None), Some(out)) => run_baseline(out, &cfg.layout)?,
        (Some(None), None) => bail!("--baseline needs a folder (or --out)"),
        (None, None) => bail!("nothing to do: give --out DIR (and/or --baseline DIR)"),
        (None, Some(_)) => {}
    }
    Ok(())
}

fn effective_config(args: &Args) -> anyhow::Result<SynthConfig> {
    let flags = Shorthands::default()
        .flag("layout", args.layout.as_ref())?
        .flag("seed", args.seed)?
        .flag("subjects", args.subjects)?
        .flag("takes_per_task", args.takes_per_task)?
        .flag("tasks", args.tasks.as_ref())?;
    args.sets.load(args.config.as_deref(), flags)
}

/// Generates the whole plan into `out`, with a progress bar, and writes `manifest.json`;
/// `rosbag2`: each take as a rosbag2 directory.
pub fn generate_to(
    cfg: &SynthConfig,
    out: &Path,
    force: bool,
    rosbag2: bool,
) -> anyhow::Result<()> {
    let manifest_path = out.join("manifest.json");
    if manifest_path.exists() && !force {
        bail!(
            "{} already holds a data set (use --force to replace it)",
            out.display()
        );
    }
    for split in ["train", "val", "test"] {
        let d = out.join(split);
        if force && d.is_dir() {
            for e in std::fs::read_dir(&d)? {
                let p = e?.path();
                if p.extension().is_some_and(|x| x == "mcap") {
                    std::fs::remove_file(&p)?;
                } else if owas::bag::rosbag2::is_directory(&p) {
                    std::fs::remove_dir_all(&p)?;
                }
            }
        }
    }
    let layout = Layout::by_name(&cfg.layout)?;
    let specs = synth::plan(cfg)?;
    let bar = ProgressBar::new(specs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {wide_msg}")
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("synth {}", cfg.layout));
    let mut entries = vec![];
    let mut frames_by_split: BTreeMap<&str, u64> = BTreeMap::new();
    let mut class_frames: BTreeMap<&str, Vec<u64>> = BTreeMap::new();
    for spec in &specs {
        let take = synth::generate_take(cfg, spec)?;
        let split = spec.split.as_str();
        let dir = out.join(split);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        bar.set_message(take.name.clone());
        let rel = if rosbag2 {
            let d = out.join(split).join(&take.name);
            std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
            let file = owas::bag::rosbag2::directory_file(&d);
            owas::bag::write_take(&file, &take)?;
            owas::bag::rosbag2::write_directory_metadata(&file)?;
            format!("{split}/{}", take.name)
        } else {
            let rel = format!("{split}/{}.mcap", take.name);
            owas::bag::write_take(&out.join(&rel), &take)?;
            rel
        };
        let n = take.skeletons.len() as u64;
        *frames_by_split.entry(split).or_default() += n;
        let counts = class_frames
            .entry(split)
            .or_insert_with(|| vec![0; layout.num_classes()]);
        for l in &take.labels {
            if let Some(c) = usize::try_from(l.label_id)
                .ok()
                .and_then(|c| counts.get_mut(c))
            {
                *c += 1;
            }
        }
        entries.push(json!({
            "name": take.name,
            "file": rel,
            "split": split,
            "subject": spec.subject,
            "task": spec.task,
            "take": spec.take,
            "hand": spec.hand,
            "novel_variant": spec.novel_variant,
            "frames": n,
            "seconds": n as f64 / layout.fps,
        }));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let class_frames: BTreeMap<&str, BTreeMap<&str, u64>> = class_frames
        .into_iter()
        .map(|(s, v)| {
            let m = v
                .iter()
                .enumerate()
                .filter(|(_, &n)| n > 0)
                .map(|(c, &n)| (layout.class_names[c].as_str(), n))
                .collect();
            (s, m)
        })
        .collect();
    let manifest = json!({
        "generator": synth::GENERATOR_VERSION,
        "layout": cfg.layout,
        "fps": layout.fps,
        "unit": layout.unit,
        "seed": cfg.seed,
        "config": cfg,
        "novel_classes": layout.novel_classes.iter().map(|&c| layout.class_names[c].clone()).collect::<Vec<_>>(),
        "frames": frames_by_split,
        "class_frames": class_frames,
        "takes": entries,
    });
    write_atomic(
        &manifest_path,
        serde_json::to_string_pretty(&manifest)? + "\n",
    )?;
    tracing::info!(takes = specs.len(), out = %out.display(), "synthetic data set written");
    Ok(())
}

fn run_baseline(dir: &Path, layout_arg: &str) -> anyhow::Result<()> {
    // The manifest names the layout; without one, trust --layout.
    let layout_name = std::fs::read_to_string(dir.join("manifest.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("layout").and_then(|l| l.as_str()).map(str::to_string))
        .unwrap_or_else(|| layout_arg.to_string());
    let layout = Layout::by_name(&layout_name)?;
    let report: BaselineReport = baseline::evaluate_dir(&layout, dir)?;
    let sep: SeparationReport = separation::evaluate_dir(&layout, dir)?;
    let mut doc = serde_json::to_value(&report)?;
    if let Some(m) = doc.as_object_mut() {
        m.insert("separation".into(), serde_json::to_value(&sep)?);
    }
    let text = serde_json::to_string_pretty(&doc)? + "\n";
    write_atomic(&dir.join("baseline.json"), &text)?;
    let pct = |c: &baseline::Count| {
        if c.total == 0 {
            "n/a".to_string()
        } else {
            format!("{:.1} %", 100.0 * c.rate())
        }
    };
    println!(
        "nearest-centroid baseline ({}): test ID frame accuracy {} ({} frames), all test frames {} ({} frames); train {}, val {}",
        layout.name,
        pct(&report.test.id),
        report.test.id.total,
        pct(&report.test.all),
        report.test.all.total,
        pct(&report.train.id),
        pct(&report.val.id),
    );
    println!(
        "novel-class separation ({}; per-window motion statistics, nearest-centroid, balanced, leave-one-recording-out):",
        layout.name
    );
    for n in &sep.novel {
        println!(
            "  {:<18} nearest known {:<20} pairwise {:5.1} % (novel {:5.1} %, known {:5.1} %; {} vs {} windows); hardest {} {:.1} %",
            n.novel,
            n.nearest_known,
            100.0 * n.pairwise_accuracy,
            100.0 * n.novel_recall,
            100.0 * n.known_recall,
            n.novel_windows,
            n.known_windows,
            n.hardest_known,
            100.0 * n.hardest_accuracy,
        );
    }
    for n in &sep.too_few_recordings {
        println!("  {n:<18} in fewer than two recordings: not scored");
    }
    Ok(())
}
