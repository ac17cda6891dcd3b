//! `owas bench replay`: offline throughput and peak memory of `owas eval` over a corpus and over
//! copies of it, next to the PyTorch reference's inference over the same windows.
//!
//! Each run is its own `owas eval` process (online protocol, no plots), so that its peak RSS
//! (`ru_maxrss` from `wait4`) is that run's alone: peak RSS only ever grows within a process,
//! so one process could not show how memory scales with the corpus. The copies are symbolic
//! links to the same bags under distinct names, so the larger corpus is the same work repeated
//! and any growth of memory with it is what the evaluation keeps per frame.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, Context};
use serde::Serialize;

/// What to run.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Runtime config given to `owas eval`.
    pub config: PathBuf,
    /// Model file, when not the config's.
    pub model: Option<PathBuf>,
    /// Folder of bags (its test split is evaluated, as by `owas eval`).
    pub data: PathBuf,
    /// Corpus multiples to run, e.g. 1 and 10.
    pub scales: Vec<usize>,
    /// `owas eval --feature-frames` of every run (`None`: its default).
    pub feature_frames: Option<usize>,
    /// `owas eval --jobs` values to run at each scale (0 = one per core).
    pub jobs: Vec<usize>,
}

/// One `owas eval` run.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayRun {
    /// Copies of the corpus.
    pub scale: usize,
    /// Threads computing the model (`owas eval --jobs`, resolved).
    pub jobs: usize,
    /// Bags evaluated (test split).
    pub bags: u64,
    /// Frames decided.
    pub frames: u64,
    /// Model windows the pipeline ran: one per `hop` frames of each take, counted from the
    /// report's per-take frames.
    pub windows: u64,
    /// Wall time of the whole process (start, bag decoding, pipeline, metrics, report), s.
    pub wall_s: f64,
    /// Frames per second of wall time.
    pub frames_per_s: f64,
    /// Peak resident set of the process, MB.
    pub peak_rss_mb: f64,
    /// Labelled sequences evaluated.
    pub sequences: u64,
    /// Of those, the sequences whose features the feature budget kept.
    pub feature_sequences: u64,
}

/// Everything `owas bench replay` measured.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// Model evaluated.
    pub model: String,
    /// Window length of the pipeline, frames.
    pub window: u64,
    /// Frames between the pipeline's inferences.
    pub hop: u64,
    /// One row per scale.
    pub runs: Vec<ReplayRun>,
    /// Growth of peak RSS per added frame between the smallest and the largest corpus, KB,
    /// at the first `jobs` value.
    pub rss_kb_per_frame: Option<f64>,
}

/// Runs the evaluations.
pub fn run(opts: &ReplayOptions) -> anyhow::Result<ReplayReport> {
    if opts.scales.is_empty() || opts.scales.contains(&0) {
        bail!("--scales must be positive corpus multiples, e.g. 1 10");
    }
    let exe = std::env::current_exe().context("locating the owas binary")?;
    let bags = owas::bag::find_bags(std::slice::from_ref(&opts.data))
        .with_context(|| format!("reading {}", opts.data.display()))?;
    if bags.is_empty() {
        bail!("no bags (*.mcap) under {}", opts.data.display());
    }
    if opts.jobs.is_empty() {
        bail!("--jobs needs at least one value, e.g. 1 0");
    }
    let mut runs = Vec::new();
    let mut meta: Option<(String, u64, u64)> = None;
    let cases = opts.scales.iter().flat_map(|&s| {
        opts.jobs
            .iter()
            .map(move |&j| (s, owas::replay::jobs_or_cores(j)))
    });
    for (scale, jobs) in cases {
        let dir = tempfile::Builder::new()
            .prefix("owas-bench-replay-")
            .tempdir()
            .context("creating a temporary corpus folder")?;
        let corpus = dir.path().join("corpus");
        link_copies(&bags, &opts.data, &corpus, scale)?;
        let out = dir.path().join("report");
        let mut cmd = Command::new(&exe);
        cmd.arg("eval")
            .arg("--data")
            .arg(&corpus)
            .arg("--config")
            .arg(&opts.config)
            .args(["--protocol", "online", "--no-plots", "--out"])
            .arg(&out)
            .arg("--jobs")
            .arg(jobs.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        if let Some(m) = &opts.model {
            cmd.arg("--model").arg(m);
        }
        if let Some(n) = opts.feature_frames {
            cmd.arg("--feature-frames").arg(n.to_string());
        }
        let t0 = Instant::now();
        let child = cmd
            .spawn()
            .with_context(|| format!("starting {} eval", exe.display()))?;
        let (ok, maxrss_kb) = wait_rusage(child.id())?;
        let wall_s = t0.elapsed().as_secs_f64();
        if !ok {
            bail!("owas eval failed on the corpus ×{scale} (its messages are above)");
        }
        let rep = owas::report::read_json(&out.join("report.json"))?;
        let hop = rep.pipeline.hop.max(1) as u64;
        meta.get_or_insert((rep.model.path.clone(), rep.pipeline.window as u64, hop));
        let frames = rep.totals.frames as u64;
        let windows = rep
            .sequences
            .iter()
            .map(|q| (q.frames as u64).div_ceil(hop))
            .sum();
        let (sequences, feature_sequences) = rep
            .metrics
            .as_ref()
            .map_or((0, 0), |m| (m.sequences as u64, m.feature_sequences as u64));
        runs.push(ReplayRun {
            scale,
            jobs,
            bags: rep.totals.bags as u64,
            frames,
            windows,
            wall_s,
            frames_per_s: frames as f64 / wall_s.max(1e-9),
            peak_rss_mb: maxrss_kb as f64 / 1024.0,
            sequences,
            feature_sequences,
        });
    }
    let first_jobs = runs.first().map(|r| r.jobs);
    let same: Vec<&ReplayRun> = runs.iter().filter(|r| Some(r.jobs) == first_jobs).collect();
    let rss_kb_per_frame = match (same.first(), same.last()) {
        (Some(a), Some(b)) if b.frames > a.frames => {
            Some((b.peak_rss_mb - a.peak_rss_mb) * 1024.0 / (b.frames - a.frames) as f64)
        }
        _ => None,
    };
    let (model, window, hop) = meta.unwrap_or_default();
    Ok(ReplayReport {
        model,
        window,
        hop,
        runs,
        rss_kb_per_frame,
    })
}

/// Links every bag `scale` times under `corpus/copy<i>/<its path below data>`, so that the
/// take names stay distinct and the split metadata travels with the bag.
fn link_copies(bags: &[PathBuf], data: &Path, corpus: &Path, scale: usize) -> anyhow::Result<()> {
    for i in 0..scale {
        for b in bags {
            let rel = b
                .strip_prefix(data)
                .ok()
                .filter(|r| !r.as_os_str().is_empty())
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from(b.file_name().unwrap_or_default()));
            let dst = corpus.join(format!("copy{i}")).join(rel);
            if let Some(p) = dst.parent() {
                std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
            }
            let src =
                std::fs::canonicalize(b).with_context(|| format!("resolving {}", b.display()))?;
            std::os::unix::fs::symlink(&src, &dst)
                .with_context(|| format!("linking {} to {}", dst.display(), src.display()))?;
        }
    }
    Ok(())
}

/// Waits for the child `pid` and returns (exited with 0, its peak RSS in KB).
fn wait_rusage(pid: u32) -> anyhow::Result<(bool, i64)> {
    let mut status: libc::c_int = 0;
    // SAFETY: rusage is plain old data, filled in by the kernel; wait4 on our own child.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid as libc::pid_t, &mut status, 0, &mut ru) };
    if r < 0 {
        return Err(std::io::Error::last_os_error()).context("waiting for owas eval");
    }
    let ok = libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0;
    Ok((ok, ru.ru_maxrss))
}

fn threads(n: usize) -> String {
    format!("{n} thread{}", if n == 1 { "" } else { "s" })
}

/// The report as Markdown; `torch` is the reference's figures for the smallest corpus, when
/// measured: (batch, seconds, windows).
pub fn markdown(r: &ReplayReport, torch: &[(usize, f64, u64)]) -> String {
    let mut s = format!(
        "owas eval (online protocol, no plots), model {}, window {}, hop {}: each run is one \
         process; wall time includes start-up, bag decoding, metrics and the report\n\n\
         | corpus | threads | bags | frames | windows | wall s | frames/s | peak RSS MB | features kept (sequences) |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        r.model, r.window, r.hop
    );
    for x in &r.runs {
        s += &format!(
            "| ×{} | {} | {} | {} | {} | {:.2} | {:.0} | {:.1} | {} of {} |\n",
            x.scale,
            x.jobs,
            x.bags,
            x.frames,
            x.windows,
            x.wall_s,
            x.frames_per_s,
            x.peak_rss_mb,
            x.feature_sequences,
            x.sequences
        );
    }
    if let Some(g) = r.rss_kb_per_frame {
        s += &format!(
            "\npeak RSS grows by {g:.2} KB per added frame from ×{} to ×{} with {} (0 would \
             be a memory bound independent of the corpus)\n",
            r.runs.first().map_or(0, |x| x.scale),
            r.runs.last().map_or(0, |x| x.scale),
            threads(r.runs.first().map_or(1, |x| x.jobs))
        );
    }
    if let Some(first) = r.runs.first() {
        // Every thread count at the smallest corpus, against the reference on its windows.
        let at_first: Vec<&ReplayRun> = r.runs.iter().filter(|x| x.scale == first.scale).collect();
        for &(batch, secs, windows) in torch {
            let fps = first.frames as f64 / secs.max(1e-9);
            let ratios: Vec<String> = at_first
                .iter()
                .map(|x| {
                    format!(
                        "{:.2}× with {}",
                        x.frames_per_s / fps.max(1e-9),
                        threads(x.jobs)
                    )
                })
                .collect();
            s += &format!(
                "\nPyTorch reference, the same widths, {windows} windows of {} frames in \
                 batches of {batch} (model only, eval + no_grad): {secs:.2} s, {fps:.0} \
                 frames/s; owas end to end runs at {} these frames/s\n",
                r.window,
                ratios.join(", ")
            );
        }
    }
    s
}
