//! One function per kind of fixture case: read the inputs, run hint's code,
//! compare every output the fixture holds.

use super::harness::Case;
use hint::autograd::{Gradients, Var};
use hint::nn::attention::MultiheadAttention;
use hint::nn::dropout::Dropout;
use hint::nn::linear::Linear;
use hint::nn::module::{self, Ctx};
use hint::nn::norm::LayerNorm;
use hint::nn::optim::{clip_grad_norm, AdamW, AdamWConfig};
use hint::nn::params::NamedTensors;
use hint::nn::transformer::{Activation, EncoderLayerConfig, TransformerEncoderLayer};
use hint::tensor::{SeededRng, Tensor};

/// Backward from `y` seeded with the fixture's `upstream` gradient (PyTorch's
/// `y.backward(upstream)`), after comparing `y` itself with the key `y`.
fn forward_and_backward(c: &Case, y: &Var) -> Gradients {
    c.compare("y", y.value().data());
    let upstream = c.tensor("upstream", y.shape());
    y.backward_with(upstream)
}

/// The gradient of `v`, which must exist.
fn grad<'g>(c: &Case, g: &'g Gradients, v: &Var) -> &'g [f32] {
    g.get(v)
        .unwrap_or_else(|| panic!("case {}: no gradient reached an input", c.name))
        .data()
}

/// An elementwise op `f` on `x` of shape `shape`: forward `y`, gradient `dx`.
fn unary(c: &Case, f: fn(&Var) -> Var) {
    let shape = c.shape("shape");
    let x = Var::param(c.tensor("x", &shape));
    let g = forward_and_backward(c, &f(&x));
    c.compare("dx", grad(c, &g, &x));
}

/// Softmax over the last axis with positions hidden where `mask` is 1
/// (PyTorch: `masked_fill(mask, -inf).softmax(-1)`).
fn masked_softmax(c: &Case) {
    let shape = c.shape("shape");
    let x = Var::param(c.tensor("x", &shape));
    let additive = Tensor::from_vec(
        c.usizes("mask")
            .iter()
            .map(|&m| if m == 1 { f32::NEG_INFINITY } else { 0.0 })
            .collect(),
        &shape,
    );
    let g = forward_and_backward(c, &x.softmax_masked(&additive));
    c.compare("dx", grad(c, &g, &x));
}

/// `nn.LayerNorm(dim, eps)` with affine weight and bias.
fn layernorm(c: &Case) {
    let dim = c.usize("dim");
    let eps = c.f64("eps") as f32;
    let layer = LayerNorm::from_tensors(
        Some(c.tensor("weight", &[dim])),
        Some(c.tensor("bias", &[dim])),
        eps,
    );
    let x = Var::param(c.tensor("x", &c.shape("x_shape")));
    let g = forward_and_backward(c, &layer.forward(&x));
    c.compare("dx", grad(c, &g, &x));
    c.compare(
        "dweight",
        grad(c, &g, layer.weight.as_ref().expect("weight")),
    );
    c.compare("dbias", grad(c, &g, layer.bias.as_ref().expect("bias")));
}

/// A scalar loss of `pred` against `target`: the loss and its gradient in `pred`.
fn pred_target_loss(c: &Case, f: impl Fn(&Var, &Var) -> Var) {
    let shape = c.shape("shape");
    let pred = Var::param(c.tensor("pred", &shape));
    let target = Var::constant(c.tensor("target", &shape));
    let loss = f(&pred, &target);
    c.compare("loss", loss.value().data());
    let g = loss.backward();
    c.compare("dpred", grad(c, &g, &pred));
}

/// `nn.HuberLoss(delta)` (mean), `delta` from the case name (`..._delta1`).
fn huber(c: &Case) {
    let delta: f32 = c
        .name
        .rsplit("delta")
        .next()
        .and_then(|d| d.parse().ok())
        .unwrap_or_else(|| panic!("case {}: no delta in the name", c.name));
    pred_target_loss(c, |p, t| p.huber(t, delta));
}

/// `nn.MSELoss()` (mean).
fn mse(c: &Case) {
    pred_target_loss(c, |p, t| p.mse(t));
}

/// The KL divergence of `N(mu, exp(logvar))` from `N(0, 1)`, mean over elements.
fn kl(c: &Case) {
    c.convention(
        "definition",
        "mean over all elements of -0.5*(1+logvar-mu^2-exp(logvar))",
    );
    let shape = c.shape("shape");
    let mu = Var::param(c.tensor("mu", &shape));
    let logvar = Var::param(c.tensor("logvar", &shape));
    let loss = mu.kl_standard_normal(&logvar);
    c.compare("loss", loss.value().data());
    let g = loss.backward();
    c.compare("dmu", grad(c, &g, &mu));
    c.compare("dlogvar", grad(c, &g, &logvar));
}

/// `nn.Linear(in, out)` on `x`: output and the gradients of input, weight, bias.
fn linear(c: &Case) {
    c.convention("weight_layout", "[out, in] (PyTorch)");
    let (inp, out) = (c.usize("in"), c.usize("out"));
    let layer = Linear::from_tensors(
        c.tensor("weight", &[out, inp]),
        Some(c.tensor("bias", &[out])),
    );
    let x = Var::param(c.tensor("x", &c.shape("x_shape")));
    let g = forward_and_backward(c, &layer.forward(&x));
    c.compare("dx", grad(c, &g, &x));
    c.compare("dweight", grad(c, &g, &layer.weight));
    c.compare("dbias", grad(c, &g, layer.bias.as_ref().expect("bias")));
}

/// `torch.bmm(a, b)`: `[B, M, K] · [B, K, N]`.
fn bmm(c: &Case) {
    let a = Var::param(c.tensor("a", &c.shape("a_shape")));
    let b = Var::param(c.tensor("b", &c.shape("b_shape")));
    let g = forward_and_backward(c, &a.matmul(&b));
    c.compare("da", grad(c, &g, &a));
    c.compare("db", grad(c, &g, &b));
}

/// The function that runs the case called `name`, if this test knows it.
pub fn case_fn(name: &str) -> Option<fn(&Case)> {
    let f: fn(&Case) = match name {
        "gelu_erf" => |c| unary(c, Var::gelu),
        "gelu_tanh" => |c| unary(c, Var::gelu_tanh),
        "silu" => |c| unary(c, Var::silu),
        "relu" => |c| unary(c, Var::relu),
        "exp" => |c| unary(c, Var::exp),
        "tanh" => |c| unary(c, Var::tanh),
        "sigmoid" => |c| unary(c, Var::sigmoid),
        "masked_softmax_lastdim" => masked_softmax,
        "log_softmax_lastdim" => |c| unary(c, Var::log_softmax),
        n if n.starts_with("layernorm_eps") => layernorm,
        n if n.starts_with("huber_mean_delta") => huber,
        "mse_mean" => mse,
        "kl_std_normal_mean" => kl,
        "linear" => linear,
        "bmm" => bmm,
        "mha_cross_keypad" => mha_cross,
        n if n.starts_with("transformer_encoder_layer_") => encoder_layer,
        "adamw_3_steps" => adamw_steps,
        n if n.starts_with("clip_grad_norm_") => clip,
        _ => return None,
    };
    Some(f)
}

/// `nn.MultiheadAttention(E, H, batch_first=True)` as cross-attention: the
/// query attends over `kv` (key = value = `kv`) with padded keys ignored.
fn mha_cross(c: &Case) {
    c.convention("mask_meaning", "1 = key ignored");
    c.convention(
        "in_proj_layout",
        "rows 0..E = Wq, E..2E = Wk, 2E..3E = Wv; each [out, in]",
    );
    let (e, heads) = (c.usize("embed"), c.usize("heads"));
    let m = MultiheadAttention {
        in_proj_weight: Var::param(c.tensor("in_proj_weight", &[3 * e, e])),
        in_proj_bias: Var::param(c.tensor("in_proj_bias", &[3 * e])),
        out_proj: Linear::from_tensors(
            c.tensor("out_proj_weight", &[e, e]),
            Some(c.tensor("out_proj_bias", &[e])),
        ),
        heads,
        dropout: Dropout::new(0.0),
    };
    let q = Var::param(c.tensor("q", &c.shape("q_shape")));
    let kv = Var::param(c.tensor("kv", &c.shape("kv_shape")));
    let mask: Vec<bool> = c
        .usizes("key_padding_mask")
        .iter()
        .map(|&m| m == 1)
        .collect();
    let y = m.forward_cross(&Ctx::eval(), &q, &kv, Some(&mask));
    let g = forward_and_backward(c, &y);
    c.compare("dq", grad(c, &g, &q));
    c.compare("dkv", grad(c, &g, &kv));
    c.compare("din_proj_weight", grad(c, &g, &m.in_proj_weight));
    c.compare("dout_proj_weight", grad(c, &g, &m.out_proj.weight));
}

/// `nn.TransformerEncoderLayer(d, H, ff, dropout=0, batch_first=True)` in eval
/// mode, post-norm or pre-norm and GELU or ReLU as the case name says. The
/// weights are loaded by their PyTorch names, so the names are checked too.
fn encoder_layer(c: &Case) {
    let rest = c.name.trim_start_matches("transformer_encoder_layer_");
    let norm_first = match rest.split('_').next() {
        Some("postnorm") => false,
        Some("prenorm") => true,
        _ => panic!("case {}: neither postnorm nor prenorm", c.name),
    };
    let activation = match rest.rsplit('_').next() {
        Some("gelu") => Activation::Gelu,
        Some("relu") => Activation::Relu,
        _ => panic!("case {}: neither gelu nor relu", c.name),
    };
    let cfg = EncoderLayerConfig {
        d_model: c.usize("embed"),
        heads: c.usize("heads"),
        ff: c.usize("ff"),
        dropout: 0.0,
        activation,
        norm_first,
        eps: c.f64("layer_norm_eps") as f32,
    };
    let layer = TransformerEncoderLayer::new(cfg, &mut SeededRng::new(0));
    let params = module::named_params(&layer, "");
    let mut ours: Vec<String> = params.iter().map(|p| p.0.clone()).collect();
    let mut theirs = c.entries("params");
    ours.sort();
    theirs.sort();
    assert_eq!(
        ours, theirs,
        "case {}: parameter names differ from PyTorch's",
        c.name
    );
    let mut values = NamedTensors::new();
    for name in &theirs {
        let shape = c.shape_in("param_shapes", name);
        values.insert(
            name.clone(),
            Tensor::from_vec(c.f32s_in("params", name), &shape),
        );
    }
    module::assign(&params, &values);
    let x = Var::param(c.tensor("x", &c.shape("x_shape")));
    let g = forward_and_backward(c, &layer.forward(&Ctx::eval(), &x, None));
    c.compare("dx", grad(c, &g, &x));
    for (name, p) in &params {
        c.compare_in("dparams", name, grad(c, &g, p));
    }
}

/// `torch.optim.AdamW` on one parameter for as many steps as the fixture has
/// gradients, comparing the weights after every step.
fn adamw_steps(c: &Case) {
    let betas = c.f32s("betas");
    let config = AdamWConfig {
        beta1: c.value("betas")[0].as_f64().expect("beta1"),
        beta2: c.value("betas")[1].as_f64().expect("beta2"),
        eps: c.f64("eps"),
        weight_decay: c.f64("weight_decay"),
    };
    assert_eq!(betas.len(), 2, "case {}: two betas", c.name);
    let lr = c.f64("lr");
    let w0 = c.f32s("w0");
    let n = w0.len();
    let mut w = Tensor::from_vec(w0, &[n]);
    let mut opt = AdamW::new(config);
    c.note("note");
    let steps = c.rows("grads");
    assert_eq!(steps, c.rows("w_after_each_step"), "case {}", c.name);
    for s in 0..steps {
        let g = Tensor::from_vec(c.f32s_row("grads", s), &[n]);
        opt.update("w", lr, &mut w, &g);
        c.compare_row("w_after_each_step", s, w.data());
    }
}

/// `torch.nn.utils.clip_grad_norm_(grads, max_norm)` with `max_norm` taken
/// from the case name (`clip_grad_norm_1` clips to 1).
fn clip(c: &Case) {
    let max_norm: f32 = c
        .name
        .trim_start_matches("clip_grad_norm_")
        .parse()
        .unwrap_or_else(|_| panic!("case {}: no max_norm in the name", c.name));
    let mut g1 = c.f32s("g1");
    let g2_shape = c.shape("g2_shape");
    let mut g2 = c.tensor("g2", &g2_shape).into_vec();
    let total = clip_grad_norm(&mut [&mut g1, &mut g2], max_norm);
    c.compare("total_norm_before", &[total]);
    c.compare("g1_after", &g1);
    c.compare("g2_after", &g2);
}
