//! Training data: clips from an InterHuman folder or a BVH-pair folder (interchangeable),
//! deterministic splits, per-dimension normalisation statistics, a sampler of runs of
//! consecutive windows (for scheduled-history training), InterGen's mirror and
//! person-order augmentations, and the tensors handed to the models.
//!
//! Tensor layouts at the boundary (all normalised with [`NormStats`]):
//! * `history`  `[B, N, H, D]`: each person's H history frames in its own canonical frame;
//! * `future`   `[B, N, K, D]`: each person's K future frames in the same frame;
//! * `partner_history` `[B, N, N, H, D]`: `[b, i, j]` = person j's history in i's frame (Eq. 6);
//! * `relative` `[B, N, N, 9]`: `[b, i, j]` = 6D of R^{i←j} then T^{i←j} (Eq. 4), not normalised.
//!
//! with D = 262, H = 4, K = 16, N persons (equal within a batch).

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::canonical::{scene_window, window_starts, SceneWindow, H, K};
use crate::hint::features::{mirror_caption, mirror_positions, D};
use crate::hint::io::bvh_pairs::PairsDescription;
use crate::hint::io::interhuman::InterHumanFolder;
use crate::hint::rotations::motion_rotations_6d;
use crate::hint::skeleton::{mirror_joint, Scene, J};
use crate::tensor::{SeededRng, Tensor};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A dataset split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training clips.
    Train,
    /// Validation clips.
    Val,
    /// Test clips.
    Test,
}

impl Split {
    /// File stem (`train`, `val`, `test`).
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Split rule for BVH-pair folders, keyed on the trial id so a take never straddles
/// splits: trials sorted by id, the one at sorted index i goes to test when
/// `i % 10 == 9`, to val when `i % 10 == 8`, else to train.
pub fn split_of_trial(sorted_index: usize) -> Split {
    match sorted_index % 10 {
        9 => Split::Test,
        8 => Split::Val,
        _ => Split::Train,
    }
}

/// Where clips come from: the two layouts are interchangeable inputs to training.
#[derive(Clone, Debug)]
pub enum MotionSource {
    /// An InterHuman-layout folder.
    InterHuman(InterHumanFolder),
    /// A BVH-pair folder and its description.
    BvhPairs(PathBuf, PairsDescription),
}

impl MotionSource {
    /// Opens `root` as InterHuman (if it has `motions_processed/`) or as a BVH-pair folder.
    pub fn open(root: &Path) -> Result<MotionSource, String> {
        if root.join("motions_processed").is_dir() {
            return Ok(MotionSource::InterHuman(InterHumanFolder::open(root)?));
        }
        Ok(MotionSource::BvhPairs(
            root.to_path_buf(),
            PairsDescription::detect(root)?,
        ))
    }

    /// Opens `root` as a BVH-pair folder described by the file `description`
    /// (for folders that hold no `hint-dataset.json` and may be read-only).
    pub fn open_described(root: &Path, description: &Path) -> Result<MotionSource, String> {
        Ok(MotionSource::BvhPairs(
            root.to_path_buf(),
            PairsDescription::read(description)?,
        ))
    }

    /// Clip ids of a split.
    pub fn split_ids(&self, split: Split) -> Result<Vec<String>, String> {
        match self {
            MotionSource::InterHuman(f) => f.split(split.name()),
            MotionSource::BvhPairs(_, d) => {
                let mut trials: Vec<&str> = d.takes.iter().map(|t| t.trial.as_str()).collect();
                trials.sort();
                trials.dedup();
                Ok(d.takes
                    .iter()
                    .filter(|t| {
                        let i = trials.binary_search(&t.trial.as_str()).unwrap_or(0);
                        split_of_trial(i) == split
                    })
                    .map(|t| t.id.clone())
                    .collect())
            }
        }
    }

    /// Every clip id.
    pub fn all_ids(&self) -> Result<Vec<String>, String> {
        match self {
            MotionSource::InterHuman(f) => f.ids(),
            MotionSource::BvhPairs(_, d) => Ok(d.takes.iter().map(|t| t.id.clone()).collect()),
        }
    }

    /// Loads one clip.
    pub fn load(&self, id: &str) -> Result<Scene, String> {
        match self {
            MotionSource::InterHuman(f) => f.load(id),
            MotionSource::BvhPairs(root, d) => {
                let take = d.takes.iter().find(|t| t.id == id).ok_or_else(|| {
                    format!("{}: no take {id:?} in the description", root.display())
                })?;
                d.load_take(root, take)
            }
        }
    }
}

/// A loaded clip with the rotation blocks of every person (from the source, or derived
/// by [`motion_rotations_6d`] for position-only sources).
#[derive(Clone, Debug)]
pub struct Clip {
    /// The scene.
    pub scene: Scene,
    /// `rotations[i][t]`: person i's 126-wide rotation block at frame t.
    pub rotations: Vec<Vec<[f32; 126]>>,
}

impl Clip {
    /// Wraps a scene, deriving missing rotations.
    pub fn new(scene: Scene) -> Clip {
        let rotations = scene
            .persons
            .iter()
            .map(|p| {
                p.rotations
                    .clone()
                    .unwrap_or_else(|| motion_rotations_6d(&p.positions))
            })
            .collect();
        Clip { scene, rotations }
    }

    /// Consecutive window starts of this clip.
    pub fn window_starts(&self) -> Vec<usize> {
        window_starts(self.scene.frames())
    }

    /// The window at `start`.
    pub fn window(&self, start: usize) -> SceneWindow {
        scene_window(&self.scene, &self.rotations, start)
    }

    /// InterGen's mirror ("swap") augmentation: x negated, left/right exchanged in
    /// positions, rotations (6D components 1, 2, 4 negated) and captions.
    pub fn mirrored(&self) -> Clip {
        let mut scene = self.scene.clone();
        for p in scene.persons.iter_mut() {
            p.positions = mirror_positions(&p.positions);
            p.rotations = None;
        }
        scene.captions = scene.captions.iter().map(|c| mirror_caption(c)).collect();
        scene.id = format!("M{}", scene.id);
        let rotations = self
            .rotations
            .iter()
            .map(|r| mirror_rotation_blocks(r))
            .collect();
        Clip { scene, rotations }
    }

    /// The clip with its persons in `order` (InterGen's person swap for N = 2).
    pub fn reordered(&self, order: &[usize]) -> Clip {
        let mut scene = self.scene.clone();
        scene.persons = order
            .iter()
            .map(|&i| self.scene.persons[i].clone())
            .collect();
        Clip {
            scene,
            rotations: order.iter().map(|&i| self.rotations[i].clone()).collect(),
        }
    }
}

/// Mirrors rotation blocks by InterGen's 6D rule (see [`crate::hint::features::mirror_features`]).
pub fn mirror_rotation_blocks(blocks: &[[f32; 126]]) -> Vec<[f32; 126]> {
    blocks
        .iter()
        .map(|b| {
            let mut o = [0.0f32; 126];
            for j in 1..J {
                let m = mirror_joint(j);
                for k in 0..6 {
                    let s = if matches!(k, 1 | 2 | 4) { -1.0 } else { 1.0 };
                    o[(m - 1) * 6 + k] = s * b[(j - 1) * 6 + k];
                }
            }
            o
        })
        .collect()
}

/// Per-dimension mean and standard deviation of the 262-d canonical window features
/// (shared by all persons, left/right symmetric because mirrored copies are included).
/// Saved with the models (JSON).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    /// `[262]` means.
    pub mean: Vec<f32>,
    /// `[262]` standard deviations; dimensions that never vary (std < 1e-4) get 1, and
    /// none is below a quarter of its feature block's median ([`floor_stds`]).
    pub std: Vec<f32>,
}

impl NormStats {
    /// Statistics over every feature frame of every window of every person of `clips`
    /// and of their mirrored copies, accumulated in f64.
    pub fn compute(clips: &[Clip]) -> NormStats {
        let mut sum = vec![0.0f64; D];
        let mut sq = vec![0.0f64; D];
        let mut n = 0usize;
        for c in clips {
            for clip in [c.clone(), c.mirrored()] {
                for s in clip.window_starts() {
                    for p in clip.window(s).persons {
                        for row in p.features.chunks_exact(D) {
                            for (k, &v) in row.iter().enumerate() {
                                sum[k] += v as f64;
                                sq[k] += (v as f64) * (v as f64);
                            }
                            n += 1;
                        }
                    }
                }
            }
        }
        let (mean, std) = mean_std(&sum, &sq, n);
        NormStats { mean, std }
    }

    /// `(x − mean) / std` over rows of width 262.
    pub fn normalize(&self, x: &mut [f32]) {
        for row in x.chunks_exact_mut(D) {
            for k in 0..D {
                row[k] = (row[k] - self.mean[k]) / self.std[k];
            }
        }
    }

    /// `x · std + mean` over rows of width 262.
    pub fn denormalize(&self, x: &mut [f32]) {
        for row in x.chunks_exact_mut(D) {
            for k in 0..D {
                row[k] = row[k] * self.std[k] + self.mean[k];
            }
        }
    }

    /// Writes the statistics as JSON (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let text = serde_json::to_string(self).map_err(|e| format!("{}: {e}", path.display()))?;
        crate::hint::io::write_atomic(path, text.as_bytes())
    }

    /// Reads statistics written by [`NormStats::save`], checking their width.
    pub fn load(path: &Path) -> Result<NormStats, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let s: NormStats = serde_json::from_str(&text)
            .map_err(|e| format!("{}: not normalisation statistics: {e}", path.display()))?;
        if s.mean.len() != D
            || s.std.len() != D
            || s.std.iter().any(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(format!(
                "{}: statistics must hold 262 means and 262 positive stds",
                path.display()
            ));
        }
        Ok(s)
    }
}

/// Normalised tensors of a batch of windows (layouts in the module docs).
#[derive(Clone, Debug)]
pub struct WindowBatch {
    /// `[B, N, H, D]`.
    pub history: Tensor,
    /// `[B, N, K, D]`.
    pub future: Tensor,
    /// `[B, N, N, H, D]`.
    pub partner_history: Tensor,
    /// `[B, N, N, 9]`.
    pub relative: Tensor,
    /// One caption per batch element.
    pub captions: Vec<String>,
}

/// Stacks windows (all with N persons) into normalised tensors.
pub fn batch(windows: &[(SceneWindow, String)], stats: &NormStats) -> WindowBatch {
    let b = windows.len();
    let n = windows.first().map_or(2, |w| w.0.persons.len());
    let (mut hist, mut fut, mut part, mut rel) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (w, _) in windows {
        assert_eq!(
            w.persons.len(),
            n,
            "dataset::batch: windows with {} and {n} persons",
            w.persons.len()
        );
        for i in 0..n {
            hist.extend_from_slice(w.persons[i].history());
            fut.extend_from_slice(w.persons[i].future());
            for j in 0..n {
                part.extend_from_slice(&w.partner_history[i][j]);
                rel.extend_from_slice(&w.relative[i][j].to_condition());
            }
        }
    }
    for x in [&mut hist, &mut fut, &mut part] {
        stats.normalize(x);
    }
    WindowBatch {
        history: Tensor::from_vec(hist, &[b, n, H, D]),
        future: Tensor::from_vec(fut, &[b, n, K, D]),
        partner_history: Tensor::from_vec(part, &[b, n, n, H, D]),
        relative: Tensor::from_vec(rel, &[b, n, n, 9]),
        captions: windows.iter().map(|w| w.1.clone()).collect(),
    }
}

/// The median length (metres) of each joint's bone from its parent over every frame of
/// every person of `clips`, indexed by the child joint (index 0, the pelvis, is 0): the
/// data's typical body, which generation uses for its standing rest pose. A mirrored
/// copy has the same lengths with left and right swapped, so the result is symmetrised
/// by averaging each bone with its mirror.
pub fn median_bone_lengths(clips: &[Clip]) -> [f32; crate::hint::skeleton::J] {
    use crate::hint::skeleton::{bone_lengths, mirror_joint, J};
    let mut per_bone: Vec<Vec<f32>> = vec![Vec::new(); J - 1];
    for c in clips {
        for p in &c.scene.persons {
            for pose in &p.positions {
                for (k, l) in bone_lengths(pose).iter().enumerate() {
                    per_bone[k].push(*l);
                }
            }
        }
    }
    let mut out = [0.0f32; J];
    for (k, v) in per_bone.iter_mut().enumerate() {
        if v.is_empty() {
            continue;
        }
        v.sort_by(f32::total_cmp);
        out[k + 1] = v[v.len() / 2];
    }
    let raw = out;
    for j in 1..J {
        out[j] = 0.5 * (raw[j] + raw[mirror_joint(j)]);
    }
    out
}

/// Per-channel mean and std from f64 sums and sums of squares over `n` rows; a
/// constant channel (std < 1e-4) gets std 1 so that normalising it cannot blow up, and
/// every other channel's std is raised to at least [`STD_FLOOR_FRACTION`] of the median
/// std of its feature block ([`floor_stds`]). Shared by [`NormStats::compute`] and the
/// VAE's window statistics; `sum.len()` is a multiple of 262 (one block set per person).
pub(crate) fn mean_std(sum: &[f64], sq: &[f64], n: usize) -> (Vec<f32>, Vec<f32>) {
    let n = n.max(1) as f64;
    let mean = sum.iter().map(|s| (s / n) as f32).collect();
    let mut std: Vec<f32> = sum
        .iter()
        .zip(sq)
        .map(|(s, q)| {
            let m = s / n;
            let v = ((q / n) - m * m).max(0.0).sqrt() as f32;
            if v < 1e-4 {
                1.0
            } else {
                v
            }
        })
        .collect();
    floor_stds(&mut std);
    (mean, std)
}

/// The floor under a channel's std, as a fraction of its block's median std.
pub const STD_FLOOR_FRACTION: f32 = 0.25;

/// Raises every std to at least [`STD_FLOOR_FRACTION`] × the median std of its block
/// (positions, velocities, rotations, contacts: the layout of
/// [`crate::hint::features`]), person by person for multi-person widths.
///
/// Why: a few 6D rotation channels barely move in the CMU training data (the spine
/// joints the retargeting keeps nearly rigid, std 0.008–0.03 against a block median of
/// 0.21). Divided by such a std, a small absolute difference on a held-out clip turns
/// into tens of standard deviations, and those three or four channels then dominate
/// every normalised loss and metric (measured: about a third of the VAE's validation
/// error came from three of them). With the floor those channels weigh like an ordinary
/// rotation channel; no channel that varies normally is touched (the velocity block's
/// smallest std is a third of its median, the position block's a quarter).
/// Constant channels (std exactly 1 from [`mean_std`]) are left alone.
pub fn floor_stds(std: &mut [f32]) {
    use crate::hint::features::{CONTACT, ROT, VEL};
    assert!(
        std.len().is_multiple_of(D),
        "floor_stds: width {} is not a multiple of {D}",
        std.len()
    );
    for person in std.chunks_exact_mut(D) {
        for (a, b) in [(0, VEL), (VEL, ROT), (ROT, CONTACT), (CONTACT, D)] {
            let block = &mut person[a..b];
            let mut sorted = block.to_vec();
            sorted.sort_by(f32::total_cmp);
            let floor = STD_FLOOR_FRACTION * sorted[sorted.len() / 2];
            for v in block.iter_mut() {
                *v = v.max(floor);
            }
        }
    }
}

/// `(clip, first window index)` of every run of `run_len` consecutive windows that fits
/// in `clips`; empty when no clip is long enough. Shared by [`WindowSampler`] and the
/// VAE trainer's run sampler.
pub(crate) fn run_starts(clips: &[Clip], run_len: usize) -> Vec<(usize, usize)> {
    clips
        .iter()
        .enumerate()
        .flat_map(|(c, clip)| {
            let w = clip.window_starts().len();
            (0..(w + 1).saturating_sub(run_len)).map(move |s| (c, s))
        })
        .collect()
}

/// Samples runs of `run_len` consecutive windows (window w + 1 starts K frames after
/// window w, so its history is the end of window w), for scheduled-history training.
/// Each run picks a clip (uniformly over runs that fit), an offset, the mirror
/// augmentation with probability 1/2 and a random person order, all from a seed.
pub struct WindowSampler {
    clips: Vec<Clip>,
    /// Mirrored copies, computed once (empty without augmentation).
    mirrored: Vec<Clip>,
    run_len: usize,
    augment: bool,
    rng: SeededRng,
    /// `(clip, first window index)` of every run that fits.
    runs: Vec<(usize, usize)>,
}

impl WindowSampler {
    /// A sampler over `clips` (train mode augments when `augment`).
    pub fn new(
        clips: Vec<Clip>,
        run_len: usize,
        augment: bool,
        seed: u64,
    ) -> Result<WindowSampler, String> {
        let run_len = run_len.max(1);
        let runs = run_starts(&clips, run_len);
        if runs.is_empty() {
            return Err(format!(
                "no clip is long enough for {run_len} consecutive windows ({} frames each)",
                H + K * run_len + 1
            ));
        }
        let mirrored = if augment {
            clips.iter().map(Clip::mirrored).collect()
        } else {
            Vec::new()
        };
        Ok(WindowSampler {
            clips,
            mirrored,
            run_len,
            augment,
            rng: SeededRng::new(seed),
            runs,
        })
    }

    /// Number of distinct runs.
    pub fn len(&self) -> usize {
        self.runs.len()
    }

    /// Whether there is no run (never true for a constructed sampler).
    pub fn is_empty(&self) -> bool {
        self.runs.is_empty()
    }

    /// The next run: `run_len` consecutive windows of one (augmented) clip and a caption.
    pub fn next_run(&mut self) -> (Vec<SceneWindow>, String) {
        let (c, w0) = self.runs[self.rng.below(self.runs.len())];
        let mut clip = &self.clips[c];
        let mut order: Vec<usize> = (0..clip.scene.persons.len()).collect();
        if self.augment {
            if self.rng.below(2) == 1 {
                clip = &self.mirrored[c];
            }
            self.rng.shuffle(&mut order);
        }
        let clip = clip.reordered(&order);
        let caption = if clip.scene.captions.is_empty() {
            String::new()
        } else {
            clip.scene.captions[self.rng.below(clip.scene.captions.len())].clone()
        };
        let starts = clip.window_starts();
        let windows = (0..self.run_len)
            .map(|k| clip.window(starts[w0 + k]))
            .collect();
        (windows, caption)
    }

    /// A batch of `b` runs as `run_len` batches (step k of every run in batch k).
    pub fn next_batches(&mut self, b: usize, stats: &NormStats) -> Vec<WindowBatch> {
        let runs: Vec<(Vec<SceneWindow>, String)> = (0..b).map(|_| self.next_run()).collect();
        (0..self.run_len)
            .map(|k| {
                let ws: Vec<(SceneWindow, String)> = runs
                    .iter()
                    .map(|(w, c)| (w[k].clone(), c.clone()))
                    .collect();
                batch(&ws, stats)
            })
            .collect()
    }
}

/// Loads the clips of a split, skipping clips too short for one window.
pub fn load_split(source: &MotionSource, split: Split) -> Result<Vec<Clip>, String> {
    let ids = source.split_ids(split)?;
    let mut out = Vec::new();
    for id in ids {
        let scene = source.load(&id)?;
        if scene.frames() > H + K {
            out.push(Clip::new(scene));
        }
    }
    Ok(out)
}
