//! `owas eval --table`: the paper's Table I on one data set, one row per training config.
//!
//! Each system is the model its training config writes (`<output>/best.safetensors`): loaded
//! when it is there, trained (and calibrated) first when it is not or when `--retrain` asks.
//! Every system is then evaluated by the same code as `owas eval`, with the same runtime
//! config, under each requested protocol. The table goes to stdout, `table.md` and
//! `table.json`; each system's own report goes to `<out>/<system>/`. The paper's figures
//! (real Bimacs and H2O) follow as other data.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use owas::config::{Override, Protocol, RuntimeConfig};
use owas::fsutil::write_atomic;
use owas::metrics::{Report as Metrics, TABLE_HEADER};
use owas::train::{self as owas_train, RunOptions, TrainConfig};

/// The paper's Table I, as printed: (system, parameters, ACC_close, ACC_open, F1@10, F1@25,
/// F1@50, AUROC, ACC_OOD, h).
type PaperRow = (&'static str, &'static str, [f64; 8]);

const PAPER_BIMACS: [PaperRow; 7] = [
    (
        "PGCN",
        "5.42 M",
        [79.61, 70.39, 83.70, 81.88, 73.10, 50.00, 85.86, 63.21],
    ),
    (
        "ST-GCN+TPP",
        "5.05 M",
        [74.16, 65.77, 88.62, 86.73, 77.35, 50.00, 35.26, 41.36],
    ),
    (
        "AGCN+TPP",
        "5.42 M",
        [73.93, 65.62, 85.63, 83.21, 72.06, 51.40, 36.65, 42.79],
    ),
    (
        "CTR-GCN+TPP",
        "3.36 M",
        [74.11, 65.44, 89.97, 88.49, 65.44, 50.00, 44.62, 47.16],
    ),
    (
        "UQ-TFGCN",
        "20.13 M",
        [83.38, 74.98, 90.25, 88.28, 78.83, 51.79, 69.77, 59.25],
    ),
    (
        "UQ-TFGCN+",
        "20.13 M",
        [84.44, 81.94, 93.72, 92.76, 87.10, 69.78, 69.78, 69.78],
    ),
    (
        "EPGCN",
        "5.64 M",
        [85.21, 85.71, 95.10, 95.08, 90.03, 84.62, 84.69, 84.65],
    ),
];

const PAPER_H2O: [PaperRow; 5] = [
    (
        "PGCN",
        "5.42 M",
        [81.72, 61.17, 85.58, 80.29, 74.02, 50.00, 47.75, 48.85],
    ),
    (
        "ST-GCN+TPP",
        "5.05 M",
        [72.99, 54.08, 76.24, 70.49, 55.28, 50.00, 52.37, 51.57],
    ),
    (
        "AGCN+TPP",
        "5.42 M",
        [79.48, 61.95, 83.97, 78.52, 70.45, 50.00, 61.38, 55.11],
    ),
    (
        "UQ-TFGCN",
        "20.13 M",
        [88.09, 65.51, 88.56, 82.69, 72.83, 50.00, 66.10, 56.93],
    ),
    (
        "EPGCN",
        "5.64 M",
        [81.95, 74.94, 86.50, 80.00, 73.06, 72.97, 84.28, 78.22],
    ),
];

/// One system's row(s): one per protocol.
#[derive(Debug, Serialize)]
pub struct TableRow {
    /// The training config's file stem.
    pub system: String,
    /// The training config.
    pub config: PathBuf,
    /// The model file evaluated.
    pub model: PathBuf,
    /// Whether this run trained it (else it was loaded).
    pub trained: bool,
    pub encoder: String,
    pub decoder: String,
    /// Trainable parameters.
    pub params: usize,
    /// Encoder stage widths.
    pub widths: [usize; 3],
    /// The training run's epochs and the epoch kept, from the model file (absent for a model
    /// trained elsewhere).
    pub epochs: Option<u64>,
    pub best_epoch: Option<u64>,
    /// The loss terms it was trained with: `ce`, `+mixup`, `+tc`.
    pub loss: String,
    /// Per protocol: every metric of the report.
    pub protocols: Vec<ProtocolRow>,
}

/// One protocol's metrics of a system.
#[derive(Debug, Serialize)]
pub struct ProtocolRow {
    pub protocol: Protocol,
    pub metrics: Metrics,
}

/// The whole table, as `table.json` holds it.
#[derive(Debug, Serialize)]
pub struct Table {
    pub data: PathBuf,
    pub layout: String,
    pub test_bags: usize,
    pub rows: Vec<TableRow>,
}

/// What `owas eval --table` needs from the command line.
pub struct TableRequest<'a> {
    pub configs: &'a [PathBuf],
    pub data: &'a Path,
    pub bags: &'a [PathBuf],
    pub runtime_config: Option<&'a Path>,
    pub runtime_sets: &'a [Override],
    pub train_sets: &'a [Override],
    pub retrain: bool,
    pub runs: Option<&'a Path>,
    pub protocols: &'a [Protocol],
    pub out: &'a Path,
    /// Feature budget of each system's evaluation (`owas eval --feature-frames`).
    pub feature_frames: Option<usize>,
    /// As `owas eval --jobs`.
    pub jobs: usize,
}

/// A `key=[path]` override (the path as a JSON string, which YAML reads verbatim).
fn path_list(key: &str, p: &Path) -> anyhow::Result<Override> {
    let s = serde_json::to_string(&p.display().to_string())?;
    Ok(format!("{key}=[{s}]").parse()?)
}

/// Trains what is missing, evaluates every system and writes the table.
pub fn run(req: &TableRequest<'_>) -> anyhow::Result<Table> {
    let mut rows = Vec::new();
    let mut layout = String::new();
    // Every config is read (and checked) before anything trains.
    let mut systems = Vec::new();
    for cfg_path in req.configs {
        let system = cfg_path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "system".into());
        // The data set's own train and val splits train every system, unless overridden.
        let mut sets = Vec::new();
        for split in ["train", "val"] {
            let d = req.data.join(split);
            if d.is_dir() {
                sets.push(path_list(&format!("data.{split}"), &d)?);
            }
        }
        sets.extend(req.train_sets.iter().cloned());
        if let Some(r) = req.runs {
            let o = r.join(&system);
            sets.push(
                format!(
                    "output={}",
                    serde_json::to_string(&o.display().to_string())?
                )
                .parse()?,
            );
        }
        let tcfg: TrainConfig = owas::config::load(Some(cfg_path), &sets)
            .with_context(|| format!("training config {}", cfg_path.display()))?;
        systems.push((system, cfg_path, tcfg));
    }
    for (system, cfg_path, tcfg) in systems {
        let model = tcfg.output.join("best.safetensors");
        let trained = req.retrain || !model.is_file();
        if trained {
            println!(
                "{system}: training ({} epochs) into {}",
                tcfg.optim.epochs,
                tcfg.output.display()
            );
            let opts = RunOptions {
                resume: false,
                stop_after: None,
                progress: crate::progress::Bars::shared(),
                epoch_done: None,
            };
            owas_train::run(&tcfg, &candle_core::Device::Cpu, &opts)
                .with_context(|| format!("training {system} ({})", cfg_path.display()))?;
        } else {
            println!("{system}: using {}", model.display());
        }
        let mut rsets: Vec<Override> = vec![format!(
            "model={}",
            serde_json::to_string(&model.display().to_string())?
        )
        .parse()?];
        rsets.extend(req.runtime_sets.iter().cloned());
        let rcfg: RuntimeConfig = owas::config::load(req.runtime_config, &rsets)?;
        let rep = super::eval::evaluate(
            &rcfg,
            req.protocols,
            req.bags,
            &req.out.join(&system),
            0,
            req.feature_frames,
            req.jobs,
        )?;
        let loaded = owas::checkpoint::load(&model, &candle_core::Device::Cpu)?;
        let mc = loaded.model.net.config().clone();
        layout = mc.layout.clone();
        let training = loaded.meta.training.clone().unwrap_or_default();
        let tconf = &training["config"];
        let flag = |k: &str| tconf["loss"][k].as_bool().unwrap_or(false);
        let loss = format!(
            "ce{}{}",
            if flag("mixup") { "+mixup" } else { "" },
            if flag("temporal_clustering") {
                "+tc"
            } else {
                ""
            }
        );
        let own = [rep.protocol_metrics()];
        let pms = if rep.protocols.is_empty() {
            &own[..]
        } else {
            &rep.protocols[..]
        };
        rows.push(TableRow {
            system,
            config: cfg_path.clone(),
            model,
            trained,
            encoder: mc.encoder.name().into(),
            decoder: mc.decoder.name().into(),
            params: loaded.model.num_params(),
            widths: mc.encoder_widths,
            epochs: tconf["optim"]["epochs"].as_u64(),
            best_epoch: training["epoch"].as_u64(),
            loss,
            protocols: pms
                .iter()
                .filter_map(|p| {
                    p.metrics.clone().map(|metrics| ProtocolRow {
                        protocol: p.protocol,
                        metrics,
                    })
                })
                .collect(),
        });
    }
    let table = Table {
        data: req.data.to_path_buf(),
        layout,
        test_bags: req.bags.len(),
        rows,
    };
    std::fs::create_dir_all(req.out)?;
    write_atomic(
        &req.out.join("table.json"),
        serde_json::to_string_pretty(&table)? + "\n",
    )?;
    let md = markdown(&table);
    write_atomic(&req.out.join("table.md"), md.clone())?;
    print!("{md}");
    println!("table in {}", req.out.join("table.md").display());
    Ok(table)
}

fn params(n: usize) -> String {
    format!("{:.2} M", n as f64 / 1e6)
}

/// Table I as markdown: our rows, then the paper's for the layout, labelled as other data.
pub fn markdown(t: &Table) -> String {
    use std::fmt::Write;
    let cols = TABLE_HEADER;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Table I on {} ({} test bags, layout {})\n",
        t.data.display(),
        t.test_bags,
        t.layout
    );
    let _ = writeln!(
        s,
        "| system | encoder | decoder | widths | epochs (kept) | loss | params | protocol | {cols} | \
         ACC_OOD e2e | h e2e |"
    );
    let _ = writeln!(s, "|{}", "---|".repeat(18));
    let opt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
    let num = |v: Option<u64>| v.map_or("-".into(), |v| v.to_string());
    for r in &t.rows {
        for pr in &r.protocols {
            let m = &pr.metrics;
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:?} | {} ({}) | {} | {} | {} | {} | {} | {} |",
                r.system,
                r.encoder,
                r.decoder,
                r.widths,
                num(r.epochs),
                num(r.best_epoch),
                r.loss,
                params(r.params),
                pr.protocol.name(),
                m.table_row(),
                opt(m.acc_ood_e2e),
                opt(m.h_score_e2e)
            );
        }
    }
    let paper: &[PaperRow] = match t.layout.as_str() {
        "bimacs" => &PAPER_BIMACS,
        "h2o" => &PAPER_H2O,
        _ => &[],
    };
    if !paper.is_empty() {
        let _ = writeln!(
            s,
            "\nOther data: the paper's Table I on the real {} data set (offline protocol), \
             not comparable with the rows above.\n",
            if t.layout == "h2o" { "H2O" } else { "Bimacs" }
        );
        let _ = writeln!(s, "| system | params | {cols} |");
        let _ = writeln!(s, "|{}", "---|".repeat(10));
        for (name, p, v) in paper {
            let vals: Vec<String> = v.iter().map(|x| format!("{x:.2}")).collect();
            let _ = writeln!(s, "| {name} (paper) | {p} | {} |", vals.join(" | "));
        }
    }
    s
}
