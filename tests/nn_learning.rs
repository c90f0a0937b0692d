//! The layers learn: a small skip transformer (DART's VAE stack) with learned
//! positional encodings is trained with AdamW, warm-up + cosine, clipping and
//! dropout to reverse a sequence, a task that needs both attention and
//! positions. The loss must fall by a factor of at least 10 and the EMA
//! weights, evaluated without dropout, must do at least as well as a factor 5.

use hint::autograd::{no_grad, Var};
use hint::nn::ema::Ema;
use hint::nn::embedding::LearnedPositionalEncoding;
use hint::nn::linear::Linear;
use hint::nn::module::{self, Ctx, Module, ParamVisitor};
use hint::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use hint::nn::schedule::LrSchedule;
use hint::nn::skip_transformer::SkipTransformer;
use hint::nn::transformer::{Activation, EncoderLayerConfig};
use hint::tensor::{SeededRng, Tensor};

const T: usize = 6;
const B: usize = 16;
const STEPS: u64 = 300;

struct Reverser {
    embed: Linear,
    pos: LearnedPositionalEncoding,
    stack: SkipTransformer,
    head: Linear,
}

impl Reverser {
    fn new(rng: &mut SeededRng) -> Reverser {
        let layer = EncoderLayerConfig {
            d_model: 16,
            heads: 2,
            ff: 32,
            dropout: 0.05,
            activation: Activation::Gelu,
            norm_first: false,
            eps: 1e-5,
        };
        Reverser {
            embed: Linear::new(1, 16, true, rng),
            pos: LearnedPositionalEncoding::new(T, 16, rng),
            stack: SkipTransformer::new(layer, 3, rng),
            head: Linear::new(16, 1, true, rng),
        }
    }

    /// `[B, T, 1] → [B, T, 1]`.
    fn forward(&self, ctx: &Ctx, x: &Var) -> Var {
        let h = self.pos.forward(&self.embed.forward(x));
        self.head.forward(&self.stack.forward(ctx, &h, None))
    }
}

impl Module for Reverser {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("embed", &self.embed);
        v.child("pos", &self.pos);
        v.child("stack", &self.stack);
        v.child("head", &self.head);
    }
}

fn batch(rng: &mut SeededRng) -> (Tensor, Tensor) {
    let x = rng.normal_vec(B * T);
    let mut y = vec![0.0; B * T];
    for b in 0..B {
        for t in 0..T {
            y[b * T + t] = x[b * T + T - 1 - t];
        }
    }
    (
        Tensor::from_vec(x, &[B, T, 1]),
        Tensor::from_vec(y, &[B, T, 1]),
    )
}

fn eval_loss(model: &Reverser, rng: &mut SeededRng) -> f32 {
    let (x, y) = batch(rng);
    no_grad(|| {
        model
            .forward(&Ctx::eval(), &Var::constant(x))
            .mse(&Var::constant(y))
            .value()
            .item()
    })
}

#[test]
fn a_skip_transformer_learns_to_reverse_sequences() {
    let mut rng = SeededRng::new(2024);
    let model = Reverser::new(&mut rng);
    let params = module::named_params(&model, "");
    let mut opt = AdamW::new(AdamWConfig::default());
    let mut ema = Ema::new(0.95, &module::snapshot(&params));
    let schedule = LrSchedule::WarmupCosine {
        lr: 5e-3,
        warmup_steps: 20,
        total_steps: STEPS,
    };
    let before = eval_loss(&model, &mut SeededRng::new(1));
    let mut losses = Vec::new();
    for step in 0..STEPS {
        let (x, y) = batch(&mut rng);
        let ctx = Ctx::train(rng.next_u64_raw());
        let loss = model
            .forward(&ctx, &Var::constant(x))
            .mse(&Var::constant(y));
        losses.push(loss.value().item());
        let mut grads = loss.backward();
        let mut g = module::take_grads(&params, &mut grads);
        assert_eq!(g.len(), params.len(), "every parameter gets a gradient");
        clip_grad_norm_named(&mut g, 1.0);
        module::adamw_step(&mut opt, schedule.lr(step), &params, &g);
        module::ema_update(&mut ema, &params);
    }
    let first: f32 = losses[..20].iter().sum::<f32>() / 20.0;
    let last: f32 = losses[losses.len() - 20..].iter().sum::<f32>() / 20.0;
    let after = eval_loss(&model, &mut SeededRng::new(1));
    module::assign(&params, ema.shadow());
    let after_ema = eval_loss(&model, &mut SeededRng::new(1));
    println!(
        "training loss {first:.4} -> {last:.4}; held-out {before:.4} -> {after:.4} (EMA {after_ema:.4})"
    );
    assert!(
        last < first / 10.0,
        "training loss fell only {first} -> {last}"
    );
    assert!(
        after < before / 10.0,
        "held-out loss fell only {before} -> {after}"
    );
    assert!(after_ema < before / 5.0, "EMA loss {after_ema} vs {before}");
}
