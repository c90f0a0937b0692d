//! `hint generate`: text segments → N-person motion, written as InterHuman npy, BVH per
//! person and the HTML viewer ([`crate::hint::export`]).
//!
//! Each `--text` is one segment; its `--frames` (default 150, repeated from the last
//! given value) is its T_N and sets how many K-frame windows it drives (⌈T_N / K⌉). The
//! output holds the H start frames and then every generated window, so a segment list of
//! total F frames gives H + K·Σ⌈T_N/K⌉ frames.
//!
//! Each window's joints are projected onto the start pose's bone lengths
//! ([`crate::hint::bone_projection`]) unless `--free-bones` is given; `--history rest`
//! stands on the model's own rest bone lengths when it has them
//! ([`crate::hint::generate::MotionCodec::rest_bones`]). At the end the
//! [`crate::hint::motion_stats`] summary of the written scene is printed.

use crate::hint::canonical::{H, K};
use crate::hint::diffusion::{Sampler, DEFAULT_GUIDANCE};
use crate::hint::export::{write_scene, GeneratedScene, Segment};
use crate::hint::generate::{rest_histories_for, Generator, SampleOptions};
use crate::hint::io::bvh::Bvh;
use crate::hint::io::interhuman::read_person;
use crate::hint::retarget::{convert_bvh, BvhConversion, JointMapping};
use crate::hint::skeleton::Pose;
use crate::hint::train_diffusion_cli::{load_vae, TextTable};
use clap::Args;
use std::path::{Path, PathBuf};

/// The shipped model: the `small` preset trained on the CMU pairs (both stages, about 30
/// minutes each on 2 cores; `models/README.md` says how). Its config names its VAE as
/// `../vae`, relative to the denoiser folder.
pub const DEFAULT_MODEL: &str = "models/cmu-small/denoiser";

/// The VAE folder a denoiser's config names: as written when it exists (an absolute path,
/// or one relative to the working directory), else relative to the denoiser folder, so
/// a model folder pair can be moved together.
pub fn recorded_vae_dir(model_dir: &Path, recorded: &str) -> PathBuf {
    let p = PathBuf::from(recorded);
    if p.is_relative() && !p.exists() {
        model_dir.join(p)
    } else {
        p
    }
}

/// `hint generate` arguments.
#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// Denoiser folder (`hint train diffusion` output's `model/`); the default is the
    /// small model trained on the CMU pairs that ships with hint.
    #[arg(long, default_value = DEFAULT_MODEL)]
    pub model: PathBuf,
    /// VAE folder (default: the one the denoiser was trained with).
    #[arg(long)]
    pub vae: Option<PathBuf>,
    /// Text segments in order (repeatable).
    #[arg(long, required = true)]
    pub text: Vec<String>,
    /// Frames T_N of each segment (repeatable; the last value repeats).
    #[arg(long)]
    pub frames: Vec<usize>,
    /// Number of persons.
    #[arg(long, default_value_t = 2)]
    pub persons: usize,
    /// Start pose: `rest` (standing on a circle, facing each other) or one BVH/npy file
    /// per person (repeat the flag).
    #[arg(long, default_values = ["rest"])]
    pub history: Vec<String>,
    /// Seed of the sampler.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Classifier-free guidance weight (DART's 5; 1 disables guidance).
    #[arg(long, default_value_t = DEFAULT_GUIDANCE)]
    pub guidance: f32,
    /// Sampler: ancestral or ddim.
    #[arg(long, default_value = "ancestral")]
    pub sampler: String,
    /// Output folder.
    #[arg(long, default_value = "out/generated")]
    pub out: PathBuf,
    /// Text-encoder folder (default: HINT_TEXT_ENCODER or the cache).
    #[arg(long)]
    pub text_encoder: Option<PathBuf>,
    /// Keep the decoded bone lengths (no projection onto the start pose's skeleton). The
    /// seam blend moves joints one by one and so changes bone lengths near the window
    /// seams; add `--no-seam-blend` for the decoder's raw output.
    #[arg(long)]
    pub free_bones: bool,
    /// Keep each window's first frames as decoded (no blending of the seam onto the
    /// history; see `src/hint/seam.rs`).
    #[arg(long)]
    pub no_seam_blend: bool,
}

/// The last H + 1 frames of one person from a BVH or InterHuman npy file.
pub fn history_from_file(path: &Path) -> Result<Vec<Pose>, String> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let what = path.display().to_string();
    let motion = match ext.as_str() {
        "npy" => read_person(path)?,
        "bvh" => {
            let bvh = Bvh::read(path)?;
            let mapping = JointMapping::detect(&bvh, None, &what)?;
            let mut m = convert_bvh(&bvh, &BvhConversion::for_family(mapping.family), 0, &what)?;
            crate::hint::retarget::floor_person(&mut m);
            m
        }
        _ => {
            return Err(format!(
                "--history {what}: expected `rest`, a .bvh or a .npy file"
            ))
        }
    };
    if motion.positions.len() < H + 1 {
        return Err(format!(
            "--history {what}: {} frames, the history needs {}",
            motion.positions.len(),
            H + 1
        ));
    }
    Ok(motion.positions[..H + 1].to_vec())
}

/// Runs `hint generate`.
pub fn run(a: GenerateArgs) -> Result<(), String> {
    if a.persons < 2 {
        return Err(format!(
            "--persons {}: HINT generates 2 or more persons",
            a.persons
        ));
    }
    if a.frames.contains(&0) {
        return Err("--frames must be positive".into());
    }
    let sampler = Sampler::parse(&a.sampler)?;
    let (model, meta) = crate::hint::denoiser::Denoiser::load(&a.model)?;
    let vae_dir = a
        .vae
        .clone()
        .unwrap_or_else(|| recorded_vae_dir(&a.model, &meta.vae));
    let vae = load_vae(&vae_dir).map_err(|e| format!("{e} (pass --vae)"))?;
    let history: Vec<Vec<Pose>> = if a.history.len() == 1 && a.history[0] == "rest" {
        rest_histories_for(&vae, a.persons, 0.6)
            .map_err(|e| format!("{}: {e}", vae_dir.display()))?
    } else if a.history.len() == a.persons {
        a.history
            .iter()
            .map(|h| history_from_file(Path::new(h)))
            .collect::<Result<_, _>>()?
    } else {
        return Err(format!(
            "--history: give `rest` or one file per person ({} persons, {} files)",
            a.persons,
            a.history.len()
        ));
    };
    let mut texts = TextTable::open(a.text_encoder.as_deref())?;
    let frames_of = |i: usize| a.frames.get(i).or(a.frames.last()).copied().unwrap_or(150);
    let opts = SampleOptions {
        sampler,
        guidance: a.guidance,
    };
    let mut gen = Generator::new(
        &model,
        &vae,
        &history,
        texts.get(&a.text[0])?,
        frames_of(0),
        opts,
        a.seed,
    )?;
    gen.set_bone_projection(!a.free_bones);
    gen.set_seam_blend(!a.no_seam_blend);
    let mut persons: Vec<Vec<Pose>> = gen.initial_frames().to_vec();
    let mut segments = Vec::new();
    let total: usize = (0..a.text.len()).map(|i| frames_of(i).div_ceil(K)).sum();
    let bar = crate::hint::progress::bar(total as u64, 0, "windows");
    for (i, caption) in a.text.iter().enumerate() {
        if i > 0 {
            gen.set_text(texts.get(caption)?, frames_of(i));
        }
        let start = persons[0].len();
        for _ in 0..frames_of(i).div_ceil(K) {
            let w = gen.next_window();
            for (p, f) in persons.iter_mut().zip(w.poses) {
                p.extend(f);
            }
            bar.inc(1);
        }
        segments.push(Segment {
            caption: caption.clone(),
            start: if i == 0 { 0 } else { start },
            end: persons[0].len(),
        });
    }
    crate::hint::progress::finish(bar);
    let scene = GeneratedScene {
        persons,
        fps: crate::hint::io::interhuman::FPS,
        segments,
    };
    let files = write_scene(&a.out, &scene)?;
    println!(
        "{} persons × {} frames; wrote {} files to {} (open viewer.html)",
        scene.persons.len(),
        scene.persons[0].len(),
        files.len(),
        a.out.display()
    );
    let stats = crate::hint::motion_stats::scene_stats(&scene.persons, scene.fps);
    println!(
        "stats (hint stats {} for the table):\n{}",
        a.out.display(),
        crate::hint::motion_stats::summary(&stats)
    );
    Ok(())
}
