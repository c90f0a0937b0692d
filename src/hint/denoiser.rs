//! The interaction-aware denoiser (paper §3.3, Fig. 3c, App. B.1): predicts the clean
//! future latent x̂₀ of target person A from its noisy latent x_t and the hierarchical
//! conditions of [`crate::hint::conditions`]. One set of weights serves every person.
//!
//! ```text
//! tokens  = [Linear(D→d)(h_A^{1:H}) ; Linear(d_z→d)(x_t)] + e_s          (H + 1 tokens)
//! cond    = TimestepEmb(t) + SeqEmb(seq index) + LenEmb(T_N)            (AdaLN input, [B, d])
//! memP    = Linear(D→d)(h_{B→A}) + Linear(9→d)(6D(R^{A←B}), T^{A←B}) + slot PE   (P·H tokens)
//! memT    = Linear(384→d)([E_word ; e])                                 (L + 1 tokens)
//! block × L_diff (pre-norm, DiT-style AdaLN with zero-initialised gates):
//!   x = x + g₁ · SelfAttn(AdaLN₁(x))                                    (Eq. 5)
//!   x = x + g₂ · CrossAttn(AdaLN₂(x), memP)   (key-padding mask)        (Eq. 6–7)
//!   x = x + g₃ · CrossAttn(AdaLN₃(x), memT)   (key-padding mask)        (Eq. 8)
//!   x = x + g₄ · FF(AdaLN₄(x))
//! x̂₀ = Linear(d→d_z)(LN(x[latent token]))
//! ```
//!
//! Switching a condition off ([`ConditionSwitches`]) removes its input entirely (the
//! history tokens, e_s, the partner cross-attention, the word tokens, the position
//! embeddings, the command token), so the output cannot depend on it.
//! Layouts: `x_t` `[B, d_z]`, `t` `[B]`, output `[B, d_z]`; conditions as in
//! [`WindowConditions`].

use crate::autograd::{concat, Var};
use crate::hint::canonical::H;
use crate::hint::conditions::{ConditionSwitches, WindowConditions, TEXT_DIM};
use crate::hint::features::D;
use crate::nn::attention::MultiheadAttention;
use crate::nn::dropout::Dropout;
use crate::nn::embedding::LearnedPositionalEncoding;
use crate::nn::linear::Linear;
use crate::nn::module::{Ctx, Module, ParamVisitor};
use crate::nn::norm::{AdaLayerNorm, LayerNorm};
use crate::nn::timestep::TimestepEmbedder;
use crate::tensor::{SeededRng, Tensor};
use serde::{Deserialize, Serialize};

pub(crate) mod cache;
mod memory;
pub use cache::WindowCache;
use memory::Memories;

/// Largest window index the sequence-index embedding covers (larger ones are clamped).
pub const MAX_SEQ_INDEX: usize = 1024;
/// Largest T_N the length embedding covers (larger ones are clamped).
pub const MAX_TOTAL_FRAMES: usize = 8192;

/// The denoiser's sizes and switches.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DenoiserConfig {
    /// VAE latent width d_z.
    pub latent_dim: usize,
    /// Model width d.
    pub hidden: usize,
    /// Transformer blocks L_diff.
    pub blocks: usize,
    /// Attention heads.
    pub heads: usize,
    /// Feed-forward width.
    pub ff: usize,
    /// Dropout probability.
    pub dropout: f32,
    /// Partner slots P (persons − 1 at most; 3 serves up to 4 persons).
    pub max_partners: usize,
    /// Diffusion steps the timestep embedder covers.
    pub diffusion_steps: usize,
    /// The six conditions.
    pub switches: ConditionSwitches,
}

impl DenoiserConfig {
    /// `paper` (B.1: 8 blocks, 4 heads, d 512, ff 1024, dropout 0.1), `small` (4 blocks,
    /// 4 heads, d 128, ff 256: trains on 2 CPU cores) or `tiny` (tests: 1 block, 2 heads,
    /// d 32, ff 64, no dropout).
    pub fn preset(name: &str, latent_dim: usize) -> Result<DenoiserConfig, String> {
        let (hidden, blocks, heads, ff, dropout) = match name {
            "paper" => (512, 8, 4, 1024, 0.1),
            "small" => (128, 4, 4, 256, 0.1),
            "tiny" => (32, 1, 2, 64, 0.0),
            _ => {
                return Err(format!(
                    "--preset {name:?}: expected `paper`, `small` or `tiny`"
                ))
            }
        };
        Ok(DenoiserConfig {
            latent_dim,
            hidden,
            blocks,
            heads,
            ff,
            dropout,
            max_partners: 3,
            diffusion_steps: 10,
            switches: ConditionSwitches::default(),
        })
    }
}

/// One AdaLN-modulated block (module docs).
struct Block {
    norm_self: AdaLayerNorm,
    self_attn: MultiheadAttention,
    norm_partner: AdaLayerNorm,
    partner_attn: MultiheadAttention,
    norm_text: AdaLayerNorm,
    text_attn: MultiheadAttention,
    norm_ff: AdaLayerNorm,
    linear1: Linear,
    linear2: Linear,
    dropout: Dropout,
}

impl Block {
    fn new(c: &DenoiserConfig, rng: &mut SeededRng) -> Block {
        let d = c.hidden;
        Block {
            norm_self: AdaLayerNorm::new(d, d, 1e-6),
            self_attn: MultiheadAttention::new(d, c.heads, c.dropout, rng),
            norm_partner: AdaLayerNorm::new(d, d, 1e-6),
            partner_attn: MultiheadAttention::new(d, c.heads, c.dropout, rng),
            norm_text: AdaLayerNorm::new(d, d, 1e-6),
            text_attn: MultiheadAttention::new(d, c.heads, c.dropout, rng),
            norm_ff: AdaLayerNorm::new(d, d, 1e-6),
            linear1: Linear::new(d, c.ff, true, rng),
            linear2: Linear::new(c.ff, d, true, rng),
            dropout: Dropout::new(c.dropout),
        }
    }

    /// The four AdaLN modulations `[B, 3d]` (self, partner, text, FF) of condition rows.
    fn modulations(&self, cond: &Var) -> [Var; 4] {
        [
            self.norm_self.modulate(cond),
            self.norm_partner.modulate(cond),
            self.norm_text.modulate(cond),
            self.norm_ff.modulate(cond),
        ]
    }

    /// The packed keys/values of the partner and text memories.
    fn memory_kv(&self, mem: &Memories) -> (Option<Var>, Var) {
        let p = mem
            .partners
            .as_ref()
            .map(|(p, _)| self.partner_attn.memory_kv(p));
        (p, mem.text_per_row(self.text_attn.memory_kv(&mem.text)))
    }

    /// The block on tokens `x` given its modulations and memory keys/values. Dropout
    /// seeds are drawn here only, in the same order as before the split.
    fn forward(&self, ctx: &Ctx, x: &Var, mods: &[Var; 4], kv: &BlockKv, mem: &Memories) -> Var {
        let (y, g) = self.norm_self.apply(x, &mods[0]);
        let mut x = x.add(&g.mul(&self.self_attn.forward_self(ctx, &y, None)));
        if let (Some((_, mask)), Some(p)) = (&mem.partners, &kv.0) {
            let (y, g) = self.norm_partner.apply(&x, &mods[1]);
            let a = self.partner_attn.forward_cross_kv(ctx, &y, p, Some(mask));
            x = x.add(&g.mul(&a));
        }
        let (y, g) = self.norm_text.apply(&x, &mods[2]);
        let a = self
            .text_attn
            .forward_cross_kv(ctx, &y, &kv.1, Some(&mem.text_mask));
        x = x.add(&g.mul(&a));
        let (y, g) = self.norm_ff.apply(&x, &mods[3]);
        let h = self.dropout.forward(ctx, &self.linear1.forward(&y).gelu());
        x.add(&g.mul(&self.dropout.forward(ctx, &self.linear2.forward(&h))))
    }
}

/// One block's packed keys/values of the partner memory (when on) and the text memory.
type BlockKv = (Option<Var>, Var);

impl Module for Block {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("norm_self", &self.norm_self);
        v.child("self_attn", &self.self_attn);
        v.child("norm_partner", &self.norm_partner);
        v.child("partner_attn", &self.partner_attn);
        v.child("norm_text", &self.norm_text);
        v.child("text_attn", &self.text_attn);
        v.child("norm_ff", &self.norm_ff);
        v.child("linear1", &self.linear1);
        v.child("linear2", &self.linear2);
    }
}

/// The interaction-aware denoiser (module docs).
pub struct Denoiser {
    /// Sizes and switches.
    pub config: DenoiserConfig,
    latent_in: Linear,
    history_in: Linear,
    step_index: LearnedPositionalEncoding,
    time_embed: TimestepEmbedder,
    seq_embed: TimestepEmbedder,
    length_embed: TimestepEmbedder,
    partner_in: Linear,
    relative_in: Linear,
    partner_slots: LearnedPositionalEncoding,
    text_in: Linear,
    blocks: Vec<Block>,
    final_norm: LayerNorm,
    out: Linear,
}

impl Module for Denoiser {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("latent_in", &self.latent_in);
        v.child("history_in", &self.history_in);
        v.child("step_index", &self.step_index);
        v.child("time", &self.time_embed);
        v.child("seq_index", &self.seq_embed);
        v.child("total_frames", &self.length_embed);
        v.child("partner_in", &self.partner_in);
        v.child("relative_in", &self.relative_in);
        v.child("partner_slots", &self.partner_slots);
        v.child("text_in", &self.text_in);
        v.list("blocks", &self.blocks);
        v.child("final_norm", &self.final_norm);
        v.child("out", &self.out);
    }
}

impl Denoiser {
    /// A freshly initialised denoiser.
    pub fn new(config: DenoiserConfig, seed: u64) -> Denoiser {
        let mut rng = SeededRng::new(seed);
        let d = config.hidden;
        let small = |pe: LearnedPositionalEncoding| {
            // DART's U(0, 1) table would swamp the 1/√d-scaled token projections; a
            // small table lets e_s and the slot embedding start as gentle offsets.
            pe.pe
                .update(|t| t.data_mut().iter_mut().for_each(|x| *x = (*x - 0.5) * 0.2));
            pe
        };
        Denoiser {
            latent_in: Linear::new(config.latent_dim, d, true, &mut rng),
            history_in: Linear::new(D, d, true, &mut rng),
            step_index: small(LearnedPositionalEncoding::new(H + 1, d, &mut rng)),
            time_embed: TimestepEmbedder::new(d, config.diffusion_steps, &mut rng),
            seq_embed: TimestepEmbedder::new(d, MAX_SEQ_INDEX, &mut rng),
            length_embed: TimestepEmbedder::new(d, MAX_TOTAL_FRAMES, &mut rng),
            partner_in: Linear::new(D, d, true, &mut rng),
            relative_in: Linear::new(9, d, true, &mut rng),
            partner_slots: small(LearnedPositionalEncoding::new(
                config.max_partners * H,
                d,
                &mut rng,
            )),
            text_in: Linear::new(TEXT_DIM, d, true, &mut rng),
            blocks: (0..config.blocks)
                .map(|_| Block::new(&config, &mut rng))
                .collect(),
            final_norm: LayerNorm::new(d, 1e-6, true),
            out: Linear::new(d, config.latent_dim, true, &mut rng),
            config,
        }
    }

    /// Number of trainable scalars.
    pub fn num_params(&self) -> usize {
        crate::nn::module::count_params(self)
    }

    /// x̂₀ `[B, d_z]` from `x_t` `[B, d_z]`, diffusion steps `t` `[B]` and the batch's
    /// conditions (B rows).
    pub fn forward(&self, ctx: &Ctx, x_t: &Var, t: &[usize], c: &WindowConditions) -> Var {
        let cfg = &self.config;
        let b = c.rows();
        assert!(
            x_t.shape() == [b, cfg.latent_dim] && t.len() == b,
            "Denoiser::forward: x_t {:?} and {} timesteps for {b} condition rows (d_z {})",
            x_t.shape(),
            t.len(),
            cfg.latent_dim
        );
        let cond = self.condition(t, c);
        let mem = self.memories(c);
        let inputs: Vec<([Var; 4], BlockKv)> = self
            .blocks
            .iter()
            .map(|blk| (blk.modulations(&cond), blk.memory_kv(&mem)))
            .collect();
        let x = self.tokens(x_t, c);
        let blocks = inputs.iter().map(|(m, kv)| (m.clone(), kv));
        self.run(ctx, x, blocks, &mem)
    }

    /// The H history tokens and the latent token `[B, H+1, d]` (module docs).
    fn tokens(&self, x_t: &Var, c: &WindowConditions) -> Var {
        self.tokens_with(x_t, self.history_tokens(c).as_ref())
    }

    /// The projected history `[B, H, d]` (before e_s), when the history is on.
    fn history_tokens(&self, c: &WindowConditions) -> Option<Var> {
        let on = self.config.switches.history;
        on.then(|| self.history_in.forward(&Var::constant(c.history.clone())))
    }

    /// [`Denoiser::tokens`] from the [`Denoiser::history_tokens`] `h`.
    fn tokens_with(&self, x_t: &Var, h: Option<&Var>) -> Var {
        let cfg = &self.config;
        let s = cfg.switches;
        let b = x_t.shape()[0];
        assert!(
            x_t.shape() == [b, cfg.latent_dim] && h.is_none_or(|h| h.shape()[0] == b),
            "Denoiser::forward: x_t {:?} for history tokens {:?} (d_z {})",
            x_t.shape(),
            h.map(|h| h.shape()),
            cfg.latent_dim
        );
        let d = cfg.hidden;
        let latent = self.latent_in.forward(x_t).reshape(&[b, 1, d]);
        let mut x = match h {
            Some(h) => concat(&[h, &latent], 1),
            None => latent,
        };
        if s.step_index {
            // e_s: the step index of each token inside the window (history frames
            // 0..H, then the future latent); without history only the latent's row.
            x = if s.history {
                self.step_index.forward(&x)
            } else {
                let row = self.step_index.pe.narrow(0, H, 1).reshape(&[1, 1, d]);
                x.add(&row)
            };
        }
        x
    }

    /// The AdaLN condition `[B, d]`: timestep embedding (+ position embeddings).
    fn condition(&self, t: &[usize], c: &WindowConditions) -> Var {
        self.condition_rows(t, &c.seq_index, &c.total_frames)
    }

    /// [`Denoiser::condition`] of rows given by their step, window index and T_N.
    fn condition_rows(&self, t: &[usize], seq_index: &[usize], total_frames: &[usize]) -> Var {
        let mut cond = self.time_embed.forward(t);
        if self.config.switches.position {
            let seq: Vec<usize> = seq_index
                .iter()
                .map(|&i| i.min(MAX_SEQ_INDEX - 1))
                .collect();
            let len: Vec<usize> = total_frames
                .iter()
                .map(|&n| n.min(MAX_TOTAL_FRAMES - 1))
                .collect();
            cond = cond
                .add(&self.seq_embed.forward(&seq))
                .add(&self.length_embed.forward(&len));
        }
        cond
    }

    /// The blocks and the output head on tokens `x`.
    fn run<'k>(
        &self,
        ctx: &Ctx,
        mut x: Var,
        inputs: impl Iterator<Item = ([Var; 4], &'k BlockKv)>,
        mem: &Memories,
    ) -> Var {
        let (b, d) = (x.shape()[0], self.config.hidden);
        for (block, (mods, kv)) in self.blocks.iter().zip(inputs) {
            x = block.forward(ctx, &x, &mods, kv, mem);
        }
        let tokens = x.shape()[1];
        let last = x.narrow(1, tokens - 1, 1).reshape(&[b, d]);
        self.out.forward(&self.final_norm.forward(&last))
    }
}

/// Architecture name in denoiser checkpoints.
pub const ARCHITECTURE: &str = "hint-interaction-denoiser";
/// Weights file inside a denoiser model folder.
pub const MODEL_FILE: &str = "denoiser.safetensors";

/// What a denoiser folder records besides the weights: the sizes and the VAE it was
/// trained with (its folder, so generation finds the decoder).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DenoiserMeta {
    /// Sizes and switches.
    pub config: DenoiserConfig,
    /// The Stage I model folder.
    pub vae: String,
}

impl Denoiser {
    /// Saves weights and [`DenoiserMeta`] into `dir` (`denoiser.safetensors`, atomically,
    /// plus a readable `config.json`).
    pub fn save(&self, dir: &std::path::Path, preset: &str, vae: &str) -> Result<(), String> {
        use crate::nn::checkpoint::{save_model, ModelConfig};
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("{}: cannot create: {e}", dir.display()))?;
        let meta = DenoiserMeta {
            config: self.config,
            vae: vae.to_string(),
        };
        let config = ModelConfig {
            architecture: ARCHITECTURE.into(),
            preset: preset.into(),
            hyperparameters: serde_json::to_value(&meta).map_err(|e| e.to_string())?,
            normalisation: Default::default(),
        };
        let params = crate::nn::module::named_params(self, "");
        save_model(
            &dir.join(MODEL_FILE),
            &crate::nn::module::snapshot(&params),
            &config,
        )
        .map_err(|e| e.to_string())?;
        let json = serde_json::to_string_pretty(&config).map_err(|e| e.to_string())?;
        crate::hint::io::write_atomic(&dir.join("config.json"), json.as_bytes())
    }

    /// Loads a folder written by [`Denoiser::save`]; returns the model and its metadata.
    pub fn load(dir: &std::path::Path) -> Result<(Denoiser, DenoiserMeta), String> {
        let path = dir.join(MODEL_FILE);
        if !path.is_file() {
            return Err(format!(
                "{}: no denoiser here (train one with `hint train diffusion`)",
                path.display()
            ));
        }
        let ck = crate::nn::checkpoint::load(&path).map_err(|e| e.to_string())?;
        if ck.config.architecture != ARCHITECTURE {
            return Err(format!(
                "{}: architecture {:?} is not {ARCHITECTURE:?}",
                path.display(),
                ck.config.architecture
            ));
        }
        let meta: DenoiserMeta = serde_json::from_value(ck.config.hyperparameters.clone())
            .map_err(|e| format!("{}: bad denoiser config: {e}", path.display()))?;
        let m = Denoiser::new(meta.config, 0);
        let params = crate::nn::module::named_params(&m, "");
        ck.expect_params(&crate::nn::module::shapes(&params))
            .map_err(|e| e.to_string())?;
        crate::nn::module::assign(&params, &ck.params);
        Ok((m, meta))
    }
}

/// Builds a plain tensor `x_t` batch helper: the rows of `v` stacked `[B, d_z]`.
pub fn latent_batch(rows: &[Vec<f32>], latent_dim: usize) -> Tensor {
    let mut v = Vec::with_capacity(rows.len() * latent_dim);
    for r in rows {
        assert_eq!(r.len(), latent_dim, "latent_batch: row width");
        v.extend_from_slice(r);
    }
    Tensor::from_vec(v, &[rows.len(), latent_dim])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::no_grad;
    use crate::hint::conditions::{PersonConditions, TextCondition};
    use std::sync::Arc;

    fn rows(seed: u64) -> Vec<PersonConditions> {
        let mut rng = SeededRng::new(seed);
        (0..3)
            .map(|i| PersonConditions {
                history: rng.normal_vec(H * D),
                partners: (0..(i % 2 + 1))
                    .map(|_| {
                        let mut r = [0.0; 9];
                        r.iter_mut().for_each(|x| *x = rng.normal());
                        (rng.normal_vec(H * D), r)
                    })
                    .collect(),
                text: Arc::new(TextCondition {
                    words: Tensor::from_vec(rng.normal_vec(4 * TEXT_DIM), &[4, TEXT_DIM]),
                    sentence: rng.normal_vec(TEXT_DIM),
                }),
                text_dropped: false,
                seq_index: i * 2,
                total_frames: 90 + i,
            })
            .collect()
    }

    /// Gates are zero-initialised, so untrained outputs ignore every condition; give
    /// the modulation layers random weights to make the dependence visible.
    fn randomised(cfg: DenoiserConfig) -> Denoiser {
        let m = Denoiser::new(cfg, 5);
        let mut rng = SeededRng::new(77);
        for (_, p) in crate::nn::module::named_params(&m, "") {
            p.update(|t| {
                let n = t.numel();
                let noise = rng.normal_vec(n);
                t.data_mut()
                    .iter_mut()
                    .zip(noise)
                    .for_each(|(x, e)| *x += 0.05 * e);
            });
        }
        m
    }

    fn run(m: &Denoiser, rows: &[PersonConditions]) -> Vec<f32> {
        let c = WindowConditions::build(rows, m.config.max_partners, None);
        let x = Tensor::randn(&[rows.len(), m.config.latent_dim], 3);
        no_grad(|| {
            m.forward(&Ctx::eval(), &Var::constant(x), &[1, 5, 9], &c)
                .value()
                .data()
                .to_vec()
        })
    }

    fn differs(a: &[f32], b: &[f32]) -> bool {
        a.iter().zip(b).any(|(x, y)| (x - y).abs() > 1e-5)
    }

    #[test]
    fn each_condition_matters_when_on_and_not_when_off() {
        let base = rows(1);
        // One perturbation per condition.
        type Edit = fn(&mut PersonConditions);
        let edits: [(&str, Edit); 5] = [
            ("history", |r| r.history.iter_mut().for_each(|x| *x += 1.0)),
            ("partners", |r| r.partners[0].1[6] += 2.0),
            ("words", |r| {
                let mut w = r.text.words.clone();
                w.data_mut()[0] += 3.0;
                r.text = Arc::new(TextCondition {
                    words: w,
                    sentence: r.text.sentence.clone(),
                })
            }),
            ("position", |r| r.total_frames += 300),
            ("command", |r| {
                let mut s = r.text.sentence.clone();
                s[0] += 3.0;
                r.text = Arc::new(TextCondition {
                    words: r.text.words.clone(),
                    sentence: s,
                })
            }),
        ];
        for (name, edit) in edits {
            let mut cfg = DenoiserConfig::preset("tiny", 8).unwrap();
            let on = randomised(cfg);
            let mut changed = base.clone();
            changed.iter_mut().for_each(edit);
            assert!(differs(&run(&on, &base), &run(&on, &changed)), "{name} on");
            cfg.switches = ConditionSwitches::without(name).unwrap();
            let off = randomised(cfg);
            assert_eq!(run(&off, &base), run(&off, &changed), "{name} off");
        }
        // The step index changes the output when switched off (it is an input of its own).
        let mut cfg = DenoiserConfig::preset("tiny", 8).unwrap();
        let a = run(&randomised(cfg), &base);
        cfg.switches.step_index = false;
        assert!(differs(&a, &run(&randomised(cfg), &base)));
    }

    #[test]
    fn paper_preset_size() {
        let cfg = DenoiserConfig::preset("paper", 256).unwrap();
        let m = Denoiser::new(cfg, 0);
        // 8 blocks × (3 attentions 4·d² + 4 modulations 3·d² + ff 2·d·ff) dominate.
        let n = m.num_params();
        assert!(n > 40_000_000 && n < 70_000_000, "{n}");
    }
}
