//! `owas import`: real datasets (Bimacs, H2O) into one MCAP bag per take.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;

use owas::data::import::{for_each_take, Format, ImportOptions};

/// Arguments of `owas import`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Source format: `gcn-hau` (GCN-HAU processed Bimacs), `kit` (KIT Bimacs derived data +
    /// ground truth), `h2o` (H2O cam4).
    #[arg(value_enum)]
    pub format: FormatArg,
    /// Source folder as unpacked (for gcn-hau also a single .json or .npz file).
    pub src: PathBuf,
    /// Output folder; bags go to OUT/<split>/<take>.mcap (OUT/<take>.mcap without a split).
    #[arg(long)]
    pub out: PathBuf,
    /// kit: the RGB-D folder (`bimacs_rgbd_data`) whose depth images lift the 2D body pose
    /// [default: SRC/bimacs_rgbd_data].
    #[arg(long)]
    pub rgbd: Option<PathBuf>,
    /// kit: subject number of the test split (leave-one-subject-out) [default: 1].
    #[arg(long)]
    pub test_subject: Option<u32>,
    /// kit: take number held out per task of the training subjects for validation [default: 9].
    #[arg(long)]
    pub val_take: Option<u32>,
    /// h2o: world coordinates (via cam_pose) instead of the cam4 camera frame.
    #[arg(long)]
    pub world: bool,
    /// Write all bags directly into OUT instead of per-split subfolders.
    #[arg(long)]
    pub flat: bool,
    /// Write each take as a rosbag2 directory (`<take>/<take>_0.mcap` with a
    /// `metadata.yaml`, what `ros2 bag info` and `ros2 bag play` open).
    #[arg(long)]
    pub rosbag2: bool,
}

/// [`Format`] on the command line, with the same names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    /// GCN-HAU processed Bimacs (`generated_data/`: test json, train/val npz).
    GcnHau,
    /// KIT Bimanual Actions derived data + ground truth (+ RGB-D depth for the body).
    Kit,
    /// H2O (two hands and objects), egocentric cam4.
    H2o,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::GcnHau => Format::GcnHau,
            FormatArg::Kit => Format::Kit,
            FormatArg::H2o => Format::H2o,
        }
    }
}

/// Runs `owas import`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let format = Format::from(args.format);
    let opts = ImportOptions {
        rgbd: args.rgbd.clone(),
        test_subject: args.test_subject,
        val_take: args.val_take,
        h2o_world: args.world,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut per_split: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let n = for_each_take(format, &args.src, &opts, &mut |take| {
        let split = take.split.map(|s| s.as_str()).unwrap_or("none");
        let dir = match (args.flat, take.split) {
            (false, Some(s)) => args.out.join(s.as_str()),
            _ => args.out.clone(),
        };
        std::fs::create_dir_all(&dir).map_err(|e| owas::Error::io(&dir, e))?;
        let path = if args.rosbag2 {
            let d = dir.join(&take.name);
            std::fs::create_dir_all(&d).map_err(|e| owas::Error::io(&d, e))?;
            let file = owas::bag::rosbag2::directory_file(&d);
            owas::bag::write_take(&file, &take)?;
            owas::bag::rosbag2::write_directory_metadata(&file)?;
            d
        } else {
            let path = dir.join(format!("{}.mcap", take.name));
            owas::bag::write_take(&path, &take)?;
            path
        };
        tracing::info!(bag = %path.display(), frames = take.skeletons.len(), "wrote");
        let e = per_split.entry(split.to_string()).or_default();
        e.0 += 1;
        e.1 += take.skeletons.len();
        Ok(())
    })
    .with_context(|| format!("importing {} from {}", format.as_str(), args.src.display()))?;
    println!(
        "imported {n} takes ({}) into {}",
        format.as_str(),
        args.out.display()
    );
    for (split, (takes, frames)) in per_split {
        println!("  {split}: {takes} takes, {frames} frames");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::ValueEnum;

    use super::*;

    #[test]
    fn format_names_on_the_command_line_are_the_library_names() {
        for f in FormatArg::value_variants() {
            let name = f.to_possible_value().expect("a visible value");
            assert_eq!(name.get_name(), Format::from(*f).as_str());
        }
    }
}
