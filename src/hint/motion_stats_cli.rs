//! `hint stats`: the [`crate::hint::motion_stats`] figures of generated scenes and of
//! ground-truth datasets, side by side in one table (one column per input).
//!
//! - `hint stats DIR...`: `hint generate` output folders (`person1.npy`, `person2.npy`, …
//!   in the InterHuman layout, Z-up, and `scene.json` with the frame rate). The npy files
//!   are read as written, **without** the readers' flooring at the lowest joint, so floor
//!   penetration below the generator's `y = 0` stays visible.
//! - `hint stats --data PATH... [--split train|val|test|all]`: every clip of a BVH-pair
//!   or InterHuman folder through [`MotionSource`], at the loaders' rate (30 fps, the
//!   rate of the training windows; each scene's own `fps` is used), each person floored
//!   at its lowest joint as in training. One column per folder, and a pooled column when
//!   there are several.
//! - `--json FILE` writes every column's [`StatsReport`] as JSON.

use crate::hint::dataset::{MotionSource, Split};
use crate::hint::features::zup_to_yup;
use crate::hint::io::npy::read_npy;
use crate::hint::motion_stats::{format_table, StatsAccumulator, StatsReport};
use crate::hint::skeleton::{Pose, J};
use clap::Args;
use glam::Vec3;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// `hint stats` arguments.
#[derive(Args, Debug)]
pub struct StatsArgs {
    /// `hint generate` output folders (person1.npy, person2.npy, ..., scene.json).
    pub dirs: Vec<PathBuf>,
    /// Ground-truth dataset folders (BVH-pair or InterHuman layout).
    #[arg(long, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Which clips of the datasets: train, val, test or all.
    #[arg(long, default_value = "all")]
    pub split: String,
    /// Also write the figures as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// A generated scene read back from a `hint generate` folder.
#[derive(Clone, Debug)]
pub struct GeneratedFolder {
    /// `persons[i]` = person i's poses (Y-up metres, as written).
    pub persons: Vec<Vec<Pose>>,
    /// Frame rate from `scene.json`.
    pub fps: f32,
    /// `(history_frames, window_frames)` from `scene.json` when it records them: where
    /// the window seams fall.
    pub windows: Option<(usize, usize)>,
}

/// Reads `person*.npy` (as many as `scene.json` lists) and the frame rate of a
/// `hint generate` output folder, without re-flooring.
pub fn read_generated(dir: &Path) -> Result<GeneratedFolder, String> {
    let meta_path = dir.join("scene.json");
    let text = std::fs::read_to_string(&meta_path).map_err(|e| {
        format!(
            "{}: cannot read ({e}); is {} a `hint generate` output folder?",
            meta_path.display(),
            dir.display()
        )
    })?;
    let meta: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| format!("{}: not JSON: {e}", meta_path.display()))?;
    let fps = meta
        .get("fps")
        .and_then(|v| v.as_f64())
        .filter(|f| f.is_finite() && *f > 0.0)
        .ok_or_else(|| format!("{}: needs a positive number `fps`", meta_path.display()))?
        as f32;
    let n = meta
        .get("persons")
        .and_then(|v| v.as_u64())
        .filter(|&n| n >= 1)
        .ok_or_else(|| {
            format!(
                "{}: needs a positive integer `persons`",
                meta_path.display()
            )
        })? as usize;
    let persons = (1..=n)
        .map(|k| read_positions(&dir.join(format!("person{k}.npy"))))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(p) = persons.iter().position(|p| p.len() != persons[0].len()) {
        return Err(format!(
            "{}: person1 has {} frames but person{} has {}",
            dir.display(),
            persons[0].len(),
            p + 1,
            persons[p].len()
        ));
    }
    let count = |key: &str| meta.get(key).and_then(|v| v.as_u64()).map(|v| v as usize);
    let windows = match (count("history_frames"), count("window_frames")) {
        (Some(h), Some(k)) if k > 0 => Some((h, k)),
        _ => None,
    };
    Ok(GeneratedFolder {
        persons,
        fps,
        windows,
    })
}

/// The joint positions of an InterHuman-layout `[T, W]` file (columns 0..66, Z-up) in
/// Y-up metres, as stored (no flooring).
pub fn read_positions(path: &Path) -> Result<Vec<Pose>, String> {
    let a = read_npy(path)?;
    let what = path.display();
    if a.shape.len() != 2 || a.shape[1] < J * 3 {
        return Err(format!(
            "{what}: expected a [T, W] motion array with W >= {}, found shape {:?}",
            J * 3,
            a.shape
        ));
    }
    let w = a.shape[1];
    if a.shape[0] == 0 {
        return Err(format!("{what}: the motion has no frames"));
    }
    a.data
        .chunks_exact(w)
        .enumerate()
        .map(|(t, row)| {
            let mut p = [Vec3::ZERO; J];
            for (j, v) in p.iter_mut().enumerate() {
                *v = zup_to_yup(Vec3::from_slice(&row[j * 3..j * 3 + 3]));
                if !v.is_finite() {
                    return Err(format!("{what}: frame {t} joint {j} is not finite"));
                }
            }
            Ok(p)
        })
        .collect()
}

fn parse_split(s: &str) -> Result<Option<Split>, String> {
    match s {
        "train" => Ok(Some(Split::Train)),
        "val" => Ok(Some(Split::Val)),
        "test" => Ok(Some(Split::Test)),
        "all" => Ok(None),
        other => Err(format!(
            "--split {other:?}: expected train, val, test or all"
        )),
    }
}

/// Adds every clip of one dataset folder's split to `acc` (and to `pooled`); returns
/// the number of clips and the frame rates seen.
fn add_dataset(
    path: &Path,
    split: Option<Split>,
    acc: &mut StatsAccumulator,
    pooled: &mut StatsAccumulator,
) -> Result<(usize, Vec<f32>), String> {
    if !path.exists() {
        return Err(format!("--data {}: no such folder", path.display()));
    }
    let source = MotionSource::open(path).map_err(|e| format!("--data {e}"))?;
    let ids = match split {
        Some(s) => source.split_ids(s)?,
        None => source.all_ids()?,
    };
    let bar = crate::hint::progress::bar(ids.len() as u64, 0, "clips");
    let mut rates = Vec::new();
    for id in &ids {
        bar.set_message(id.clone());
        let scene = source.load(id)?;
        let persons: Vec<Vec<Pose>> = scene.persons.iter().map(|p| p.positions.clone()).collect();
        acc.add_scene(&persons, scene.fps, 0.0);
        pooled.add_scene(&persons, scene.fps, 0.0);
        if !rates.contains(&scene.fps) {
            rates.push(scene.fps);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok((ids.len(), rates))
}

/// Runs `hint stats`.
pub fn run(a: StatsArgs) -> Result<(), String> {
    if a.dirs.is_empty() && a.data.is_empty() {
        return Err("give `hint generate` output folders and/or --data PATH...".into());
    }
    let split = parse_split(&a.split)?;
    let mut columns: Vec<(String, StatsReport)> = Vec::new();
    for dir in &a.dirs {
        let g = read_generated(dir)?;
        let mut acc = StatsAccumulator::default();
        acc.add_scene(&g.persons, g.fps, 0.0);
        if let Some((h, k)) = g.windows {
            for p in &g.persons {
                acc.add_seams(p, g.fps, h, k);
            }
        }
        println!(
            "{}: {} persons × {} frames at {} fps",
            dir.display(),
            g.persons.len(),
            g.persons[0].len(),
            g.fps
        );
        columns.push((column_name(dir), acc.report()));
    }
    let mut pooled = StatsAccumulator::default();
    for path in &a.data {
        let mut acc = StatsAccumulator::default();
        let (clips, rates) = add_dataset(path, split, &mut acc, &mut pooled)?;
        let rates: Vec<String> = rates.iter().map(|r| r.to_string()).collect();
        println!(
            "{}: {clips} clips ({} split) at {} fps",
            path.display(),
            a.split,
            rates.join(", ")
        );
        columns.push((column_name(path), acc.report()));
    }
    if a.data.len() > 1 {
        columns.push(("all data".to_string(), pooled.report()));
    }
    print!("{}", format_table(&columns));
    if let Some(path) = &a.json {
        #[derive(Serialize)]
        struct Column<'a> {
            name: &'a str,
            stats: &'a StatsReport,
        }
        let cols: Vec<Column> = columns
            .iter()
            .map(|(name, stats)| Column { name, stats })
            .collect();
        let text = serde_json::to_string_pretty(&cols)
            .map_err(|e| format!("--json {}: {e}", path.display()))?;
        crate::hint::io::write_atomic(path, text.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// A short column title: the last path component.
fn column_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}
