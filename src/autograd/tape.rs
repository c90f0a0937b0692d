//! The tape: [`Var`] handles, the recording of operations, `backward`, and no-grad mode.
//!
//! Every op that runs while gradients are wanted appends one node to the tape of the
//! current thread: the id of its output, the ids and shapes of its inputs, and a closure
//! that maps the output's gradient to its inputs' gradients. [`Var::backward`] takes the
//! whole tape, walks it from the last node to the first and adds each input gradient into
//! a table keyed by tensor id, so a value used twice (fan-out) gets the sum of both uses.
//! Each node, with the intermediate values its closure saved, is dropped as soon as it has
//! run, and gradients of intermediate results are dropped once consumed; what remains at
//! the end are the gradients of the leaves ([`Var::param`]).
//!
//! # Why the tape is thread-local
//! The graph is built by one thread, in program order; only the numeric work inside each
//! op (GEMM, row kernels) fans out over the rayon pool, and those kernels never touch the
//! tape. A thread-local tape lets every op be a plain method on [`Var`] without threading a
//! `&mut Tape` through every layer, and it keeps two graphs built on two threads (e.g. two
//! tests running at once) from ever mixing. The price is that a graph must be built and
//! differentiated on the same thread: build it inside the closure given to
//! `ThreadPool::install`, not half outside it. [`Var::backward`] checks this and panics with
//! a clear message otherwise. [`Var`] itself is `Send + Sync` (an `Arc` around a lock), so a
//! model holding its parameters can be moved into a pool.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

use crate::tensor::Tensor;

/// The backward closure of one node: output gradient in, one optional gradient per input
/// out (`None` where that input does not require a gradient).
pub type BackwardFn = Box<dyn FnOnce(Tensor) -> Vec<Option<Tensor>>>;

struct Node {
    out: u64,
    inputs: Vec<(u64, Vec<usize>)>,
    backward: BackwardFn,
}

struct Tape {
    /// Names this tape's current recording; a fresh epoch starts after each backward.
    epoch: u64,
    nodes: Vec<Node>,
}

/// Source of tensor ids and tape epochs, unique across threads.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn fresh_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

thread_local! {
    static TAPE: RefCell<Tape> = RefCell::new(Tape { epoch: fresh_id(), nodes: Vec::new() });
    static NO_GRAD_DEPTH: Cell<usize> = const { Cell::new(0) };
}

struct Inner {
    id: u64,
    shape: Vec<usize>,
    /// Whether gradients flow to this value. Atomic only so that [`Var::freeze`] can
    /// switch a shared leaf off through any of its handles; nothing else changes it.
    requires_grad: AtomicBool,
    /// The tape epoch that recorded this value's node, or 0 for a leaf.
    epoch: u64,
    value: RwLock<Arc<Tensor>>,
}

/// A value in the computation graph: a cheap-to-clone handle (an `Arc`) to a tensor, its
/// stable id, and whether gradients flow to it.
///
/// Leaves are made by [`Var::param`] (wants a gradient) and [`Var::constant`] (does not);
/// every op on `Var`s returns a new `Var` and, when any input wants a gradient and
/// [`no_grad`] is not active, records a node on the tape.
#[derive(Clone)]
pub struct Var(Arc<Inner>);

impl std::fmt::Debug for Var {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Var#{}{} {:?}",
            self.0.id,
            if self.requires_grad() { "(grad)" } else { "" },
            self.value()
        )
    }
}

/// Whether ops record nodes right now (false inside [`no_grad`]).
pub fn is_recording() -> bool {
    NO_GRAD_DEPTH.with(|d| d.get() == 0)
}

/// Runs `f` with recording switched off: ops compute values only, and every result is a
/// constant. Use it for inference and for the optimiser's updates. Nests, and restores
/// recording even if `f` panics.
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    struct Guard;
    impl Drop for Guard {
        fn drop(&mut self) {
            NO_GRAD_DEPTH.with(|d| d.set(d.get() - 1));
        }
    }
    NO_GRAD_DEPTH.with(|d| d.set(d.get() + 1));
    let _guard = Guard;
    f()
}

/// Number of nodes on this thread's tape (for tests and memory checks).
pub fn tape_len() -> usize {
    TAPE.with(|t| t.borrow().nodes.len())
}

/// Drops every recorded node (and the values they saved) without running backward, e.g.
/// after an evaluation pass that forgot [`no_grad`]. Results recorded so far can no longer
/// be differentiated.
pub fn clear_tape() {
    TAPE.with(|t| {
        let mut t = t.borrow_mut();
        t.nodes.clear();
        t.epoch = fresh_id();
    });
}

/// True when an op with these inputs must record a node: recording is on and at least one
/// input wants a gradient. Ops test this before saving anything for their backward.
pub fn needs_grad(inputs: &[&Var]) -> bool {
    is_recording() && inputs.iter().any(|v| v.requires_grad())
}

impl Var {
    fn leaf(value: Arc<Tensor>, requires_grad: bool) -> Var {
        Var(Arc::new(Inner {
            id: fresh_id(),
            shape: value.shape().to_vec(),
            requires_grad: AtomicBool::new(requires_grad),
            epoch: 0,
            value: RwLock::new(value),
        }))
    }

    /// A leaf that wants a gradient (a trainable parameter or a gradcheck input).
    pub fn param(value: Tensor) -> Var {
        Var::leaf(Arc::new(value), true)
    }

    /// A leaf without a gradient (data, masks, targets).
    pub fn constant(value: Tensor) -> Var {
        Var::leaf(Arc::new(value), false)
    }

    /// The result of an op whose node was not recorded (no input wants a gradient, or
    /// recording is off).
    pub fn untracked(value: impl Into<Arc<Tensor>>) -> Var {
        Var::leaf(value.into(), false)
    }

    /// The result of an op: records a node with `backward` on this thread's tape when
    /// [`needs_grad`] holds for `inputs`, and otherwise returns an untracked value (the
    /// closure is dropped unused). `backward` receives the output's gradient and returns one
    /// entry per input, in order; the tape checks each gradient's shape.
    pub fn from_op(
        value: impl Into<Arc<Tensor>>,
        inputs: &[&Var],
        backward: impl FnOnce(Tensor) -> Vec<Option<Tensor>> + 'static,
    ) -> Var {
        if !needs_grad(inputs) {
            return Var::untracked(value);
        }
        let value = value.into();
        let id = fresh_id();
        let shape = value.shape().to_vec();
        let epoch = TAPE.with(|t| {
            let mut t = t.borrow_mut();
            t.nodes.push(Node {
                out: id,
                inputs: inputs.iter().map(|v| (v.0.id, v.0.shape.clone())).collect(),
                backward: Box::new(backward),
            });
            t.epoch
        });
        Var(Arc::new(Inner {
            id,
            shape,
            requires_grad: AtomicBool::new(true),
            epoch,
            value: RwLock::new(value),
        }))
    }

    /// The current value (a shared handle: cloning it copies a pointer, not the data).
    pub fn value(&self) -> Arc<Tensor> {
        self.0
            .value
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The shape (fixed for the life of the `Var`).
    pub fn shape(&self) -> &[usize] {
        &self.0.shape
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        crate::tensor::numel(&self.0.shape)
    }

    /// The stable id that gradients are keyed by.
    pub fn id(&self) -> u64 {
        self.0.id
    }

    /// Whether gradients flow to this value.
    pub fn requires_grad(&self) -> bool {
        self.0.requires_grad.load(Ordering::Relaxed)
    }

    /// Turns a leaf into a constant of the same value and id, for every handle that shares
    /// it: ops recorded from now on compute no gradient for it (a frozen model's weights,
    /// such as the VAE inside Stage II). Nodes recorded before keep their decision. Panics
    /// if this `Var` is an op result, whose gradient the tape needs to reach its inputs.
    pub fn freeze(&self) {
        self.check_leaf("freeze");
        self.0.requires_grad.store(false, Ordering::Relaxed);
    }

    /// A constant holding the same value (gradients stop here).
    pub fn detach(&self) -> Var {
        Var(Arc::new(Inner {
            id: fresh_id(),
            shape: self.0.shape.clone(),
            requires_grad: AtomicBool::new(false),
            epoch: 0,
            value: RwLock::new(self.value()),
        }))
    }

    /// Replaces the value of a leaf, keeping its id (the optimiser's step). Panics if the
    /// shape changes or if this `Var` is an op result. Nodes already recorded keep the old
    /// value they saved.
    pub fn set_value(&self, value: Tensor) {
        self.check_leaf("set_value");
        assert_eq!(
            value.shape(),
            self.shape(),
            "set_value: new shape {:?} differs from the parameter's {:?}",
            value.shape(),
            self.shape()
        );
        *self.0.value.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(value);
    }

    /// Updates a leaf's value in place, keeping its id. The storage is reused when nothing
    /// else holds it (the usual case once backward has cleared the tape), copied otherwise.
    pub fn update(&self, f: impl FnOnce(&mut Tensor)) {
        self.check_leaf("update");
        let mut guard = self.0.value.write().unwrap_or_else(|e| e.into_inner());
        let t = Arc::make_mut(&mut guard);
        f(t);
        assert_eq!(
            t.shape(),
            self.0.shape.as_slice(),
            "update: the closure changed the shape of a parameter"
        );
    }

    fn check_leaf(&self, op: &str) {
        assert!(
            self.0.epoch == 0,
            "{op}: Var#{} is the result of an op, not a leaf",
            self.0.id
        );
    }

    /// Backward from a scalar (one-element) value with seed gradient 1.
    pub fn backward(&self) -> Gradients {
        assert_eq!(
            self.numel(),
            1,
            "backward: output of shape {:?} is not a scalar; use backward_with",
            self.shape()
        );
        self.backward_with(Tensor::ones(self.shape()))
    }

    /// Backward with an explicit seed gradient of this value's shape. Consumes the whole
    /// tape of this thread (nodes not on the path to `self` are dropped too), so one
    /// recorded graph supports one backward.
    pub fn backward_with(&self, seed: Tensor) -> Gradients {
        assert_eq!(
            seed.shape(),
            self.shape(),
            "backward_with: seed shape {:?} differs from the output's {:?}",
            seed.shape(),
            self.shape()
        );
        let nodes = TAPE.with(|t| {
            let mut t = t.borrow_mut();
            if self.0.epoch != 0 {
                assert!(
                    self.0.epoch == t.epoch,
                    "backward: Var#{} was recorded on another thread's tape or its tape was \
                     already consumed by an earlier backward/clear_tape",
                    self.0.id
                );
            }
            t.epoch = fresh_id();
            std::mem::take(&mut t.nodes)
        });
        let mut grads: HashMap<u64, Tensor> = HashMap::new();
        if self.requires_grad() {
            grads.insert(self.0.id, seed);
        }
        for node in nodes.into_iter().rev() {
            let Some(g) = grads.remove(&node.out) else {
                continue;
            };
            let ins = (node.backward)(g);
            assert_eq!(
                ins.len(),
                node.inputs.len(),
                "backward: an op returned {} gradients for {} inputs",
                ins.len(),
                node.inputs.len()
            );
            for ((id, shape), gi) in node.inputs.into_iter().zip(ins) {
                let Some(gi) = gi else { continue };
                assert_eq!(
                    gi.shape(),
                    shape.as_slice(),
                    "backward: an op produced a gradient of shape {:?} for an input of shape {:?}",
                    gi.shape(),
                    shape
                );
                match grads.entry(id) {
                    std::collections::hash_map::Entry::Occupied(mut e) => {
                        e.get_mut().add_assign(&gi)
                    }
                    std::collections::hash_map::Entry::Vacant(e) => {
                        e.insert(gi);
                    }
                }
            }
        }
        Gradients { map: grads }
    }
}

/// Gradients of the leaves after a backward pass, keyed by [`Var::id`].
#[derive(Debug, Default)]
pub struct Gradients {
    map: HashMap<u64, Tensor>,
}

impl Gradients {
    /// The gradient of `var`, or `None` if it did not influence the output.
    pub fn get(&self, var: &Var) -> Option<&Tensor> {
        self.map.get(&var.id())
    }

    /// Removes and returns the gradient of `var` (no copy).
    pub fn take(&mut self, var: &Var) -> Option<Tensor> {
        self.map.remove(&var.id())
    }

    /// Number of gradients held.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// True when no gradient is held.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fan_out_accumulates_and_tape_is_cleared() {
        let x = Var::param(Tensor::from_vec(vec![1.0, 2.0], &[2]));
        // y = x*x + x  =>  dy/dx = 2x + 1
        let y = x.mul(&x).add(&x).sum();
        assert_eq!(tape_len(), 3);
        let g = y.backward();
        assert_eq!(tape_len(), 0);
        assert_eq!(g.get(&x).unwrap().data(), &[3.0, 5.0]);
        assert_eq!(g.len(), 1, "only the leaf's gradient is kept");
    }

    #[test]
    fn backward_frees_every_saved_value() {
        let w = Var::param(Tensor::randn(&[4, 4], 1));
        let x = Var::constant(Tensor::randn(&[3, 4], 2));
        let h = x.matmul(&w).tanh();
        let loss = h.mul(&h).exp().sum();
        // The nodes hold shared handles to w's value (and to intermediate values).
        assert!(Arc::strong_count(&w.value()) > 2);
        let hv = h.value();
        assert!(Arc::strong_count(&hv) > 2, "h is saved by tanh and mul");
        drop(h);
        let _ = loss.backward();
        // After backward only the Vars themselves (and our probes) hold values.
        assert_eq!(Arc::strong_count(&w.value()), 2);
        assert_eq!(
            Arc::strong_count(&hv),
            1,
            "an intermediate is freed with its nodes"
        );
    }

    #[test]
    fn no_grad_records_nothing_and_constants_are_free() {
        let x = Var::param(Tensor::ones(&[3]));
        let c = Var::constant(Tensor::ones(&[3]));
        let y = no_grad(|| x.mul(&x).sum());
        assert_eq!(tape_len(), 0);
        assert!(!y.requires_grad());
        let z = c.mul(&c);
        assert_eq!(tape_len(), 0);
        assert!(!z.requires_grad());
    }

    #[test]
    fn a_frozen_leaf_gets_no_gradient_but_passes_one_on() {
        let w = Var::param(Tensor::randn(&[4, 4], 1));
        let x = Var::param(Tensor::randn(&[3, 4], 2));
        let shared = w.clone();
        let want = {
            let loss = x.matmul(&w).tanh().sum();
            let mut g = loss.backward();
            assert!(g.take(&w).is_some());
            g.take(&x).expect("x gradient")
        };
        shared.freeze();
        assert!(!w.requires_grad(), "every handle of the leaf is frozen");
        let loss = x.matmul(&w).tanh().sum();
        let mut g = loss.backward();
        assert!(g.take(&w).is_none());
        let got = g.take(&x).expect("x gradient");
        assert_eq!(got.data(), want.data(), "same bits through a frozen weight");
        // Only constants in, nothing recorded.
        let c = Var::constant(Tensor::ones(&[3, 4]));
        let _ = c.matmul(&w);
        assert_eq!(tape_len(), 0);
    }

    #[test]
    #[should_panic(expected = "not a leaf")]
    fn freezing_an_op_result_panics() {
        let x = Var::param(Tensor::ones(&[2]));
        x.mul(&x).freeze();
    }

    #[test]
    fn update_keeps_the_id_and_reuses_storage() {
        let w = Var::param(Tensor::ones(&[4]));
        let id = w.id();
        let before = w.value().data().as_ptr();
        w.update(|t| t.data_mut()[0] = 5.0);
        assert_eq!(w.id(), id);
        assert_eq!(w.value().data()[0], 5.0);
        assert_eq!(w.value().data().as_ptr(), before, "no copy when unshared");
        w.set_value(Tensor::zeros(&[4]));
        assert_eq!(w.value().data(), &[0.0; 4]);
    }

    #[test]
    #[should_panic(expected = "already consumed")]
    fn second_backward_on_a_consumed_tape_panics() {
        let x = Var::param(Tensor::ones(&[2]));
        let y = x.mul(&x).sum();
        let _ = y.backward();
        let _ = y.backward();
    }
}
