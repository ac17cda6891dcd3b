//! `owas bench`: forward latency (candle model and fast eval path), training step, SGEMM,
//! optionally side by side with the PyTorch reference in the same run.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context};
use clap::Subcommand;
use serde_json::{json, Value};

use crate::bench::{
    self as owas_bench, sgemm_gflops, ForwardCase, ForwardRound, Stats, TrainCase, TRAIN_N,
};
use owas::model::DecoderKind;

/// The PyTorch side, embedded so that the binary needs only the reference sources and a venv.
const TORCH_SCRIPT: &str = include_str!("../../../scripts/torch_bench.py");

/// Arguments of `owas bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: Option<What>,
    /// Run everything: forward (EPGCN at V=26 and V=50, PGCN at V=26), training step, SGEMM.
    #[arg(long, global = true)]
    pub all: bool,
    /// Time the PyTorch reference in the same run, interleaved, and print owas/PyTorch ratios.
    #[arg(long, global = true)]
    pub with_pytorch: bool,
    /// Run PyTorch with `OMP_WAIT_POLICY=PASSIVE` (its better figure on a loaded machine)
    /// instead of its own defaults.
    #[arg(long, global = true)]
    pub torch_passive: bool,
    /// Interleaved rounds per forward configuration.
    #[arg(long, global = true, default_value_t = 3)]
    pub rounds: usize,
    /// Threads for owas (and PyTorch always uses 2).
    #[arg(long, global = true, default_value_t = 2)]
    pub threads: usize,
    /// Python of the reference venv (default: $OWAS_REF_PYTHON, else /work/venvs/ref/bin/python,
    /// as made by scripts/ref_venv.sh).
    #[arg(long, global = true)]
    pub python: Option<PathBuf>,
    /// Directory of the PyTorch reference (epgcn.py, losses.py); default: $OWAS_REFERENCE_DIR,
    /// else ../shared/reference next to the working directory or the source tree.
    #[arg(long, global = true)]
    pub reference_dir: Option<PathBuf>,
    /// Also write all figures as JSON here.
    #[arg(long, global = true)]
    pub json: Option<PathBuf>,
}

/// What to benchmark.
#[derive(Debug, Subcommand)]
pub enum What {
    /// Forward latency at N=1, T=120 (full size).
    Forward(ForwardArgs),
    /// One training step at N=16, T=120, V=26 (full-size EPGCN).
    Train(TrainArgs),
    /// A 2048³ SGEMM through the same GEMM kernels.
    Sgemm,
    /// The node's end-to-end latency over DDS (full-size EPGCN): only inside a loopback-only
    /// network namespace (e.g. `scripts/ci_ros.sh --bench`), so not part of --all.
    Node(NodeArgs),
    /// The node soaked for an hour (default) with the shipped model at 15 fps, with faults
    /// injected, reported per block: only inside a loopback-only network namespace, so not
    /// part of --all.
    Soak(SoakArgs),
    /// Offline throughput and peak memory: `owas eval` over the corpus and over copies of it,
    /// one process each; with --with-pytorch, the reference model over the same windows.
    Replay(ReplayArgs),
}

/// Arguments of `owas bench replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// Runtime config given to `owas eval`.
    #[arg(long, default_value = "config/bimacs.yaml")]
    pub config: PathBuf,
    /// Model file [default: the config's].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Folder of bags; its test split is evaluated, as by `owas eval`.
    #[arg(long, default_value = "bags/bimacs")]
    pub data: PathBuf,
    /// Corpus multiples, each run in its own process.
    #[arg(long, num_args = 1.., default_values_t = [1usize, 10])]
    pub scales: Vec<usize>,
    /// Batch sizes of the PyTorch reference's inference.
    #[arg(long, num_args = 1.., default_values_t = [1usize, 16])]
    pub torch_batches: Vec<usize>,
    /// Also write the Markdown report here.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// `owas eval --feature-frames` for every run [default: eval's].
    #[arg(long, value_name = "N")]
    pub feature_frames: Option<usize>,
    /// `owas eval --jobs` values, each run at every scale (0 = one per core).
    #[arg(long, num_args = 1.., default_values_t = [1usize, 0])]
    pub jobs: Vec<usize>,
}

/// Runs `owas bench replay`: prints the Markdown report, and the figures as JSON with `--json`.
fn replay_bench(ra: &ReplayArgs, args: &Args) -> anyhow::Result<()> {
    let opts = crate::bench::replay::ReplayOptions {
        config: ra.config.clone(),
        model: ra.model.clone(),
        data: ra.data.clone(),
        scales: ra.scales.clone(),
        feature_frames: ra.feature_frames,
        jobs: ra.jobs.clone(),
    };
    println!("machine: {}; load average {}", cpu_name(), loadavg());
    let r = crate::bench::replay::run(&opts)?;
    let mut torch_rows = Vec::new();
    if args.with_pytorch {
        let model_path = match &ra.model {
            Some(m) => m.clone(),
            None => {
                let rc: owas::config::RuntimeConfig = owas::config::load(Some(&ra.config), &[])?;
                rc.model
                    .context("the runtime config names no model: pass --model")?
            }
        };
        let meta = owas::checkpoint::read_meta(&model_path)?;
        let m = &meta.model;
        let v = owas::layout::Layout::by_name(&m.layout)?.num_nodes();
        let windows = r.runs.first().map_or(0, |x| x.windows);
        let mut t = Torch::start(
            &find_python(args)?,
            &find_reference(args)?,
            args.torch_passive,
        )?;
        for &b in &ra.torch_batches {
            let reply = t.ask(json!({
                "cmd": "replay", "decoder": m.decoder.name(), "V": v, "K": m.classes.len(),
                "widths": m.encoder_widths, "teu_width": m.teu_width, "jpu_width": m.jpu_width,
                "windows": windows, "batch": b, "T": r.window,
            }))?;
            let secs = reply["seconds"]
                .as_f64()
                .context("PyTorch replied without seconds")?;
            torch_rows.push((b, secs, windows));
        }
    }
    let md = crate::bench::replay::markdown(&r, &torch_rows);
    println!("{md}");
    if let Some(p) = &ra.markdown {
        owas::fsutil::write_atomic(p, &md)?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &args.json {
        let torch: Vec<Value> = torch_rows
            .iter()
            .map(|(b, s, w)| json!({"batch": b, "seconds": s, "windows": w}))
            .collect();
        let j = json!({"owas": r, "pytorch": torch});
        owas::fsutil::write_atomic(p, serde_json::to_string_pretty(&j)?)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// Arguments of `owas bench soak`.
#[derive(Debug, Clone, clap::Args)]
pub struct SoakArgs {
    /// Runtime config; its model is soaked.
    #[arg(long, default_value = "config/bimacs.yaml")]
    pub config: PathBuf,
    /// Bags (files or folders) whose frames are fed in a loop.
    #[arg(long, default_value = "bags/bimacs/test", num_args = 1..)]
    pub bags: Vec<PathBuf>,
    /// Length of the run, s.
    #[arg(long, default_value_t = 3600.0)]
    pub seconds: f64,
    /// Steady input rate, frames/s.
    #[arg(long, default_value_t = 15.0)]
    pub fps: f64,
    /// Length of a report block, s.
    #[arg(long, default_value_t = 300.0)]
    pub block: f64,
    /// Blocks left out of the RSS trend.
    #[arg(long, default_value_t = 1)]
    pub warmup_blocks: usize,
    /// No faults: steady input only.
    #[arg(long)]
    pub no_faults: bool,
    /// DDS domain [default: $ROS_DOMAIN_ID, else 75].
    #[arg(long)]
    pub domain_id: Option<u16>,
    /// Also write the Markdown report here.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
}

/// Runs `owas bench soak`: prints the Markdown report, and the figures as JSON with `--json`.
fn soak_bench(sa: &SoakArgs, args: &Args) -> anyhow::Result<()> {
    let env_domain = std::env::var("ROS_DOMAIN_ID")
        .ok()
        .and_then(|d| d.parse().ok());
    let opts = crate::bench::soak::SoakOptions {
        config: sa.config.clone(),
        bags: sa.bags.clone(),
        seconds: sa.seconds,
        fps: sa.fps,
        block_s: sa.block,
        warmup_blocks: sa.warmup_blocks,
        faults: !sa.no_faults,
        domain_id: sa.domain_id.or(env_domain).unwrap_or(75),
    };
    if !(opts.seconds > 0.0 && opts.fps > 0.0 && opts.block_s > 0.0) {
        anyhow::bail!("--seconds, --fps and --block must be > 0");
    }
    let r = crate::bench::soak::run(&opts)?;
    let md = crate::bench::soak::markdown(&r);
    println!("{md}");
    if let Some(p) = &sa.markdown {
        owas::fsutil::write_atomic(p, &md)?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &args.json {
        owas::fsutil::write_atomic(p, serde_json::to_string_pretty(&r)?)?;
        println!("wrote {}", p.display());
    }
    if !r.passed() {
        anyhow::bail!("the soak failed a check (FAIL lines above)");
    }
    Ok(())
}

/// Arguments of `owas bench forward`.
#[derive(Debug, Clone, clap::Args)]
pub struct ForwardArgs {
    /// Decoder: teu (EPGCN) or pgcn.
    #[arg(long, default_value = "teu", value_parser = ["teu", "pgcn"])]
    pub decoder: String,
    /// Nodes (26: Bimacs, 50: H2O); both when not given.
    #[arg(long, value_parser = ["26", "50"])]
    pub nodes: Option<String>,
    /// Timed runs per path and round (after warm-up).
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Warm-up runs per path and round.
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Time only the fast path (not the candle model).
    #[arg(long)]
    pub fast_only: bool,
}

/// Arguments of `owas bench train`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Timed steps (after one warm-up step).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Also time one epoch of this training config (data as it names; the small-width recipe
    /// on the synthetic benchmark is `config/train_bimacs_small.yaml`).
    #[arg(long)]
    pub epoch_config: Option<std::path::PathBuf>,
    /// Overrides of the epoch's training config.
    #[command(flatten)]
    pub sets: super::SetArgs,
    /// Run at most this many batches of that epoch and extrapolate to the whole epoch.
    #[arg(long)]
    pub epoch_batches: Option<usize>,
}

/// Arguments of `owas bench node`.
#[derive(Debug, Clone, clap::Args)]
pub struct NodeArgs {
    /// Seconds per latency run.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// DDS domain [default: $ROS_DOMAIN_ID, else 74].
    #[arg(long)]
    pub domain_id: Option<u16>,
    /// Layout of the model and the messages (`bimacs`, `h2o`) [default: bimacs].
    #[arg(long)]
    pub layout: Option<String>,
    /// Offered frame rates of the latency runs, comma-separated [default: 15,30].
    #[arg(long, value_delimiter = ',')]
    pub fps: Option<Vec<f64>>,
    /// Hops of the latency runs and the sustained-rate search, comma-separated [default: 1,4].
    #[arg(long, value_delimiter = ',')]
    pub hops: Option<Vec<usize>>,
}

/// Runs `owas bench node`: prints the Markdown table, and the figures as JSON with `--json`.
fn node_bench(na: &NodeArgs, args: &Args) -> anyhow::Result<()> {
    let mut opts = crate::bench::node::BenchOptions::default();
    if let Some(s) = na.seconds {
        opts.seconds = s;
    }
    if let Some(l) = &na.layout {
        opts.layout = l.clone();
    }
    if let Some(f) = &na.fps {
        opts.fps = f.clone();
    }
    if let Some(h) = &na.hops {
        opts.hops = h.clone();
    }
    let env_domain = std::env::var("ROS_DOMAIN_ID")
        .ok()
        .and_then(|d| d.parse().ok());
    if let Some(d) = na.domain_id.or(env_domain) {
        opts.domain_id = d;
    }
    let r = crate::bench::node::run(&opts)?;
    println!("{}", crate::bench::node::markdown(&r));
    if let Some(p) = &args.json {
        owas::fsutil::write_atomic(p, serde_json::to_string_pretty(&r)?)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// The reference model in a Python process, answering one JSON request per line.
struct Torch {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    version: String,
    /// The script the process runs, removed when dropped.
    _script: tempfile::NamedTempFile,
}

impl Torch {
    /// Starts the reference; `passive` sets `OMP_WAIT_POLICY=PASSIVE` for it, otherwise it runs
    /// at its own defaults (or whatever the caller's environment sets).
    fn start(python: &Path, reference: &Path, passive: bool) -> anyhow::Result<Self> {
        let mut script = tempfile::Builder::new()
            .prefix("owas-torch-bench-")
            .suffix(".py")
            .tempfile()
            .context("creating the PyTorch script")?;
        script
            .write_all(TORCH_SCRIPT.as_bytes())
            .and_then(|()| script.flush())
            .with_context(|| format!("writing {}", script.path().display()))?;
        let mut cmd = Command::new(python);
        cmd.arg(script.path())
            .arg(reference)
            .env("OMP_NUM_THREADS", "2")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        if passive {
            // Spinning OpenMP workers lose badly on a shared, oversubscribed machine (measured
            // 420 ms vs 163 ms for the EPGCN forward at load 4 on 2 cores).
            cmd.env("OMP_WAIT_POLICY", "PASSIVE");
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {}", python.display()))?;
        let stdin = child
            .stdin
            .take()
            .context("no stdin on the Python process")?;
        let stdout = BufReader::new(
            child
                .stdout
                .take()
                .context("no stdout on the Python process")?,
        );
        let mut t = Self {
            child,
            stdin,
            stdout,
            version: String::new(),
            _script: script,
        };
        let hello = t.read()?;
        t.version = hello["torch"].as_str().unwrap_or("?").to_string();
        tracing::info!("PyTorch {} with {} threads", t.version, hello["threads"]);
        Ok(t)
    }

    fn read(&mut self) -> anyhow::Result<Value> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("the PyTorch process ended early (see its messages above)");
        }
        let v: Value = serde_json::from_str(&line)
            .with_context(|| format!("bad reply from PyTorch: {line}"))?;
        if let Some(e) = v.get("error") {
            bail!("PyTorch: {e}");
        }
        Ok(v)
    }

    fn ask(&mut self, req: Value) -> anyhow::Result<Value> {
        writeln!(self.stdin, "{req}")?;
        self.stdin.flush()?;
        self.read()
    }

    fn times(&mut self, req: Value) -> anyhow::Result<Vec<f64>> {
        let v = self.ask(req)?;
        let ts = v["times_ms"].as_array().context("reply without times")?;
        Ok(ts.iter().filter_map(|x| x.as_f64()).collect())
    }
}

impl Drop for Torch {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "{}", json!({"cmd": "quit"}));
        let _ = self.stdin.flush();
        let _ = self.child.wait();
    }
}

fn find_python(args: &Args) -> anyhow::Result<PathBuf> {
    let cand = args
        .python
        .clone()
        .or_else(|| std::env::var_os("OWAS_REF_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("/work/venvs/ref/bin/python"));
    if !cand.exists() {
        bail!(
            "no reference Python at {} (create it with scripts/ref_venv.sh, or pass --python)",
            cand.display()
        );
    }
    Ok(cand)
}

fn find_reference(args: &Args) -> anyhow::Result<PathBuf> {
    let mut cands: Vec<PathBuf> = Vec::new();
    if let Some(d) = args
        .reference_dir
        .clone()
        .or_else(|| std::env::var_os("OWAS_REFERENCE_DIR").map(PathBuf::from))
    {
        cands.push(d);
    } else {
        cands.push(PathBuf::from("../shared/reference"));
        cands.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference"));
    }
    cands
        .into_iter()
        .find(|d| d.join("epgcn.py").exists())
        .context("PyTorch reference (epgcn.py) not found: pass --reference-dir")
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

/// The system a decoder makes, with its config key (`DecoderKind::name`).
fn dec_name(d: DecoderKind) -> String {
    let system = match d {
        DecoderKind::Teu => "EPGCN",
        DecoderKind::Pgcn => "PGCN",
        DecoderKind::Tfgcn => "UQ-TFGCN",
    };
    format!("{system} ({})", d.name())
}

/// Median over rounds of the round medians, with the spread across rounds.
fn across(xs: &[f64]) -> String {
    let s = Stats::of(xs);
    if xs.len() > 1 {
        format!("{:8.1} [{:.1}..{:.1}]", s.median, s.min, s.max)
    } else {
        format!("{:8.1}", s.median)
    }
}

fn forward_bench(
    cases: &[(DecoderKind, usize)],
    fa: &ForwardArgs,
    args: &Args,
    torch: &mut Option<Torch>,
    gemm_best: f64,
    report: &mut Vec<Value>,
) -> anyhow::Result<()> {
    let built: Vec<ForwardCase> = cases
        .iter()
        .map(|&(d, v)| ForwardCase::new(d, v, args.threads))
        .collect::<Result<_, _>>()?;
    let rounds = args.rounds.max(1);
    let mut ours: Vec<Vec<ForwardRound>> = vec![Vec::new(); built.len()];
    let mut theirs: Vec<Vec<f64>> = vec![Vec::new(); built.len()];
    for r in 0..rounds {
        for (i, c) in built.iter().enumerate() {
            eprintln!(
                "round {}/{rounds}: {} V={}",
                r + 1,
                dec_name(c.decoder),
                c.nodes
            );
            ours[i].push(c.round(fa.warmup, fa.runs, !fa.fast_only)?);
            if let Some(t) = torch.as_mut() {
                let ts = t.times(
                    json!({"cmd": "forward", "decoder": c.decoder.name(), "V": c.nodes,
                                        "runs": fa.runs, "warmup": fa.warmup}),
                )?;
                theirs[i].push(Stats::of(&ts).median);
            }
        }
    }
    for (i, c) in built.iter().enumerate() {
        let gf = c.total_flops() / 1e9;
        let rs = &ours[i];
        let cand: Vec<f64> = rs.iter().map(|r| r.candle.median).collect();
        let fast: Vec<f64> = rs.iter().map(|r| r.fast.median).collect();
        let cm = Stats::of(&cand).median;
        let fm = Stats::of(&fast).median;
        println!();
        println!(
            "forward {} V={} N=1 T={}: {gf:.2} GFLOP; median of {} runs per round, {rounds} round(s): median [min..max] over rounds",
            dec_name(c.decoder),
            c.nodes,
            owas_bench::T,
            fa.runs
        );
        println!(
            "  {:<16}{:>26}{:>10}{:>14}",
            "path", "ms", "GFLOP/s", "% of SGEMM"
        );
        let line = |name: &str, xs: &[f64]| {
            let m = Stats::of(xs).median;
            let g = gf / (m / 1e3);
            println!(
                "  {name:<16}{:>26}{g:>10.0}{:>13.0}%",
                across(xs),
                100.0 * g / gemm_best
            );
        };
        if !fa.fast_only {
            line("candle", &cand);
        }
        line("fast", &fast);
        let mut row = json!({"decoder": c.decoder.name(), "V": c.nodes, "gflop": gf,
            "candle_ms_rounds": cand, "fast_ms_rounds": fast,
            "fast_max_rel_diff": rs.iter().map(|r| r.max_rel_diff).fold(0.0, f64::max)});
        if !fa.fast_only {
            println!("  candle / fast    {:>8.2}×", cm / fm);
        }
        if !theirs[i].is_empty() {
            line("pytorch", &theirs[i]);
            let rf: Vec<f64> = fast.iter().zip(&theirs[i]).map(|(a, b)| a / b).collect();
            let rc: Vec<f64> = cand.iter().zip(&theirs[i]).map(|(a, b)| a / b).collect();
            println!(
                "  fast / pytorch   {:>8.2} (per-round ratios {:?})",
                Stats::of(&rf).median,
                round2(&rf)
            );
            if !fa.fast_only {
                println!(
                    "  candle / pytorch {:>8.2} (per-round ratios {:?})",
                    Stats::of(&rc).median,
                    round2(&rc)
                );
            }
            row["pytorch_ms_rounds"] = json!(theirs[i]);
            row["fast_over_pytorch"] = json!(Stats::of(&rf).median);
            row["candle_over_pytorch"] = json!(Stats::of(&rc).median);
        }
        println!(
            "  fast logits vs candle: max relative difference {:.1e}",
            rs.iter().map(|r| r.max_rel_diff).fold(0.0, f64::max)
        );
        // Per-stage breakdown of the fast path (median over rounds of per-stage medians).
        println!("  fast path by stage:      ms    GFLOP  GFLOP/s");
        let fl = &c.flops;
        let stage_ms = |name: &str| -> f64 {
            let xs: Vec<f64> = rs
                .iter()
                .filter_map(|r| {
                    r.fast_stages
                        .iter()
                        .find(|(k, _)| k == name)
                        .map(|(_, v)| *v)
                })
                .collect();
            Stats::of(&xs).median
        };
        let mut stages = json!({});
        let names: Vec<String> = rs[0].fast_stages.iter().map(|(k, _)| k.clone()).collect();
        for name in &names {
            let ms = stage_ms(name);
            let g = fl
                .iter()
                .find(|s| &s.stage == name)
                .map(|s| s.flops / 1e9)
                .unwrap_or(0.0);
            let rate = if g > 0.0 {
                format!("{:8.0}", g / (ms / 1e3))
            } else {
                "       -".into()
            };
            println!("    {name:<16}{ms:>8.2}{g:>9.3}{rate}");
            stages[name] = json!({"ms": ms, "gflop": g});
        }
        row["fast_stages"] = stages;
        let enc_g: f64 = fl
            .iter()
            .filter(|s| s.stage.starts_with("block"))
            .map(|s| s.flops)
            .sum::<f64>()
            / 1e9;
        let mut cst = json!({});
        if fa.fast_only {
            report.push(row);
            continue;
        }
        print!("  candle by stage:");
        for (k, _) in &rs[0].candle_stages {
            let xs: Vec<f64> = rs
                .iter()
                .filter_map(|r| {
                    r.candle_stages
                        .iter()
                        .find(|(n, _)| n == k)
                        .map(|(_, v)| *v)
                })
                .collect();
            let ms = Stats::of(&xs).median;
            print!(" {k} {ms:.1} ms;");
            cst[k] = json!(ms);
        }
        println!(" (encoder {enc_g:.2} GFLOP)");
        row["candle_stages"] = cst;
        report.push(row);
    }
    Ok(())
}

fn round2(xs: &[f64]) -> Vec<f64> {
    xs.iter().map(|x| (x * 100.0).round() / 100.0).collect()
}

fn train_bench(
    ta: &TrainArgs,
    torch: &mut Option<Torch>,
    report: &mut Vec<Value>,
) -> anyhow::Result<()> {
    let mut case = TrainCase::new(TRAIN_N)?;
    let gf = case.flops()? / 1e9;
    eprintln!("training step: warm-up");
    case.step()?;
    if let Some(t) = torch.as_mut() {
        t.times(json!({"cmd": "train", "runs": 0, "warmup": 1}))?;
    }
    let mut ours = Vec::new();
    let mut theirs = Vec::new();
    let mut losses = Vec::new();
    let mut phases = [0.0f64; 3];
    for i in 0..ta.runs.max(1) {
        eprintln!("training step {}/{}", i + 1, ta.runs.max(1));
        let t0 = std::time::Instant::now();
        let r = case.step()?;
        ours.push(t0.elapsed().as_secs_f64() * 1e3);
        losses.push((r.loss * 1e4).round() / 1e4);
        phases[0] += r.times.forward;
        phases[1] += r.times.backward;
        phases[2] += r.times.optimiser;
        if let Some(t) = torch.as_mut() {
            theirs.extend(t.times(json!({"cmd": "train", "runs": 1, "warmup": 0}))?);
        }
    }
    let o = Stats::of(&ours);
    println!();
    println!(
        "training step EPGCN V=26 N={TRAIN_N} T={} (mixup + CE + TC, backward, Nesterov SGD), ≈{gf:.0} GFLOP (3 × forward):",
        owas_bench::T
    );
    println!(
        "  owas             median {:8.0} ms  [{:.0}..{:.0}]  {:5.0} GFLOP/s  losses {:?}",
        o.median,
        o.min,
        o.max,
        gf / (o.median / 1e3),
        losses
    );
    let tot: f64 = phases.iter().sum::<f64>().max(1e-12);
    println!(
        "  owas phases      forward {:.0} %  backward {:.0} %  optimiser {:.0} %",
        100.0 * phases[0] / tot,
        100.0 * phases[1] / tot,
        100.0 * phases[2] / tot
    );
    let mut row = json!({"kind": "train", "N": TRAIN_N, "gflop": gf, "owas_ms": ours,
        "phase_share": {"forward": phases[0] / tot, "backward": phases[1] / tot, "optimiser": phases[2] / tot}});
    if !theirs.is_empty() {
        let p = Stats::of(&theirs);
        println!(
            "  pytorch          median {:8.0} ms  [{:.0}..{:.0}]  {:5.0} GFLOP/s",
            p.median,
            p.min,
            p.max,
            gf / (p.median / 1e3)
        );
        println!("  owas / pytorch   {:8.2}", o.median / p.median);
        row["pytorch_ms"] = json!(theirs);
        row["owas_over_pytorch"] = json!(o.median / p.median);
    }
    report.push(row);
    if let Some(path) = &ta.epoch_config {
        let cfg: owas::train::TrainConfig =
            ta.sets.load(Some(path), super::Shorthands::default())?;
        eprintln!("training epoch of {}", path.display());
        let e = owas::train::time_epoch(&cfg, &candle_core::Device::Cpu, ta.epoch_batches)?;
        println!(
            "training epoch {} (widths {:?}, batch {}): {} windows, {} batches; {:.0} s for {} batches, {:.1} min per epoch",
            path.display(),
            cfg.model.encoder_widths,
            cfg.optim.batch_size,
            e.windows,
            e.batches_per_epoch,
            e.seconds,
            e.batches,
            e.epoch_seconds() / 60.0
        );
        println!(
            "  phases           forward {:.0} %  backward {:.0} %  optimiser {:.0} %  (rest: batch assembly)",
            100.0 * e.times.forward / e.seconds.max(1e-12),
            100.0 * e.times.backward / e.seconds.max(1e-12),
            100.0 * e.times.optimiser / e.seconds.max(1e-12)
        );
        report.push(
            json!({"kind": "train_epoch", "config": path, "windows": e.windows,
            "batches_per_epoch": e.batches_per_epoch, "batches_run": e.batches,
            "seconds": e.seconds, "epoch_seconds": e.epoch_seconds()}),
        );
    }
    Ok(())
}

/// Runs `owas bench`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let (false, Some(What::Node(na))) = (args.all, &args.what) {
        return node_bench(na, &args);
    }
    if let (false, Some(What::Soak(sa))) = (args.all, &args.what) {
        return soak_bench(sa, &args);
    }
    if let (false, Some(What::Replay(ra))) = (args.all, &args.what) {
        return replay_bench(ra, &args);
    }
    // Both candle and the fast path size their GEMM parallelism from this.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
    }
    let mut torch = if args.with_pytorch {
        let py = find_python(&args)?;
        let refdir = find_reference(&args)?;
        Some(Torch::start(&py, &refdir, args.torch_passive)?)
    } else {
        None
    };
    println!(
        "machine: {} — {} logical CPUs; owas threads {}; load average {}",
        cpu_name(),
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(0),
        args.threads,
        loadavg()
    );
    let (gb, gm) = sgemm_gflops(2048, args.threads, 5);
    println!(
        "SGEMM 2048³ (gemm crate, {} threads): best {gb:.0} GFLOP/s, median {gm:.0}",
        args.threads
    );
    let mut report = Vec::new();
    let mut head = json!({"cpu": cpu_name(), "threads": args.threads, "loadavg_start": loadavg(),
                           "sgemm_best_gflops": gb, "sgemm_median_gflops": gm});
    if let Some(t) = torch.as_mut() {
        let s = t.ask(json!({"cmd": "sgemm", "n": 2048, "runs": 5}))?;
        println!(
            "SGEMM 2048³ (PyTorch {}, 2 threads): best {:.0} GFLOP/s, median {:.0}",
            t.version,
            s["gflops_best"].as_f64().unwrap_or(0.0),
            s["gflops_median"].as_f64().unwrap_or(0.0)
        );
        head["pytorch"] = json!(t.version);
        head["pytorch_sgemm"] = s;
    }
    let default_fwd = ForwardArgs {
        decoder: "teu".into(),
        nodes: None,
        runs: 20,
        warmup: 3,
        fast_only: false,
    };
    let what = if args.all { None } else { args.what.as_ref() };
    match what {
        None if args.all => {
            forward_bench(
                &[
                    (DecoderKind::Teu, 26),
                    (DecoderKind::Teu, 50),
                    (DecoderKind::Pgcn, 26),
                ],
                &default_fwd,
                &args,
                &mut torch,
                gb,
                &mut report,
            )?;
            train_bench(
                &TrainArgs {
                    runs: 3,
                    epoch_config: None,
                    epoch_batches: None,
                    sets: Default::default(),
                },
                &mut torch,
                &mut report,
            )?;
        }
        None => forward_bench(
            &[(DecoderKind::Teu, 26), (DecoderKind::Teu, 50)],
            &default_fwd,
            &args,
            &mut torch,
            gb,
            &mut report,
        )?,
        Some(What::Forward(fa)) => {
            let dec = if fa.decoder == "pgcn" {
                DecoderKind::Pgcn
            } else {
                DecoderKind::Teu
            };
            let nodes: Vec<usize> = match fa.nodes.as_deref() {
                Some(n) => vec![n.parse()?],
                None => vec![26, 50],
            };
            let cases: Vec<_> = nodes.into_iter().map(|v| (dec, v)).collect();
            forward_bench(&cases, fa, &args, &mut torch, gb, &mut report)?;
        }
        Some(What::Train(ta)) => train_bench(ta, &mut torch, &mut report)?,
        Some(What::Sgemm) => {}
        Some(What::Node(_) | What::Soak(_) | What::Replay(_)) => {
            unreachable!("run before the machine benchmarks")
        }
    }
    let (gb2, _) = sgemm_gflops(2048, args.threads, 3);
    println!();
    println!(
        "SGEMM 2048³ at the end: best {gb2:.0} GFLOP/s; load average {}",
        loadavg()
    );
    head["sgemm_end_best_gflops"] = json!(gb2);
    head["loadavg_end"] = json!(loadavg());
    if let Some(p) = &args.json {
        head["rows"] = json!(report);
        owas::fsutil::write_atomic(p, serde_json::to_string_pretty(&head)?)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
