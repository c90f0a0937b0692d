//! Plain numbers, no gradients: a contiguous row-major `f32` tensor with a shape.
//!
//! Every higher layer (autograd, nn, the HINT model) stores its values in [`Tensor`].
//! A tensor owns its storage (`Vec<f32>`); views are not shared, so every shape
//! operation that moves data (permute, narrow, concat) returns a fresh contiguous
//! tensor. That costs copies but keeps every kernel a simple loop over a slice,
//! which is what a reader auditing the numbers wants.
//!
//! Shape letters used throughout the crate: B batch, T time (frames or tokens),
//! C channels, N persons, H history frames, K future frames, D feature width.

pub mod broadcast;
pub mod gemm;
pub mod kernels;
pub mod malloc;
pub mod ops;
pub mod rng;
pub mod shape;

pub use gemm::Transpose;
pub use rng::{CounterRng, SeededRng};

/// A contiguous, row-major `f32` tensor.
///
/// The last axis is the fastest-moving one: element `[i, j]` of a `[R, C]`
/// tensor lives at `data[i * C + j]`. A rank-0 tensor (shape `[]`) holds one value.
#[derive(Clone, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let head: Vec<f32> = self.data.iter().take(8).copied().collect();
        write!(f, "Tensor{:?} {:?}", self.shape, head)?;
        if self.data.len() > 8 {
            write!(f, "…")?;
        }
        Ok(())
    }
}

/// Number of elements of a shape (1 for the empty shape of a scalar).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Row-major strides of a contiguous shape, in elements.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

impl Tensor {
    /// Wraps `data` with `shape`. Panics if the element count differs.
    pub fn from_vec(data: Vec<f32>, shape: &[usize]) -> Tensor {
        assert_eq!(
            data.len(),
            numel(shape),
            "Tensor::from_vec: {} values cannot have shape {:?}",
            data.len(),
            shape
        );
        Tensor {
            shape: shape.to_vec(),
            data,
        }
    }

    /// Copies `data` into a new tensor of `shape`.
    pub fn from_slice(data: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_vec(data.to_vec(), shape)
    }

    /// A tensor of `shape` filled with `value`.
    pub fn full(shape: &[usize], value: f32) -> Tensor {
        Tensor::from_vec(vec![value; numel(shape)], shape)
    }

    /// A tensor of zeros.
    pub fn zeros(shape: &[usize]) -> Tensor {
        Tensor::full(shape, 0.0)
    }

    /// A tensor of ones.
    pub fn ones(shape: &[usize]) -> Tensor {
        Tensor::full(shape, 1.0)
    }

    /// A rank-0 tensor holding `value`.
    pub fn scalar(value: f32) -> Tensor {
        Tensor::from_vec(vec![value], &[])
    }

    /// Standard-normal samples from a seeded generator (same seed, same bits).
    pub fn randn(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = SeededRng::new(seed);
        Tensor::from_vec(rng.normal_vec(numel(shape)), shape)
    }

    /// Uniform samples in `[lo, hi)` from a seeded generator.
    pub fn rand_uniform(shape: &[usize], lo: f32, hi: f32, seed: u64) -> Tensor {
        let mut rng = SeededRng::new(seed);
        Tensor::from_vec(rng.uniform_vec(numel(shape), lo, hi), shape)
    }

    /// The shape, outermost axis first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of axes.
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Total number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// Size of axis `axis`.
    pub fn dim(&self, axis: usize) -> usize {
        self.shape[axis]
    }

    /// The storage, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Mutable storage, row-major.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Gives up the storage.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> f32 {
        assert_eq!(
            self.data.len(),
            1,
            "Tensor::item: tensor of shape {:?} is not a single value",
            self.shape
        );
        self.data[0]
    }

    /// Same data, new shape (same element count). One axis may be `usize::MAX`
    /// to mean "whatever is left", like PyTorch's `-1`.
    pub fn reshape(&self, shape: &[usize]) -> Tensor {
        self.clone().into_reshape(shape)
    }

    /// [`Tensor::reshape`] without copying the storage.
    pub fn into_reshape(mut self, shape: &[usize]) -> Tensor {
        let shape = resolve_shape(&self.shape, shape, "reshape");
        self.shape = shape;
        self
    }
}

/// Resolves one `usize::MAX` wildcard in `new` against the element count of `old`.
fn resolve_shape(old: &[usize], new: &[usize], op: &str) -> Vec<usize> {
    let total = numel(old);
    let wild: Vec<usize> = (0..new.len()).filter(|&i| new[i] == usize::MAX).collect();
    let mut out = new.to_vec();
    match wild.len() {
        0 => {}
        1 => {
            let known: usize = new.iter().filter(|&&d| d != usize::MAX).product();
            assert!(
                known > 0 && total.is_multiple_of(known),
                "{op}: cannot infer the wildcard of {new:?} from shape {old:?}"
            );
            out[wild[0]] = total / known;
        }
        _ => panic!("{op}: more than one wildcard in {new:?}"),
    }
    assert_eq!(
        numel(&out),
        total,
        "{op}: shape {old:?} cannot become {new:?}"
    );
    out
}
