//! Resuming from a training checkpoint continues bit for bit: 20 steps in one
//! go equal 10 steps, a save, a reload into a freshly built model and
//! optimiser, and 10 more steps. Every source of state takes part: AdamW
//! moments and per-parameter step counts, the learning-rate schedule, gradient
//! clipping, the EMA copy, and the trainer's random generator (which draws the
//! batches and the dropout seed of every step). The same run gives the same
//! bits on a rayon pool of one thread and of two.

use hint::autograd::Var;
use hint::nn::checkpoint::{self, ModelConfig, TrainingState};
use hint::nn::ema::Ema;
use hint::nn::linear::Linear;
use hint::nn::module::{self, Ctx, Module, ParamVisitor};
use hint::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use hint::nn::params::NamedTensors;
use hint::nn::schedule::LrSchedule;
use hint::nn::transformer::{Activation, EncoderLayerConfig, TransformerEncoderLayer};
use hint::tensor::{SeededRng, Tensor};
use std::collections::BTreeMap;
use std::path::PathBuf;

const TOTAL: u64 = 20;

/// `Linear → TransformerEncoderLayer (dropout 0.1) → Linear`, `[B, T, 4] → [B, T, 2]`.
struct Tiny {
    embed: Linear,
    layer: TransformerEncoderLayer,
    head: Linear,
}

impl Tiny {
    fn new(seed: u64) -> Tiny {
        let mut rng = SeededRng::new(seed);
        let cfg = EncoderLayerConfig {
            d_model: 8,
            heads: 2,
            ff: 16,
            dropout: 0.1,
            activation: Activation::Gelu,
            norm_first: false,
            eps: 1e-5,
        };
        Tiny {
            embed: Linear::new(4, 8, true, &mut rng),
            layer: TransformerEncoderLayer::new(cfg, &mut rng),
            head: Linear::new(8, 2, true, &mut rng),
        }
    }
    fn forward(&self, ctx: &Ctx, x: &Var) -> Var {
        let h = self.layer.forward(ctx, &self.embed.forward(x), None);
        self.head.forward(&h)
    }
}

impl Module for Tiny {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("embed", &self.embed);
        v.child("layer", &self.layer);
        v.child("head", &self.head);
    }
}

struct Run {
    model: Tiny,
    params: Vec<(String, Var)>,
    opt: AdamW,
    ema: Ema,
    rng: SeededRng,
    step: u64,
    losses: Vec<f32>,
}

fn schedule() -> LrSchedule {
    LrSchedule::WarmupCosine {
        lr: 3e-2,
        warmup_steps: 3,
        total_steps: TOTAL,
    }
}

fn fresh(seed: u64) -> Run {
    let model = Tiny::new(seed);
    let params = module::named_params(&model, "tiny");
    let ema = Ema::new(0.9, &module::snapshot(&params));
    Run {
        model,
        params,
        opt: AdamW::new(AdamWConfig {
            weight_decay: 0.02,
            ..AdamWConfig::default()
        }),
        ema,
        rng: SeededRng::new(1234),
        step: 0,
        losses: Vec::new(),
    }
}

/// One training step: a batch and a dropout seed drawn from the run's
/// generator, MSE against a fixed function of the inputs, clip to norm 0.5,
/// AdamW, EMA.
fn train_step(r: &mut Run) {
    let x = Tensor::from_vec(r.rng.normal_vec(3 * 5 * 4), &[3, 5, 4]);
    let target = Tensor::from_vec(
        x.data()
            .chunks(4)
            .flat_map(|c| [c[0] * c[1] - c[2], c[3] * c[3]])
            .collect(),
        &[3, 5, 2],
    );
    let ctx = Ctx::train(r.rng.next_u64_raw());
    let y = r.model.forward(&ctx, &Var::constant(x));
    let loss = y.sub(&Var::constant(target)).square().mean();
    r.losses.push(loss.value().item());
    let mut grads = loss.backward();
    let mut g = module::take_grads(&r.params, &mut grads);
    clip_grad_norm_named(&mut g, 0.5);
    module::adamw_step(&mut r.opt, schedule().lr(r.step), &r.params, &g);
    module::ema_update(&mut r.ema, &r.params);
    r.step += 1;
}

fn config() -> ModelConfig {
    ModelConfig {
        architecture: "tiny-mlp".to_string(),
        preset: "test".to_string(),
        hyperparameters: serde_json::json!({"hidden": 8}),
        normalisation: BTreeMap::new(),
    }
}

fn bits(t: &NamedTensors) -> Vec<(String, Vec<u32>)> {
    let mut v: Vec<_> = t
        .iter()
        .map(|(n, t)| {
            (
                n.to_string(),
                t.data().iter().map(|x| x.to_bits()).collect(),
            )
        })
        .collect();
    v.sort();
    v
}

/// Runs `f` on a fresh rayon pool of `threads` threads (the whole graph is
/// built and differentiated inside it, as the tape requires).
fn on_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("rayon pool")
        .install(f)
}

fn final_bits(threads: usize) -> (Vec<(String, Vec<u32>)>, Vec<u32>) {
    on_pool(threads, || {
        let mut r = fresh(7);
        for _ in 0..TOTAL {
            train_step(&mut r);
        }
        let losses = r.losses.iter().map(|x| x.to_bits()).collect();
        (bits(&module::snapshot(&r.params)), losses)
    })
}

#[test]
fn training_bits_do_not_depend_on_the_thread_count() {
    assert_eq!(final_bits(1), final_bits(2));
}

#[test]
fn twenty_steps_equal_ten_save_reload_ten() {
    let mut straight = fresh(7);
    for _ in 0..TOTAL {
        train_step(&mut straight);
    }

    let mut first = fresh(7);
    for _ in 0..TOTAL / 2 {
        train_step(&mut first);
    }
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("nn_resume");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let path = dir.join("half.safetensors");
    let state = TrainingState {
        step: first.step,
        rng_state: first.rng.state(),
        optimizer: first.opt.clone(),
        ema: Some(first.ema.clone()),
        extra: serde_json::json!({}),
    };
    checkpoint::save_training(&path, &module::snapshot(&first.params), &config(), &state)
        .expect("save");
    drop(first);

    // A fresh model with a different init, then everything from the file.
    let mut resumed = fresh(99);
    let ckpt = checkpoint::load_into(&path, &resumed.params).expect("load");
    let tr = ckpt.training.expect("training state");
    resumed.opt = tr.optimizer;
    resumed.ema = tr.ema.expect("ema");
    resumed.rng = SeededRng::from_state(tr.rng_state);
    resumed.step = tr.step;
    resumed.losses = straight.losses[..TOTAL as usize / 2].to_vec();
    for _ in 0..TOTAL / 2 {
        train_step(&mut resumed);
    }

    assert_eq!(
        bits(&module::snapshot(&straight.params)),
        bits(&module::snapshot(&resumed.params))
    );
    assert_eq!(bits(straight.ema.shadow()), bits(resumed.ema.shadow()));
    assert_eq!(straight.opt, resumed.opt);
    assert_eq!(straight.rng, resumed.rng);
    let lb: Vec<u32> = straight.losses.iter().map(|x| x.to_bits()).collect();
    assert_eq!(
        lb,
        resumed
            .losses
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    );
    // The run did train: the last losses are well below the first ones.
    let head: f32 = straight.losses[..3].iter().sum();
    let tail: f32 = straight.losses[TOTAL as usize - 3..].iter().sum();
    assert!(
        tail < 0.7 * head,
        "loss did not fall: {:?}",
        straight.losses
    );
}
