//! Stage II: training the interaction-aware denoiser with the frozen motion VAE (paper
//! §3.4, Eq. 10, App. B.2; DART's recipe, METHOD-NOTES §2.3).
//!
//! Each optimiser step trains on window k of B runs of consecutive scene windows; every
//! person of a scene is one row (shared weights), so a step holds B·N rows. Per row:
//! x₀ = VAE-encoded sample of the future given the *current* history, divided by the
//! latent std; t ~ U{0..S−1}; x_t = q_sample(x₀, t, ε); the text is dropped with
//! probability 0.1 (classifier-free guidance); partners sit at random slot offsets.
//!
//! ```text
//! L = MSE(x̂₀, x₀) + MSE(Dec(x̂₀·σ_z, h), f_gt) + λ_aff L_aff + λ_dist L_dist + λ_ori L_ori (+ λ_pen L_pen)
//! ```
//! with the interaction terms (Eq. B-1..B-3, G-4..G-7) on the decoded joints of each
//! person and its next partner ((i + 1) mod N), both moved into the person's frame,
//! applied only on rows with t ≤ cut-off ([`crate::hint::interaction_losses`]). "The
//! person's frame" is the frame of its ground-truth future ([`SceneRows::future_frames`]),
//! the frame the reconstruction target and therefore the decoder's output live in, also
//! when the history is a predicted one whose own frame has drifted.
//!
//! Scheduled history ([`HistorySchedule`], the VAE stage's three phases, Table B-3's
//! equal thirds): after window k, the rows chosen for a predicted history of window k + 1
//! get it from the full S-step sampler (no guidance, as DART) and the decoder, then
//! [`next_history`] re-canonicalises it and composes the person's transform; partners'
//! histories and the relative transforms of window k + 1 follow from those.

use crate::autograd::{no_grad, Var};
use crate::hint::canonical::{Rigid, SceneWindow, K};
use crate::hint::conditions::{PersonConditions, TextCondition, WindowConditions};
use crate::hint::denoiser::Denoiser;
use crate::hint::diffusion::{Diffusion, Sampler, TEXT_DROP};
use crate::hint::features::D;
use crate::hint::generate::{
    denormalize, normalize, partner_condition, sample_latents, MotionCodec, SampleOptions,
};
use crate::hint::history_schedule::{next_history, HistorySchedule};
use crate::hint::interaction_losses::{
    interaction_loss, joint_positions, transform_joints, InteractionWeights,
    DEFAULT_CUTOFF_FRACTION,
};
use crate::nn::module::{adamw_step, named_params, take_grads, Ctx};
use crate::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use crate::nn::schedule::LrSchedule;
use crate::tensor::{SeededRng, Tensor};
use std::collections::HashMap;
use std::sync::Arc;

/// One person's state inside a training run: de-normalised history in its frame and
/// the frame (world → canonical).
#[derive(Clone, Debug)]
pub struct RunPerson {
    /// `[H, D]` de-normalised.
    pub history: Vec<f32>,
    /// World → this person's canonical frame.
    pub transform: Rigid,
}

/// A scene window prepared for the denoiser: the persons' current states, the ground-
/// truth futures (normalised, each in the person's own ground-truth frame), the text.
#[derive(Clone, Debug)]
pub struct SceneRows {
    /// Per person.
    pub persons: Vec<RunPerson>,
    /// Per person `[K, D]` normalised.
    pub futures: Vec<Vec<f32>>,
    /// Per person: world → the frame `futures` are expressed in (the ground-truth
    /// window's canonical frame; a predicted history replaces `persons[i].transform`,
    /// never this).
    pub future_frames: Vec<Rigid>,
    /// The caption's condition.
    pub text: Arc<TextCondition>,
    /// Window index in the clip.
    pub seq_index: usize,
    /// T_N: the clip's frame count.
    pub total_frames: usize,
}

impl SceneRows {
    /// From a ground-truth scene window.
    pub fn from_window(
        w: &SceneWindow,
        codec: &dyn MotionCodec,
        text: Arc<TextCondition>,
        total_frames: usize,
    ) -> SceneRows {
        SceneRows {
            persons: w
                .persons
                .iter()
                .map(|p| RunPerson {
                    history: p.history().to_vec(),
                    transform: p.transform,
                })
                .collect(),
            futures: w
                .persons
                .iter()
                .map(|p| {
                    let mut f = p.future().to_vec();
                    normalize(codec, &mut f);
                    f
                })
                .collect(),
            future_frames: w.persons.iter().map(|p| p.transform).collect(),
            text,
            seq_index: w.start / K,
            total_frames,
        }
    }

    /// Partner j's ground-truth future frame → person i's: moves j's future (decoded
    /// or ground truth) beside i's for the interaction losses.
    pub fn future_relative(&self, i: usize, j: usize) -> Rigid {
        Rigid::relative(&self.future_frames[i], &self.future_frames[j])
    }

    /// One condition row per person (partners moved into each person's frame, Eq. 6).
    pub fn conditions(&self, codec: &dyn MotionCodec) -> Vec<PersonConditions> {
        let n = self.persons.len();
        (0..n)
            .map(|i| {
                let me = &self.persons[i];
                let mut history = me.history.clone();
                normalize(codec, &mut history);
                let partners = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| {
                        let other = &self.persons[j];
                        partner_condition(codec, &me.transform, &other.transform, &other.history)
                    })
                    .collect();
                PersonConditions {
                    history,
                    partners,
                    text: self.text.clone(),
                    text_dropped: false,
                    seq_index: self.seq_index,
                    total_frames: self.total_frames,
                }
            })
            .collect()
    }
}

/// Losses of one step (plain numbers for logging).
#[derive(Clone, Copy, Debug, Default)]
pub struct StepLosses {
    /// The total.
    pub total: f32,
    /// Latent denoising MSE.
    pub denoise: f32,
    /// Decoded-feature MSE.
    pub rec: f32,
    /// Weighted interaction terms.
    pub interaction: f32,
}

/// Hyper-parameters of the step.
#[derive(Clone, Copy, Debug)]
pub struct StepConfig {
    /// Interaction λ's.
    pub weights: InteractionWeights,
    /// Weight of the decoded-feature reconstruction term.
    pub rec_weight: f32,
    /// Regularisers apply to rows with t ≤ cutoff.
    pub cutoff: usize,
    /// Text-drop probability.
    pub text_drop: f32,
}

impl StepConfig {
    /// Eq. 10 with Table B-3's λ's, reconstruction weight 1 (DART), the 70 % cut-off.
    pub fn paper(steps: usize) -> StepConfig {
        StepConfig {
            weights: InteractionWeights::default(),
            rec_weight: 1.0,
            cutoff: ((steps as f32 * DEFAULT_CUTOFF_FRACTION) as usize).saturating_sub(1),
            text_drop: TEXT_DROP,
        }
    }
}

/// Builds the step's graph for `scenes` and returns the loss Var with its numbers.
/// `ctx` decides dropout; `rng` draws steps, noise, text drops and partner shifts.
pub fn step_loss(
    model: &Denoiser,
    codec: &dyn MotionCodec,
    diffusion: &Diffusion,
    scenes: &[SceneRows],
    cfg: &StepConfig,
    ctx: &Ctx,
    rng: &mut SeededRng,
) -> (Var, StepLosses) {
    let mut rows = Vec::new();
    let mut futures = Vec::new();
    let mut pairs = Vec::new(); // (row, partner row, partner → row transform)
    for s in scenes {
        let base = rows.len();
        let n = s.persons.len();
        for (i, mut c) in s.conditions(codec).into_iter().enumerate() {
            c.text_dropped = rng.uniform() < cfg.text_drop;
            rows.push(c);
            futures.extend_from_slice(&s.futures[i]);
            let j = (i + 1) % n;
            pairs.push((base + i, base + j, s.future_relative(i, j)));
        }
    }
    let b = rows.len();
    let conds = WindowConditions::build(&rows, model.config.max_partners, Some(rng));
    let dz = model.config.latent_dim;
    let history = Var::constant(conds.history.clone());
    let future = Var::constant(Tensor::from_vec(futures, &[b, K, D]));
    let eval = Ctx::eval();
    let sd = codec.latent_std();
    let x0 = no_grad(|| {
        let (mu, logvar) = codec.encode(&eval, &history, &future);
        let eps = rng.normal_vec(b * dz);
        let (m, lv) = (mu.value(), logvar.value());
        let v: Vec<f32> = m
            .data()
            .iter()
            .zip(lv.data())
            .zip(eps)
            .map(|((&m, &l), e)| (m + (0.5 * l).exp() * e) / sd)
            .collect();
        Tensor::from_vec(v, &[b, dz])
    });
    let t: Vec<usize> = (0..b).map(|_| rng.below(diffusion.steps())).collect();
    let noise = Tensor::from_vec(rng.normal_vec(b * dz), &[b, dz]);
    let xt = diffusion.q_sample(&x0, &t, &noise);
    let x0_hat = model.forward(ctx, &Var::constant(xt), &t, &conds);
    let denoise = x0_hat.mse(&Var::constant(x0));
    let decoded = codec.decode(&eval, &x0_hat.mul_scalar(sd), &history);
    let rec = decoded.mse(&future);
    let (mean, std) = codec.stats();
    let pj = joint_positions(&decoded, mean, std);
    let gj = joint_positions(&future, mean, std);
    let me: Vec<usize> = pairs.iter().map(|p| p.0).collect();
    let other: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    let rel: Vec<Rigid> = pairs.iter().map(|p| p.2).collect();
    let pb = transform_joints(&pj.index_select(0, &other), &rel);
    let gb = transform_joints(&gj.index_select(0, &other), &rel);
    let ia = interaction_loss(
        &cfg.weights,
        (&pj.index_select(0, &me), &pb),
        (&gj.index_select(0, &me), &gb),
        &t,
        cfg.cutoff,
    );
    let total = denoise.add(&rec.mul_scalar(cfg.rec_weight)).add(&ia);
    let nums = StepLosses {
        total: total.value().item(),
        denoise: denoise.value().item(),
        rec: rec.value().item(),
        interaction: ia.value().item(),
    };
    (total, nums)
}

/// Replaces each chosen scene's histories by the model's own prediction of this window
/// (the S-step sampler without guidance, decoded, re-canonicalised): the scheduled
/// history of the next window. `next` holds the next window's ground-truth rows and is
/// updated in place where `use_pred` is set.
pub fn predicted_histories(
    model: &Denoiser,
    codec: &dyn MotionCodec,
    diffusion: &Diffusion,
    current: &[SceneRows],
    next: &mut [SceneRows],
    use_pred: &[bool],
    rng: &mut SeededRng,
) {
    let chosen: Vec<usize> = (0..current.len()).filter(|&i| use_pred[i]).collect();
    if chosen.is_empty() {
        return;
    }
    let rows: Vec<PersonConditions> = chosen
        .iter()
        .flat_map(|&i| current[i].conditions(codec))
        .collect();
    let conds = WindowConditions::build(&rows, model.config.max_partners, None);
    let opts = SampleOptions {
        sampler: Sampler::Ancestral,
        guidance: 1.0,
    };
    let z = sample_latents(model, diffusion, &conds, opts, codec.latent_std(), rng);
    let fut = no_grad(|| {
        codec
            .decode(
                &Ctx::eval(),
                &Var::constant(z),
                &Var::constant(conds.history.clone()),
            )
            .value()
            .data()
            .to_vec()
    });
    let mut r = 0;
    for &s in &chosen {
        for (p, cur) in current[s].persons.iter().enumerate() {
            let mut f = fut[r * K * D..(r + 1) * K * D].to_vec();
            denormalize(codec, &mut f);
            let (rel, h) = next_history(&cur.history, &f, D);
            next[s].persons[p] = RunPerson {
                history: h,
                transform: rel.compose(&cur.transform),
            };
            r += 1;
        }
    }
}

/// A plain training loop over pre-built runs (used by the CLI trainer and the tests):
/// `runs()` yields B runs of equal length; returns the loss of every step.
#[allow(clippy::too_many_arguments)]
pub fn train_loop(
    model: &Denoiser,
    codec: &dyn MotionCodec,
    cfg: &StepConfig,
    schedule: &HistorySchedule,
    lr: f64,
    steps: u64,
    rng: &mut SeededRng,
    mut runs: impl FnMut(&mut SeededRng) -> Vec<Vec<SceneRows>>,
    mut on_step: impl FnMut(u64, &StepLosses),
) -> Vec<StepLosses> {
    let diffusion = Diffusion::cosine(model.config.diffusion_steps);
    let params = named_params(model, "");
    let mut opt = AdamW::new(AdamWConfig::default());
    let sched = LrSchedule::LinearToZero {
        lr,
        total_steps: steps,
    };
    let mut out = Vec::new();
    let mut step = 0;
    while step < steps {
        let mut batch = runs(rng);
        let run_len = batch.first().map_or(0, Vec::len);
        for k in 0..run_len {
            if step >= steps {
                break;
            }
            let scenes: Vec<SceneRows> = batch.iter().map(|r| r[k].clone()).collect();
            let ctx = Ctx::train(rng.next_u64_raw());
            let (loss, nums) = step_loss(model, codec, &diffusion, &scenes, cfg, &ctx, rng);
            let mut grads = loss.backward();
            let mut g = take_grads(&params, &mut grads);
            clip_grad_norm_named(&mut g, 1.0);
            adamw_step(&mut opt, sched.lr(step), &params, &g);
            step += 1;
            on_step(step, &nums);
            out.push(nums);
            if k + 1 < run_len {
                let use_pred = schedule.draw(step, scenes.len(), rng);
                let mut next: Vec<SceneRows> = batch.iter().map(|r| r[k + 1].clone()).collect();
                predicted_histories(model, codec, &diffusion, &scenes, &mut next, &use_pred, rng);
                for (r, n) in batch.iter_mut().zip(next) {
                    r[k + 1] = n;
                }
            }
        }
    }
    out
}

/// Caption → condition map with one entry per distinct caption.
pub type TextTable = HashMap<String, Arc<TextCondition>>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::dataset::Clip;
    use crate::hint::generate::{rest_histories, rest_pose};
    use crate::hint::skeleton::{PersonMotion, Scene};
    use glam::Vec3;

    use crate::hint::generate::StatsOnlyCodec as Unit;

    #[test]
    fn interaction_pairs_stay_in_the_ground_truth_future_frames() {
        // Two persons facing each other 1.6 m apart, one walking forward.
        let start = rest_histories(2, 0.8);
        let frames = 40;
        let walk = |p: usize| -> Vec<_> {
            (0..frames)
                .map(|f| start[p][0].map(|v| v + Vec3::Z * (0.02 * f as f32 * p as f32)))
                .collect()
        };
        let clip = Clip::new(Scene {
            id: "pair".into(),
            persons: vec![
                PersonMotion::from_positions(walk(0)),
                PersonMotion::from_positions(walk(1)),
            ],
            fps: 30.0,
            captions: Vec::new(),
        });
        let codec = Unit(vec![0.0; D], vec![1.0; D]);
        let text = Arc::new(TextCondition::empty(1));
        let mut rows = SceneRows::from_window(&clip.window(K), &codec, text, frames);
        let want = rows.future_relative(0, 1);
        // The relative frame maps person 1's future root onto its world place seen
        // from person 0's frame.
        let w = clip.window(K);
        let root1 = Vec3::from_slice(&w.persons[1].future()[..3]);
        let world = w.persons[1].transform.inverse().apply(root1);
        let seen = w.persons[0].transform.apply(world);
        assert!((want.apply(root1) - seen).length() < 1e-4);
        // A predicted history moves the persons' current frames, not the targets'.
        rows.persons[1].transform =
            Rigid::canonical(&rest_pose()).compose(&rows.persons[1].transform);
        rows.persons[0].transform = rows.persons[1].transform;
        let after = rows.future_relative(0, 1);
        assert_eq!((after.r, after.t), (want.r, want.t));
    }
}
