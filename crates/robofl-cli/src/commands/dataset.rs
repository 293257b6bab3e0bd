//! `robofl dataset info|frames`: look into a LeRobot dataset (v3.0 or v2.1, images or
//! video) as robofl reads it.

use std::ops::Range;
use std::path::PathBuf;

use anyhow::{bail, Result};
use robofl_lerobot::LeRobotDataset;

#[derive(clap::Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    command: DatasetCommand,
}

#[derive(clap::Subcommand)]
enum DatasetCommand {
    /// Codebase version, features (dtype, shape, codec), fps, episodes, frames and tasks.
    Info {
        /// Dataset root (the folder holding `meta/`).
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write an episode's camera frames as PNG, exactly as the reader hands them to the
    /// sampler (before resizing), with `index.json` (episode, frame, timestamp, feature).
    Frames {
        /// Dataset root.
        dir: PathBuf,
        /// The episode's `episode_index`.
        #[arg(long)]
        episode: usize,
        /// Frames `A..B` of the episode (half-open; `A` alone for one frame); default all.
        #[arg(long, value_parser = frame_range)]
        frames: Option<Range<usize>>,
        /// Camera feature (repeat for several); default every image and video feature.
        #[arg(long = "feature")]
        features: Vec<String>,
        /// Output folder (created; an existing non-empty one is refused).
        #[arg(long)]
        out: PathBuf,
        /// How far (seconds) the nearest video frame may lie from a frame's timestamp.
        #[arg(long, default_value_t = robofl_lerobot::views::DEFAULT_TOLERANCE_S, value_parser = super::flags::tolerance_seconds)]
        tolerance_s: f64,
    },
}

fn frame_range(text: &str) -> Result<Range<usize>, String> {
    let number = |s: &str| s.trim().parse::<usize>().map_err(|_| format!("'{s}' is not a frame number"));
    match text.split_once("..") {
        Some((a, b)) => Ok(number(a)?..number(b)?),
        None => {
            let a = number(text)?;
            Ok(a..a + 1)
        }
    }
}

pub fn dataset(args: DatasetArgs) -> Result<()> {
    match args.command {
        DatasetCommand::Info { dir, json } => info(dir, json),
        DatasetCommand::Frames { dir, episode, frames, features, out, tolerance_s } => {
            let dataset = LeRobotDataset::open(&dir)?;
            let written = dataset.export_frames(episode, frames, &features, tolerance_s, &out)?;
            let cameras: std::collections::BTreeSet<&str> =
                written.iter().map(|f| f.feature.as_str()).collect();
            println!(
                "wrote {} frames of episode {episode} ({}) to {}",
                written.len(),
                cameras.into_iter().collect::<Vec<_>>().join(", "),
                out.display()
            );
            Ok(())
        }
    }
}

fn info(dir: PathBuf, json: bool) -> Result<()> {
    let summary = LeRobotDataset::open(&dir)?.summary()?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!("dataset   {} (LeRobot {})", summary.root, summary.codebase_version);
    if let Some(robot) = &summary.robot_type {
        println!("robot     {robot}");
    }
    println!("fps       {}", summary.fps);
    println!("episodes  {}", summary.episodes);
    println!("frames    {}", summary.frames);
    println!("features");
    let width = summary.features.iter().map(|f| f.key.len()).max().unwrap_or(0);
    for f in &summary.features {
        let shape = f.shape.iter().map(usize::to_string).collect::<Vec<_>>().join("×");
        let storage = match f.dtype.as_str() {
            "video" => format!(
                "{} {} ({})",
                f.codec.as_deref().unwrap_or("?"),
                f.pix_fmt.as_deref().unwrap_or("?"),
                f.stream.as_deref().unwrap_or("no episode")
            ),
            "image" => "encoded in parquet".into(),
            _ => String::new(),
        };
        println!("  {:width$}  {:8} {:12} {storage}", f.key, f.dtype, shape);
    }
    println!("tasks");
    for t in &summary.tasks {
        println!("  {:>3}  {} ({} episodes)", t.index, t.task, t.episodes);
    }
    if summary.features.is_empty() {
        bail!("{}: the dataset declares no features", dir.display());
    }
    Ok(())
}
