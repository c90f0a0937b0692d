//! `hint data inspect` and `hint data convert`: the data pipeline from the command line.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::dataset::{MotionSource, Split};
use crate::hint::io::bvh::Bvh;
use crate::hint::io::bvh_write::write_smpl_bvh;
use crate::hint::io::interhuman::{read_person, write_scene, write_split};
use crate::hint::retarget::{
    convert_bvh, kept_range, metres_per_unit, BvhConversion, JointMapping,
};
use crate::hint::skeleton::{bone_lengths, PersonMotion, Scene, J};
use clap::Subcommand;
use std::path::{Path, PathBuf};

/// `hint data …` subcommands.
#[derive(Subcommand, Debug)]
pub enum DataCommand {
    /// Print persons, frames, fps, captions, pelvis-height and bone-length figures of a
    /// BVH file, an InterHuman folder or a BVH-pair folder.
    Inspect {
        /// A .bvh file, an .npy motion file, or a dataset folder.
        path: PathBuf,
        /// Dataset description (JSON) for a BVH-pair folder; default: the folder's
        /// hint-dataset.json or the built-in CMU layouts.
        #[arg(long)]
        describe: Option<PathBuf>,
        /// Print the dataset description in use (JSON) and stop.
        #[arg(long)]
        print_description: bool,
    },
    /// Convert a BVH-pair folder into an InterHuman-layout folder, or an InterHuman
    /// folder (or one .npy motion) into 22-joint BVH files.
    Convert {
        /// Input: BVH-pair folder, InterHuman folder or .npy file.
        input: PathBuf,
        /// Output folder (InterHuman layout or BVH files) or .bvh file.
        output: PathBuf,
        /// Output format: `interhuman` (default for BVH-pair input) or `bvh`.
        #[arg(long)]
        to: Option<String>,
        /// Dataset description (JSON) for a BVH-pair input folder.
        #[arg(long)]
        describe: Option<PathBuf>,
    },
}

/// Runs a `hint data` subcommand.
pub fn run(cmd: DataCommand) -> Result<(), String> {
    match cmd {
        DataCommand::Inspect {
            path,
            describe,
            print_description,
        } => inspect(&path, describe.as_deref(), print_description),
        DataCommand::Convert {
            input,
            output,
            to,
            describe,
        } => convert(&input, &output, to.as_deref(), describe.as_deref()),
    }
}

/// Sanity figures over a set of persons' motions.
#[derive(Clone, Debug, Default)]
pub struct Figures {
    /// Person-clips measured.
    pub persons: usize,
    /// Frames measured (all persons).
    pub frames: usize,
    /// Mean pelvis height above the person's floor, metres.
    pub pelvis_mean: f32,
    /// 5th and 95th percentiles of the pelvis height.
    pub pelvis_p5_p95: (f32, f32),
    /// Largest relative bone-length spread `(max − min) / mean` over all persons and bones.
    pub bone_spread_max: f32,
    /// Mean length of each of the 21 bones, metres.
    pub bone_mean: [f32; J - 1],
    /// Mean and 99th percentile joint speed, m/s.
    pub speed_mean_p99: (f32, f32),
}

fn percentile(v: &mut [f32], q: f32) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f32 * q).round() as usize]
}

/// Computes [`Figures`] for motions at `fps`.
pub fn figures(motions: &[&PersonMotion], fps: f32) -> Figures {
    let mut pelvis = Vec::new();
    let mut speeds = Vec::new();
    let mut spread = 0.0f32;
    let mut bone_sum = [0.0f64; J - 1];
    let mut frames = 0usize;
    for m in motions {
        let mut lo = [f32::INFINITY; J - 1];
        let mut hi = [0.0f32; J - 1];
        let mut sum = [0.0f64; J - 1];
        for (t, p) in m.positions.iter().enumerate() {
            pelvis.push(p[0].y);
            let b = bone_lengths(p);
            for k in 0..J - 1 {
                lo[k] = lo[k].min(b[k]);
                hi[k] = hi[k].max(b[k]);
                sum[k] += b[k] as f64;
            }
            if t > 0 {
                for j in 0..J {
                    speeds.push((p[j] - m.positions[t - 1][j]).length() * fps);
                }
            }
        }
        let n = m.frames().max(1) as f64;
        for k in 0..J - 1 {
            let mean = (sum[k] / n) as f32;
            bone_sum[k] += sum[k] / n;
            if mean > 1e-6 {
                spread = spread.max((hi[k] - lo[k]) / mean);
            }
        }
        frames += m.frames();
    }
    let np = motions.len().max(1) as f64;
    let mut bone_mean = [0.0f32; J - 1];
    for k in 0..J - 1 {
        bone_mean[k] = (bone_sum[k] / np) as f32;
    }
    let pelvis_mean = pelvis.iter().sum::<f32>() / pelvis.len().max(1) as f32;
    let speed_mean = speeds.iter().sum::<f32>() / speeds.len().max(1) as f32;
    Figures {
        persons: motions.len(),
        frames,
        pelvis_mean,
        pelvis_p5_p95: (percentile(&mut pelvis, 0.05), percentile(&mut pelvis, 0.95)),
        bone_spread_max: spread,
        bone_mean,
        speed_mean_p99: (speed_mean, percentile(&mut speeds, 0.99)),
    }
}

fn print_figures(f: &Figures) {
    println!(
        "pelvis height: mean {:.3} m, 5-95% {:.3}..{:.3} m",
        f.pelvis_mean, f.pelvis_p5_p95.0, f.pelvis_p5_p95.1
    );
    println!(
        "bone lengths: max relative spread over time {:.4} % (21 bones, every person)",
        f.bone_spread_max * 100.0
    );
    let b: Vec<String> = f.bone_mean.iter().map(|v| format!("{v:.3}")).collect();
    println!("bone means (m, child joints 1..21): {}", b.join(" "));
    println!(
        "joint speed: mean {:.3} m/s, p99 {:.3} m/s",
        f.speed_mean_p99.0, f.speed_mean_p99.1
    );
}

/// The conversion for a lone BVH: the one of the dataset description (two folders up,
/// as in `cmu-salsa/60/60_01_scaled.bvh`) that lists this file, else the family's default.
fn conversion_for_file(path: &Path, family: &str) -> (BvhConversion, String) {
    for up in [path.parent(), path.parent().and_then(Path::parent)]
        .into_iter()
        .flatten()
    {
        if let Ok(d) = crate::hint::io::bvh_pairs::PairsDescription::detect(up) {
            let listed = d
                .takes
                .iter()
                .flat_map(|t| t.files.iter())
                .any(|f| up.join(f) == path);
            if listed {
                return (d.conversion, format!("description of {}", d.name));
            }
        }
    }
    (
        BvhConversion::for_family(family),
        "header frame rate".into(),
    )
}

fn open_source(path: &Path, describe: Option<&Path>) -> Result<MotionSource, String> {
    match describe {
        Some(d) => MotionSource::open_described(path, d),
        None => MotionSource::open(path),
    }
}

fn inspect(path: &Path, describe: Option<&Path>, print_description: bool) -> Result<(), String> {
    if !path.exists() {
        return Err(format!("{}: no such file or folder", path.display()));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    if path.is_file() && ext.eq_ignore_ascii_case("bvh") {
        let bvh = Bvh::read(path)?;
        let what = path.display().to_string();
        let mapping = JointMapping::detect(&bvh, None, &what)?;
        let (conv, source) = conversion_for_file(path, mapping.family);
        let scale = metres_per_unit(&bvh, &mapping, conv.units, &what)?;
        let (start, kept) = kept_range(&bvh, &conv, &what)?;
        println!("file: {what}");
        println!(
            "joints: {} ({} channels), skeleton family {}",
            bvh.joints.len(),
            bvh.channels,
            mapping.family
        );
        println!(
            "frames: {} at header fps {:.3}; kept {kept} from frame {start}",
            bvh.frames(),
            1.0 / bvh.frame_time
        );
        let rule = match conv.units {
            crate::hint::retarget::Units::Auto => "derived: rest pelvis 0.93 m above lowest joint",
            crate::hint::retarget::Units::MetresPerUnit(_) => "fixed by the conversion",
        };
        println!("units: {scale:.6} m per file unit ({rule})");
        let mut m = convert_bvh(&bvh, &conv, start, &what)?;
        crate::hint::retarget::floor_person(&mut m);
        println!(
            "resampled: {} frames at {} fps from {} fps ({source})",
            m.frames(),
            conv.target_fps,
            conv.fps_override.unwrap_or(1.0 / bvh.frame_time)
        );
        print_figures(&figures(&[&m], conv.target_fps));
        return Ok(());
    }
    if path.is_file() && ext.eq_ignore_ascii_case("npy") {
        let m = read_person(path)?;
        println!("file: {}\nframes: {} at 30 fps", path.display(), m.frames());
        print_figures(&figures(&[&m], 30.0));
        return Ok(());
    }
    let source = open_source(path, describe)?;
    if print_description {
        match &source {
            MotionSource::BvhPairs(_, d) => {
                let text = serde_json::to_string_pretty(d).map_err(|e| e.to_string())?;
                println!("{text}");
                return Ok(());
            }
            MotionSource::InterHuman(_) => {
                return Err(format!(
                    "{}: an InterHuman folder has no BVH description",
                    path.display()
                ))
            }
        }
    }
    let (name, fps_note) = match &source {
        MotionSource::InterHuman(_) => ("InterHuman folder".to_string(), "30 fps".to_string()),
        MotionSource::BvhPairs(_, d) => (
            format!("BVH-pair folder ({})", d.name),
            format!(
                "source {} fps ({}), resampled to {} fps; family {}; T-pose dropped: {}; stuck channels trimmed: {}",
                d.conversion.fps_override.map_or("header".to_string(), |f| f.to_string()),
                if d.conversion.fps_override.is_some() { "dataset description" } else { "BVH header" },
                d.conversion.target_fps,
                d.conversion.family.as_deref().unwrap_or("auto"),
                d.conversion.drop_first_frame,
                d.conversion.trim_stuck_channels
            ),
        ),
    };
    let ids = source.all_ids()?;
    let mut scenes: Vec<Scene> = Vec::new();
    for id in &ids {
        scenes.push(source.load(id)?);
    }
    println!("dataset: {} at {}", name, path.display());
    println!("frame rate: {fps_note}");
    let persons: Vec<usize> = scenes.iter().map(|s| s.persons.len()).collect();
    let frames: usize = scenes.iter().map(|s| s.frames()).sum();
    let fps = scenes.first().map_or(30.0, |s| s.fps);
    println!(
        "scenes: {}, persons per scene {}..{}, frames per person {} ({:.1} s), per scene {}..{}",
        scenes.len(),
        persons.iter().min().unwrap_or(&0),
        persons.iter().max().unwrap_or(&0),
        frames,
        frames as f32 / fps,
        scenes.iter().map(|s| s.frames()).min().unwrap_or(0),
        scenes.iter().map(|s| s.frames()).max().unwrap_or(0)
    );
    let mut caps: Vec<&str> = scenes
        .iter()
        .flat_map(|s| s.captions.iter().map(|c| c.as_str()))
        .collect();
    let total_caps = caps.len();
    caps.sort();
    caps.dedup();
    println!(
        "captions: {total_caps} ({} distinct), e.g. {:?}",
        caps.len(),
        &caps[..caps.len().min(4)]
    );
    for split in [Split::Train, Split::Val, Split::Test] {
        match source.split_ids(split) {
            Ok(v) => println!(
                "split {}: {} clips {:?}",
                split.name(),
                v.len(),
                &v[..v.len().min(3)]
            ),
            Err(e) => println!("split {}: {e}", split.name()),
        }
    }
    let all: Vec<&PersonMotion> = scenes.iter().flat_map(|s| s.persons.iter()).collect();
    print_figures(&figures(&all, fps));
    Ok(())
}

fn convert(
    input: &Path,
    output: &Path,
    to: Option<&str>,
    describe: Option<&Path>,
) -> Result<(), String> {
    if !input.exists() {
        return Err(format!("{}: no such file or folder", input.display()));
    }
    let ext = input.extension().and_then(|e| e.to_str()).unwrap_or("");
    if input.is_file() && ext.eq_ignore_ascii_case("npy") {
        let m = read_person(input)?;
        return write_smpl_bvh(output, &m.positions, 30.0);
    }
    let source = open_source(input, describe)?;
    let to = to.unwrap_or(match source {
        MotionSource::InterHuman(_) => "bvh",
        MotionSource::BvhPairs(..) => "interhuman",
    });
    let ids = source.all_ids()?;
    let bar = crate::hint::progress::bar(ids.len() as u64, 0, "clips");
    for id in &ids {
        bar.set_message(id.clone());
        // Resume: a clip whose outputs exist already is skipped.
        let done = match to {
            "interhuman" => output.join(format!("annots/{id}.txt")).is_file(),
            _ => output.join(format!("{id}_p1.bvh")).is_file(),
        };
        if !done {
            let scene = source.load(id)?;
            match to {
                "interhuman" => write_scene(output, &scene)?,
                "bvh" => {
                    for (k, p) in scene.persons.iter().enumerate() {
                        write_smpl_bvh(
                            &output.join(format!("{id}_p{}.bvh", k + 1)),
                            &p.positions,
                            scene.fps,
                        )?;
                    }
                }
                other => return Err(format!("--to {other:?}: expected interhuman or bvh")),
            }
        }
        bar.inc(1);
    }
    crate::hint::progress::finish(bar);
    if to == "interhuman" {
        for split in [Split::Train, Split::Val, Split::Test] {
            write_split(output, split.name(), &source.split_ids(split)?)?;
        }
    }
    println!("wrote {} clips to {}", ids.len(), output.display());
    Ok(())
}
