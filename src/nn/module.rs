//! The parameter registry: layers own their parameters as autograd
//! [`Var::param`] handles and report them, by name, through [`Module`].
//!
//! Names mirror PyTorch module paths. A layer reports its own parameters under
//! their last name (`weight`, `in_proj_weight`) and its sub-layers under the
//! attribute name PyTorch uses (`self_attn`, `linear1`, `layers.2`); the
//! visitor joins the segments, so a whole model lists
//! `vae.encoder.layers.2.self_attn.in_proj_weight` and so on, in the order
//! PyTorch's `named_parameters()` would.
//!
//! Train/eval mode lives in the [`Ctx`] handed to each forward pass rather than
//! in flags inside the layers: the same model can run a training step and an
//! evaluation pass without anyone having to remember to switch it back, and the
//! dropout masks of a training step are fixed by the context's seed, which the
//! trainer draws from its checkpointed generator (so a resumed run draws the
//! same masks).

use super::ema::Ema;
use super::optim::AdamW;
use super::params::{join_name, NamedTensors};
use crate::autograd::{Gradients, Var};
use crate::tensor::CounterRng;
use std::cell::Cell;

/// Collects `(name, parameter)` pairs while a [`Module`] tree is walked.
#[derive(Default)]
pub struct ParamVisitor {
    prefix: Vec<String>,
    found: Vec<(String, Var)>,
}

impl ParamVisitor {
    /// Records the parameter `var` of the current module under `name`.
    pub fn param(&mut self, name: &str, var: &Var) {
        let mut full = self.prefix.join(".");
        full = join_name(&full, name);
        self.found.push((full, var.clone()));
    }

    /// Walks the sub-module `module`, whose attribute name is `name`.
    pub fn child(&mut self, name: &str, module: &dyn Module) {
        self.prefix.push(name.to_string());
        module.visit_params(self);
        self.prefix.pop();
    }

    /// Walks the sub-modules of a PyTorch `ModuleList`/`Sequential` called
    /// `name`: element `i` is named `name.i`.
    pub fn list<M: Module>(&mut self, name: &str, modules: &[M]) {
        self.prefix.push(name.to_string());
        for (i, m) in modules.iter().enumerate() {
            self.child(&i.to_string(), m);
        }
        self.prefix.pop();
    }
}

/// A layer or model that owns parameters.
pub trait Module {
    /// Reports every parameter, own ones with [`ParamVisitor::param`] and those of
    /// sub-layers with [`ParamVisitor::child`] / [`ParamVisitor::list`], in the
    /// order PyTorch registers them.
    fn visit_params(&self, v: &mut ParamVisitor);
}

/// Every `(name, parameter)` of `module`, names starting with `prefix`
/// (empty for none). Panics on a duplicate name: two parameters reported under
/// one name is a bug in a `visit_params`.
pub fn named_params(module: &dyn Module, prefix: &str) -> Vec<(String, Var)> {
    let mut v = ParamVisitor::default();
    if !prefix.is_empty() {
        v.prefix.push(prefix.to_string());
    }
    module.visit_params(&mut v);
    let mut seen = std::collections::HashSet::new();
    for (n, _) in &v.found {
        if let Err(why) = super::params::validate_name(n) {
            panic!("named_params: bad parameter name: {why}");
        }
        assert!(seen.insert(n.clone()), "named_params: `{n}` reported twice");
    }
    v.found
}

/// Number of trainable scalars (PyTorch's `sum(p.numel() for p in m.parameters())`).
pub fn count_params(module: &dyn Module) -> usize {
    named_params(module, "")
        .iter()
        .map(|(_, p)| p.numel())
        .sum()
}

/// A copy of the current parameter values, by name (what a checkpoint saves).
pub fn snapshot(params: &[(String, Var)]) -> NamedTensors {
    params
        .iter()
        .map(|(n, p)| (n.clone(), p.value().as_ref().clone()))
        .collect()
}

/// Overwrites each parameter with the tensor of the same name in `values`.
/// Check names and shapes first ([`crate::nn::checkpoint::Checkpoint::expect_params`]):
/// here a missing name or a wrong shape is a programming error and panics.
pub fn assign(params: &[(String, Var)], values: &NamedTensors) {
    for (n, p) in params {
        let t = values
            .get(n)
            .unwrap_or_else(|| panic!("assign: no value for parameter `{n}`"));
        p.set_value(t.clone());
    }
}

/// `(name, shape)` of every parameter, for checking a checkpoint against a model.
pub fn shapes(params: &[(String, Var)]) -> Vec<(String, Vec<usize>)> {
    params
        .iter()
        .map(|(n, p)| (n.clone(), p.shape().to_vec()))
        .collect()
}

/// Freezes every parameter of `module` ([`Var::freeze`]): the weights keep their values
/// and ids, but ops no longer compute their gradients, while gradients still flow
/// *through* the model to whatever feeds it. Stage II uses it for the frozen VAE, whose
/// decoder sits in the loss (Eq. 10) but is never updated; without it every step would
/// spend time on VAE weight gradients that the optimiser throws away.
pub fn freeze(module: &dyn Module) {
    for (_, p) in named_params(module, "") {
        p.freeze();
    }
}

/// Moves the gradients of `params` out of `grads` into a map by parameter name;
/// parameters that did not influence the loss get no entry.
pub fn take_grads(params: &[(String, Var)], grads: &mut Gradients) -> NamedTensors {
    let mut out = NamedTensors::new();
    for (n, p) in params {
        if let Some(g) = grads.take(p) {
            out.insert(n.clone(), g);
        }
    }
    out
}

/// One AdamW step of every parameter that has a gradient in `grads`, updating
/// each `Var` in place (its id stays, so the next forward uses the new value).
pub fn adamw_step(opt: &mut AdamW, lr: f64, params: &[(String, Var)], grads: &NamedTensors) {
    for (n, p) in params {
        if let Some(g) = grads.get(n) {
            p.update(|t| opt.update(n, lr, t, g));
        }
    }
}

/// Moves the EMA shadow of every parameter towards its current value.
pub fn ema_update(ema: &mut Ema, params: &[(String, Var)]) {
    for (n, p) in params {
        ema.update_one(n, &p.value());
    }
}

/// The context of one forward pass: train or eval mode, and in train mode the
/// seed of the dropout masks.
///
/// Every dropout call draws a fresh seed from the context (a counter hashed
/// with the pass's seed), so the masks depend only on the pass's seed and the
/// order of the dropout calls, never on threads or timing.
pub struct Ctx {
    training: bool,
    stream: CounterRng,
    calls: Cell<u64>,
}

impl Ctx {
    /// Evaluation mode: dropout is the identity.
    pub fn eval() -> Ctx {
        Ctx {
            training: false,
            stream: CounterRng::new(0),
            calls: Cell::new(0),
        }
    }

    /// Training mode with dropout masks drawn from `seed` (draw it from the
    /// trainer's [`crate::tensor::SeededRng`] once per step).
    pub fn train(seed: u64) -> Ctx {
        Ctx {
            training: true,
            stream: CounterRng::new(seed),
            calls: Cell::new(0),
        }
    }

    /// Whether this pass trains (dropout active).
    pub fn is_training(&self) -> bool {
        self.training
    }

    /// A seed for the next dropout call of this pass.
    pub fn next_seed(&self) -> u64 {
        let i = self.calls.get();
        self.calls.set(i + 1);
        self.stream.bits(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::Tensor;

    struct Leaf {
        weight: Var,
        bias: Var,
    }
    impl Module for Leaf {
        fn visit_params(&self, v: &mut ParamVisitor) {
            v.param("weight", &self.weight);
            v.param("bias", &self.bias);
        }
    }
    struct Tree {
        proj: Leaf,
        layers: Vec<Leaf>,
        scale: Var,
    }
    impl Module for Tree {
        fn visit_params(&self, v: &mut ParamVisitor) {
            v.child("proj", &self.proj);
            v.list("layers", &self.layers);
            v.param("scale", &self.scale);
        }
    }
    fn leaf(n: usize) -> Leaf {
        Leaf {
            weight: Var::param(Tensor::zeros(&[n, 2])),
            bias: Var::param(Tensor::zeros(&[n])),
        }
    }

    #[test]
    fn names_follow_the_module_tree_in_registration_order() {
        let t = Tree {
            proj: leaf(1),
            layers: vec![leaf(2), leaf(3)],
            scale: Var::param(Tensor::scalar(1.0)),
        };
        let names: Vec<String> = named_params(&t, "vae").into_iter().map(|p| p.0).collect();
        assert_eq!(
            names,
            [
                "vae.proj.weight",
                "vae.proj.bias",
                "vae.layers.0.weight",
                "vae.layers.0.bias",
                "vae.layers.1.weight",
                "vae.layers.1.bias",
                "vae.scale"
            ]
        );
        assert_eq!(count_params(&t), (2 + 1) + (4 + 2) + (6 + 3) + 1);
    }

    #[test]
    fn snapshot_and_assign_round_trip_keeping_ids() {
        let t = Tree {
            proj: leaf(1),
            layers: vec![],
            scale: Var::param(Tensor::scalar(1.0)),
        };
        let params = named_params(&t, "");
        let ids: Vec<u64> = params.iter().map(|p| p.1.id()).collect();
        let mut values = snapshot(&params);
        *values.get_mut("scale").expect("scale") = Tensor::scalar(4.0);
        assign(&params, &values);
        assert_eq!(t.scale.value().item(), 4.0);
        assert_eq!(ids, params.iter().map(|p| p.1.id()).collect::<Vec<_>>());
    }

    #[test]
    fn train_contexts_hand_out_distinct_reproducible_seeds() {
        let a = Ctx::train(7);
        let b = Ctx::train(7);
        let s: Vec<u64> = (0..3).map(|_| a.next_seed()).collect();
        assert_eq!(s, (0..3).map(|_| b.next_seed()).collect::<Vec<_>>());
        assert!(s[0] != s[1] && s[1] != s[2]);
        assert_ne!(Ctx::train(8).next_seed(), s[0]);
        assert!(!Ctx::eval().is_training() && a.is_training());
    }
}
