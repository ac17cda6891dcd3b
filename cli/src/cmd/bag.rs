//! `owas bag info` and `owas bag repair`.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;

use owas::bag::{self, BagInfo, BagStatus};

/// Arguments of `owas bag`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: Command,
}

/// `owas bag` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// What a bag holds: topics, message counts, time range, record layout, damage.
    Info {
        /// Bags to describe.
        #[arg(required = true)]
        bags: Vec<PathBuf>,
    },
    /// Write the readable messages of a (damaged) bag into a new, valid bag with summary and
    /// index.
    Repair {
        /// The damaged bag.
        input: PathBuf,
        /// The repaired bag to write (must not be the input).
        output: PathBuf,
    },
}

/// Runs `owas bag`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Command::Info { bags } => {
            for (i, b) in bags.iter().enumerate() {
                let info = bag::inspect(b).with_context(|| format!("reading {}", b.display()))?;
                if i > 0 {
                    println!();
                }
                print!("{}", describe(&info));
            }
            Ok(())
        }
        Command::Repair { input, output } => {
            let r = bag::repair(&input, &output)
                .with_context(|| format!("repairing {}", input.display()))?;
            let health = r.salvage.health();
            if health.status == BagStatus::Unreadable {
                std::fs::remove_file(&output).ok();
                anyhow::bail!(
                    "nothing to repair in {}: {}",
                    input.display(),
                    health.describe()
                );
            }
            health.log(&input);
            println!(
                "wrote {} with {} messages ({}){}",
                output.display(),
                r.messages_written,
                health.short(),
                if r.messages_dropped > 0 {
                    format!("; {} messages without channel left out", r.messages_dropped)
                } else {
                    String::new()
                }
            );
            Ok(())
        }
    }
}

fn secs(ns: u64) -> String {
    format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
}

/// The `owas bag info` text, laid out like `ros2 bag info`.
pub fn describe(info: &BagInfo) -> String {
    let mut s = String::new();
    let l = &info.layout;
    let _ = writeln!(s, "Files:             {}", info.path.display());
    let _ = writeln!(s, "Bag size:          {} bytes", info.size);
    let _ = writeln!(
        s,
        "Storage id:        mcap (profile {}, written by {})",
        l.profile.as_deref().unwrap_or("?"),
        l.library.as_deref().unwrap_or("?")
    );
    match info.time_range {
        Some((a, b)) => {
            let _ = writeln!(s, "Duration:          {}s", secs(b - a));
            let _ = writeln!(s, "Start:             {}s (log time)", secs(a));
            let _ = writeln!(s, "End:               {}s (log time)", secs(b));
        }
        None => {
            let _ = writeln!(s, "Duration:          - (no message)");
        }
    }
    let _ = writeln!(s, "Messages:          {}", info.messages);
    let compression: Vec<&str> = l
        .compression
        .iter()
        .map(|c| if c.is_empty() { "none" } else { c.as_str() })
        .collect();
    let _ = writeln!(
        s,
        "Layout:            {} chunks ({}), {} message indexes, {} metadata, {} attachments; \
         data end {}, summary {} ({} chunk indexes), footer {}",
        l.chunks,
        if compression.is_empty() {
            "-".to_string()
        } else {
            compression.join(", ")
        },
        l.message_indexes,
        l.metadata_records,
        l.attachments,
        yes(l.data_end),
        yes(l.chunk_indexes > 0 || info.salvage.messages_expected.is_some()),
        l.chunk_indexes,
        yes(l.footer)
    );
    for (name, entries) in &info.metadata {
        let kv: Vec<String> = entries.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let _ = writeln!(s, "Metadata:          {name}: {}", kv.join(", "));
    }
    let w = info.topics.iter().map(|t| t.topic.len()).max().unwrap_or(0);
    for (i, t) in info.topics.iter().enumerate() {
        let _ = writeln!(
            s,
            "{}Topic: {:w$} | Type: {} | Count: {} | Serialization Format: {}",
            if i == 0 {
                "Topic information: "
            } else {
                "                   "
            },
            t.topic,
            if t.schema.is_empty() { "-" } else { &t.schema },
            t.messages,
            t.encoding
        );
    }
    let health = info.salvage.health();
    let _ = writeln!(s, "Status:            {}", health.short());
    for d in &health.damage {
        let lost = d
            .messages_lost
            .map_or(String::new(), |n| format!(" [{n} messages lost]"));
        let _ = writeln!(s, "Damage:            {d}{lost}");
    }
    if let Some(e) = info.salvage.messages_expected {
        let _ = writeln!(s, "Expected:          {e} messages (statistics record)");
    }
    s
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}
