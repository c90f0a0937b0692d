//! Matrix products: `matmul_t` with either operand transposed, batched over leading axes,
//! or with a shared rank-2 right operand (a Linear layer's weight).
//!
//! Layouts (row-major, as in [`crate::tensor::gemm`]): `A` is `[.., M, K]`, or `[.., K, M]`
//! when `ta == T`; `B` is `[.., K, N]`, or `[.., N, K]` when `tb == T`, or rank 2 and
//! shared by every batch entry; `C` is `[.., M, N]`.
//!
//! Backward, with `op(X)` the logical operand: `dop(A) = dC · op(B)ᵀ` and
//! `dop(B) = op(A)ᵀ · dC`. Each is issued as one GEMM whose transposes are chosen so that
//! the result lands directly in the operand's stored layout; no transposed copy is made.
//! For a shared weight the batch is folded into the GEMM's inner dimension, so the weight
//! gradient is one large GEMM rather than a sum of small ones.

use crate::autograd::tape::Var;
use crate::tensor::gemm::{gemm, Transpose};
use crate::tensor::{numel, Tensor};

fn flip(t: Transpose) -> Transpose {
    match t {
        Transpose::N => Transpose::T,
        Transpose::T => Transpose::N,
    }
}

/// The logical `(M, K)` of a stored `[.., r, c]` left operand, or `(K, N)` of a right one.
fn logical(shape: &[usize], t: Transpose) -> (usize, usize) {
    let (r, c) = (shape[shape.len() - 2], shape[shape.len() - 1]);
    match t {
        Transpose::N => (r, c),
        Transpose::T => (c, r),
    }
}

/// `dA` in `A`'s stored layout. `a_shape` is A's stored shape; `b` is B's value.
fn grad_a(g: &Tensor, a_shape: &[usize], b: &Tensor, ta: Transpose, tb: Transpose) -> Tensor {
    let (m, k) = logical(a_shape, ta);
    let n = logical(b.shape(), tb).1;
    let batch = numel(&a_shape[..a_shape.len() - 2]);
    let shared = b.rank() == 2;
    let mut da = vec![0.0f32; batch * m * k];
    match ta {
        // dA[M,K] = dC[M,N] · op(B)ᵀ.
        Transpose::N if shared => gemm(
            batch * m,
            n,
            k,
            g.data(),
            Transpose::N,
            b.data(),
            flip(tb),
            &mut da,
            false,
        ),
        // dAᵀ stored [K,M] = op(B)[K,N] · dCᵀ.
        _ => {
            let b_step = if shared { 0 } else { k * n };
            for i in 0..batch {
                let gi = &g.data()[i * m * n..(i + 1) * m * n];
                let bi = &b.data()[i * b_step..i * b_step + k * n];
                let di = &mut da[i * m * k..(i + 1) * m * k];
                match ta {
                    Transpose::N => gemm(m, n, k, gi, Transpose::N, bi, flip(tb), di, false),
                    Transpose::T => gemm(k, n, m, bi, tb, gi, Transpose::T, di, false),
                }
            }
        }
    }
    Tensor::from_vec(da, a_shape)
}

/// `dB` in `B`'s stored layout. `a` is A's value; `b_shape` is B's stored shape.
fn grad_b(g: &Tensor, a: &Tensor, b_shape: &[usize], ta: Transpose, tb: Transpose) -> Tensor {
    let (m, k) = logical(a.shape(), ta);
    let n = logical(b_shape, tb).1;
    let batch = numel(&a.shape()[..a.rank() - 2]);
    let shared = b_shape.len() == 2;
    let mut db = vec![0.0f32; numel(b_shape)];
    if shared && ta == Transpose::N {
        // Fold the batch into the sum: A is [batch·M, K], dC is [batch·M, N].
        let bm = batch * m;
        match tb {
            Transpose::N => gemm(
                k,
                bm,
                n,
                a.data(),
                Transpose::T,
                g.data(),
                Transpose::N,
                &mut db,
                false,
            ),
            Transpose::T => gemm(
                n,
                bm,
                k,
                g.data(),
                Transpose::T,
                a.data(),
                Transpose::N,
                &mut db,
                false,
            ),
        }
    } else {
        let b_step = if shared { 0 } else { k * n };
        for i in 0..batch {
            let gi = &g.data()[i * m * n..(i + 1) * m * n];
            let ai = &a.data()[i * m * k..(i + 1) * m * k];
            let di = &mut db[i * b_step..i * b_step + k * n];
            // With a shared B every batch entry adds into the same buffer.
            let acc = shared && i > 0;
            match tb {
                // dB[K,N] = op(A)ᵀ · dC.
                Transpose::N => gemm(k, m, n, ai, flip(ta), gi, Transpose::N, di, acc),
                // dBᵀ stored [N,K] = dCᵀ · op(A).
                Transpose::T => gemm(n, m, k, gi, Transpose::T, ai, ta, di, acc),
            }
        }
    }
    Tensor::from_vec(db, b_shape)
}

impl Var {
    /// `op(self) · op(other)` over the last two axes (see the module docs for layouts).
    /// Panics naming both shapes when they do not multiply.
    pub fn matmul_t(&self, other: &Var, ta: Transpose, tb: Transpose) -> Var {
        let (a, b) = (self.value(), other.value());
        let y = a.matmul_t(&b, ta, tb);
        let (na, nb) = (self.requires_grad(), other.requires_grad());
        Var::from_op(y, &[self, other], move |g| {
            let ga = na.then(|| grad_a(&g, a.shape(), &b, ta, tb));
            let gb = nb.then(|| grad_b(&g, &a, b.shape(), ta, tb));
            vec![ga, gb]
        })
    }

    /// The affine map of a Linear layer, fused: `y = x·Wᵀ + b` for `x` `[.., in]`, `w`
    /// `[out, in]` (PyTorch's layout), `b` `[out]`, giving `[.., out]`. The bias is written
    /// into the output first and the GEMM accumulates onto it, so the bias costs no extra
    /// pass; its gradient is the sum of the output gradient over all rows.
    pub fn linear(&self, w: &Var, b: Option<&Var>) -> Var {
        let (xv, wv) = (self.value(), w.value());
        assert!(
            wv.rank() == 2 && xv.rank() >= 1 && xv.shape()[xv.rank() - 1] == wv.shape()[1],
            "linear: input {:?} and weight {:?} do not multiply (weight is [out, in])",
            xv.shape(),
            wv.shape()
        );
        let (out_f, in_f) = (wv.shape()[0], wv.shape()[1]);
        let rows = numel(&xv.shape()[..xv.rank() - 1]);
        let mut y_shape = xv.shape().to_vec();
        *y_shape.last_mut().expect("rank checked") = out_f;
        let mut y = Vec::with_capacity(rows * out_f);
        let bv = b.map(|b| b.value());
        match &bv {
            Some(bias) => {
                assert_eq!(
                    bias.shape(),
                    &[out_f],
                    "linear: bias {:?} does not match weight {:?}",
                    bias.shape(),
                    wv.shape()
                );
                for _ in 0..rows {
                    y.extend_from_slice(bias.data());
                }
            }
            None => y.resize(rows * out_f, 0.0),
        }
        let mut inputs = vec![self, w];
        inputs.extend(b);
        let grad = crate::autograd::needs_grad(&inputs);
        // Inference on a few rows reads a packed copy of the weight (same bits).
        let packed = !grad
            && crate::autograd::packed_weights::try_linear_rows(
                rows,
                xv.data(),
                w,
                &wv,
                0,
                out_f,
                &mut y,
                bv.is_some(),
            );
        if !packed {
            gemm(
                rows,
                in_f,
                out_f,
                xv.data(),
                Transpose::N,
                wv.data(),
                Transpose::T,
                &mut y,
                bv.is_some(),
            );
        }
        let y = Tensor::from_vec(y, &y_shape);
        if !grad {
            return Var::untracked(y);
        }
        let (nx, nw) = (self.requires_grad(), w.requires_grad());
        let nb = b.map(|b| b.requires_grad());
        Var::from_op(y, &inputs, move |g| {
            let (tn, tt) = (Transpose::N, Transpose::T);
            let gx = nx.then(|| grad_a(&g, xv.shape(), &wv, tn, tt));
            let gw = nw.then(|| grad_b(&g, &xv, wv.shape(), tn, tt));
            let mut out = vec![gx, gw];
            if let Some(nb) = nb {
                out.push(nb.then(|| super::reduce_to(g, &[out_f])));
            }
            out
        })
    }

    /// `self · other`, neither transposed.
    pub fn matmul(&self, other: &Var) -> Var {
        self.matmul_t(other, Transpose::N, Transpose::N)
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::assert_gradients;
    use crate::autograd::Var;
    use crate::tensor::{Tensor, Transpose};

    const ALL: [(Transpose, Transpose); 4] = [
        (Transpose::N, Transpose::N),
        (Transpose::N, Transpose::T),
        (Transpose::T, Transpose::N),
        (Transpose::T, Transpose::T),
    ];

    fn stored(batch: &[usize], r: usize, c: usize, t: Transpose) -> Vec<usize> {
        let mut s = batch.to_vec();
        match t {
            Transpose::N => s.extend([r, c]),
            Transpose::T => s.extend([c, r]),
        }
        s
    }

    #[test]
    fn matmul_every_transpose_batched_and_shared_weight() {
        let (m, k, n) = (3, 4, 5);
        for (i, (ta, tb)) in ALL.into_iter().enumerate() {
            for (j, (ba, bb)) in [
                (&[][..], &[][..]),
                (&[2][..], &[2][..]),
                (&[2, 3][..], &[][..]),
            ]
            .into_iter()
            .enumerate()
            {
                let a = Tensor::randn(&stored(ba, m, k, ta), (i * 10 + j) as u64);
                let b = Tensor::randn(&stored(bb, k, n, tb), (i * 10 + j + 100) as u64);
                let name = format!("matmul {ta:?}{tb:?} batch {ba:?} x {bb:?}");
                assert_gradients(&name, |v| v[0].matmul_t(&v[1], ta, tb), &[&a, &b]);
            }
        }
    }

    #[test]
    fn matmul_on_random_shapes() {
        let mut rng = crate::tensor::SeededRng::new(5);
        for trial in 0..8u64 {
            let (m, k, n) = (1 + rng.below(5), 1 + rng.below(5), 1 + rng.below(5));
            let (ta, tb) = ALL[rng.below(4)];
            let batch: Vec<usize> = (0..rng.below(3)).map(|_| 1 + rng.below(3)).collect();
            let shared = rng.below(2) == 0;
            let a = Tensor::randn(&stored(&batch, m, k, ta), trial);
            let bb: &[usize] = if shared { &[] } else { &batch };
            let b = Tensor::randn(&stored(bb, k, n, tb), 50 + trial);
            let name = format!("matmul {ta:?}{tb:?} {:?} x {:?}", a.shape(), b.shape());
            assert_gradients(&name, |v| v[0].matmul_t(&v[1], ta, tb), &[&a, &b]);
        }
    }

    #[test]
    fn linear_with_and_without_bias() {
        let x = Tensor::randn(&[2, 3, 4], 1);
        let w = Tensor::randn(&[5, 4], 2);
        let b = Tensor::randn(&[5], 3);
        assert_gradients("linear", |v| v[0].linear(&v[1], Some(&v[2])), &[&x, &w, &b]);
        assert_gradients("linear no bias", |v| v[0].linear(&v[1], None), &[&x, &w]);
        // Same values as the unfused composition.
        let (xv, wv, bv) = (Var::constant(x), Var::constant(w), Var::constant(b));
        let fused = xv.linear(&wv, Some(&bv));
        let plain = xv.matmul_t(&wv, Transpose::N, Transpose::T).add(&bv);
        for (a, c) in fused.value().data().iter().zip(plain.value().data()) {
            assert!((a - c).abs() < 1e-5);
        }
    }

    #[test]
    #[should_panic(expected = "do not multiply")]
    fn mismatch_names_both_shapes() {
        let a = Var::constant(Tensor::zeros(&[2, 3]));
        let _ = a.matmul(&a);
    }
}
