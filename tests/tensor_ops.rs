//! Tensor ops on odd shapes (1, 7, 33, 129): every fast path against its
//! element-by-element reference, adjoint pairs against each other, and the
//! rule that shape mismatches panic with the op's name and both shapes.

use hint::tensor::broadcast::{sum_to_shape_naive, zip_broadcast_naive};
use hint::tensor::gemm::gemm_naive;
use hint::tensor::ops::{sum_to_shape, zip_broadcast, zip_broadcast_par};
use hint::tensor::{Tensor, Transpose};

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

fn assert_close(got: &Tensor, want: &Tensor, tol: f32, what: &str) {
    assert_eq!(got.shape(), want.shape(), "{what}: shapes");
    for (i, (a, b)) in got.data().iter().zip(want.data()).enumerate() {
        assert!(
            (a - b).abs() <= tol * (1.0 + b.abs()),
            "{what}: element {i}: {a} vs {b}"
        );
    }
}

/// Operand shape pairs that broadcast: trailing vectors, middle stretches,
/// both operands stretched, and rank differences.
fn broadcast_pairs() -> Vec<(Vec<usize>, Vec<usize>)> {
    vec![
        (vec![7, 33, 129], vec![129]),
        (vec![7, 33, 129], vec![7, 1, 129]),
        (vec![7, 1, 129], vec![7, 33, 1]),
        (vec![33, 1], vec![1, 7]),
        (vec![1], vec![7, 33]),
        (vec![7, 33], vec![7, 33]),
        (vec![2, 7, 1, 33], vec![7, 129, 1]),
        (vec![129, 7, 129], vec![129, 1, 129]),
        (vec![1, 1, 1], vec![1]),
        (vec![5, 0, 3], vec![3]),
    ]
}

#[test]
fn broadcasting_matches_the_odometer_reference_and_thread_counts() {
    for (i, (sa, sb)) in broadcast_pairs().into_iter().enumerate() {
        let a = Tensor::randn(&sa, i as u64);
        let b = Tensor::randn(&sb, 100 + i as u64);
        for (name, f) in [
            ("add", (|x, y| x + y) as fn(f32, f32) -> f32),
            ("mul", |x, y| x * y),
            ("div", |x, y| x / (y.abs() + 1.0)),
        ] {
            let want = zip_broadcast_naive(&a, &b, f);
            let seq = zip_broadcast(&a, &b, name, f);
            assert_eq!(bits(&seq), bits(&want), "{name} {sa:?} {sb:?}");
            for threads in [1, 2, 3] {
                let par = pool(threads).install(|| zip_broadcast_par(&a, &b, name, f));
                assert_eq!(
                    bits(&par),
                    bits(&want),
                    "{name} {sa:?} {sb:?} {threads} threads"
                );
            }
            // Operands swapped.
            let swapped = zip_broadcast(&b, &a, name, f);
            assert_eq!(bits(&swapped), bits(&zip_broadcast_naive(&b, &a, f)));
        }
        // The public methods go through the same kernels.
        assert_eq!(
            bits(&a.add(&b)),
            bits(&zip_broadcast_naive(&a, &b, |x, y| x + y))
        );
        assert_eq!(
            bits(&a.mul(&b)),
            bits(&zip_broadcast_naive(&a, &b, |x, y| x * y))
        );
    }
}

#[test]
fn sum_to_shape_undoes_every_broadcast() {
    for (i, (sa, sb)) in broadcast_pairs().into_iter().enumerate() {
        let a = Tensor::randn(&sa, i as u64);
        let b = Tensor::randn(&sb, 100 + i as u64);
        let g = a.add(&b);
        for target in [&sa, &sb] {
            let got = sum_to_shape(&g, target);
            let want = sum_to_shape_naive(&g, target);
            assert_close(
                &got,
                &want,
                1e-5,
                &format!("sum_to_shape {:?} -> {target:?}", g.shape()),
            );
        }
    }
    // A gradient summed over the rows of [B, T, C] down to the bias [C].
    let g = Tensor::ones(&[7, 33, 129]);
    assert!(sum_to_shape(&g, &[129]).data().iter().all(|&v| v == 231.0));
    assert!(sum_to_shape(&g, &[7, 33, 1])
        .data()
        .iter()
        .all(|&v| v == 129.0));
}

#[test]
fn permute_matches_reference_for_every_order() {
    let x = Tensor::randn(&[7, 1, 33, 5], 1);
    let perms: Vec<[usize; 4]> = vec![
        [0, 1, 2, 3],
        [0, 2, 1, 3],
        [2, 0, 1, 3],
        [3, 2, 1, 0],
        [0, 1, 3, 2],
        [1, 3, 0, 2],
        [3, 0, 2, 1],
    ];
    for p in perms {
        assert_eq!(x.permute(&p), x.permute_naive(&p), "perm {p:?}");
    }
    let y = Tensor::randn(&[129, 33], 2);
    assert_eq!(y.transpose(0, 1), y.permute_naive(&[1, 0]));
    assert_eq!(y.transpose(0, 1).transpose(0, 1), y);
}

#[test]
fn reductions_match_f64_loops_along_every_axis() {
    let shape = [7, 33, 129];
    let x = Tensor::randn(&shape, 3);
    for axis in 0..3 {
        let sum = x.sum_axis(axis, false);
        let mean = x.mean_axis(axis, true);
        let max = x.max_axis(axis, false);
        let mut out_shape = shape.to_vec();
        out_shape.remove(axis);
        assert_eq!(sum.shape(), &out_shape[..]);
        let mut keep = shape.to_vec();
        keep[axis] = 1;
        assert_eq!(mean.shape(), &keep[..]);
        for (o, (&s, (&m, &mx))) in sum
            .data()
            .iter()
            .zip(mean.data().iter().zip(max.data()))
            .enumerate()
        {
            // Decode the output index, then loop over the reduced axis.
            let mut idx = [0; 3];
            let mut rem = o;
            for ax in (0..3).rev() {
                if ax == axis {
                    continue;
                }
                idx[ax] = rem % shape[ax];
                rem /= shape[ax];
            }
            let vals: Vec<f64> = (0..shape[axis])
                .map(|l| {
                    idx[axis] = l;
                    x.data()[(idx[0] * 33 + idx[1]) * 129 + idx[2]] as f64
                })
                .collect();
            let want_sum: f64 = vals.iter().sum();
            let want_max = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            assert!((s as f64 - want_sum).abs() < 1e-4, "sum axis {axis}");
            assert!(
                (m as f64 - want_sum / shape[axis] as f64).abs() < 1e-5,
                "mean axis {axis}"
            );
            assert_eq!(mx as f64, want_max, "max axis {axis}");
        }
    }
    // The parallel last-axis path gives the same bits on any thread count.
    let big = Tensor::randn(&[129, 7, 129], 4);
    let one = pool(1).install(|| big.sum_axis(2, false));
    assert_eq!(
        bits(&one),
        bits(&pool(3).install(|| big.sum_axis(2, false)))
    );
}

#[test]
fn gather_and_index_select_are_adjoint_to_their_scatters() {
    // <gather(x), y> == <x, scatter_add(y)> for any x, y: the backward is right.
    let x = Tensor::randn(&[7, 33, 5], 5);
    let idx: Vec<usize> = (0..7 * 4 * 5).map(|i| (i * 13 + 3) % 33).collect();
    let g = x.gather(1, &idx, &[7, 4, 5]);
    assert_eq!(g.data()[0], x.data()[3 * 5]);
    let y = Tensor::randn(&[7, 4, 5], 6);
    let lhs: f64 = g
        .data()
        .iter()
        .zip(y.data())
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum();
    let s = Tensor::scatter_add(x.shape(), 1, &idx, &y);
    let rhs: f64 = x
        .data()
        .iter()
        .zip(s.data())
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum();
    assert!((lhs - rhs).abs() < 1e-4, "{lhs} vs {rhs}");
    // Embedding lookup and its backward, with a repeated index.
    let table = Tensor::randn(&[33, 7], 7);
    let rows = [5, 0, 5, 32];
    let e = table.index_select(0, &rows);
    assert_eq!(e.narrow(0, 3, 1).data(), table.narrow(0, 32, 1).data());
    let de = Tensor::randn(&[4, 7], 8);
    let lhs: f64 = e
        .data()
        .iter()
        .zip(de.data())
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum();
    let dt = Tensor::index_add(table.shape(), 0, &rows, &de);
    let rhs: f64 = table
        .data()
        .iter()
        .zip(dt.data())
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum();
    assert!((lhs - rhs).abs() < 1e-4, "{lhs} vs {rhs}");
}

#[test]
fn narrow_concat_stack_round_trip() {
    let x = Tensor::randn(&[7, 33, 3], 9);
    let parts = [x.narrow(1, 0, 1), x.narrow(1, 1, 31), x.narrow(1, 32, 1)];
    assert_eq!(Tensor::concat(&[&parts[0], &parts[1], &parts[2]], 1), x);
    let s = Tensor::stack(&[&x, &x], 1);
    assert_eq!(s.shape(), &[7, 2, 33, 3]);
    assert_eq!(s.narrow(1, 1, 1).squeeze(1), x);
    assert_eq!(x.unsqueeze(3).shape(), &[7, 33, 3, 1]);
}

#[test]
fn matmul_nn_nt_tn_batched_and_shared_match_naive() {
    for &(batch, m, k, n) in &[
        (1usize, 1usize, 7usize, 33usize),
        (3, 33, 129, 7),
        (2, 129, 1, 33),
        (5, 7, 33, 129),
    ] {
        for (ta, tb) in [
            (Transpose::N, Transpose::N),
            (Transpose::N, Transpose::T),
            (Transpose::T, Transpose::N),
            (Transpose::T, Transpose::T),
        ] {
            let sa = if ta == Transpose::N {
                [batch, m, k]
            } else {
                [batch, k, m]
            };
            let sb = if tb == Transpose::N {
                [batch, k, n]
            } else {
                [batch, n, k]
            };
            let a = Tensor::randn(&sa, (m + k) as u64);
            let b = Tensor::randn(&sb, (k + n) as u64);
            let got = pool(2).install(|| a.matmul_t(&b, ta, tb));
            assert_eq!(got.shape(), &[batch, m, n]);
            let mut want = vec![0.0; batch * m * n];
            for i in 0..batch {
                gemm_naive(
                    m,
                    k,
                    n,
                    &a.data()[i * m * k..],
                    ta,
                    &b.data()[i * k * n..],
                    tb,
                    &mut want[i * m * n..(i + 1) * m * n],
                    false,
                );
            }
            assert_close(
                &got,
                &Tensor::from_vec(want, &[batch, m, n]),
                1e-4,
                &format!("{ta:?}{tb:?}"),
            );
            for threads in [1, 3] {
                let again = pool(threads).install(|| a.matmul_t(&b, ta, tb));
                assert_eq!(bits(&again), bits(&got), "{ta:?}{tb:?} {threads} threads");
            }
            // A rank-2 right operand is shared by every batch entry.
            let w = b.narrow(0, 0, 1).squeeze(0);
            let shared = a.matmul_t(&w, ta, tb);
            let first = a.narrow(0, 0, 1).squeeze(0).matmul_t(&w, ta, tb);
            assert_eq!(bits(&shared.narrow(0, 0, 1).squeeze(0)), bits(&first));
        }
    }
}

#[test]
#[should_panic(expected = "matmul (NT): shapes [2, 3, 4] and [2, 5, 3] do not multiply")]
fn matmul_mismatch_names_op_and_shapes() {
    let _ =
        Tensor::zeros(&[2, 3, 4]).matmul_t(&Tensor::zeros(&[2, 5, 3]), Transpose::N, Transpose::T);
}

#[test]
#[should_panic(expected = "mul: shapes [7, 33] and [7, 1, 32] do not broadcast")]
fn broadcast_mismatch_names_op_and_shapes() {
    let _ = Tensor::zeros(&[7, 33]).mul(&Tensor::zeros(&[7, 1, 32]));
}

#[test]
#[should_panic(expected = "sum_to_shape: [2] does not broadcast to [3, 4]")]
fn sum_to_shape_mismatch_names_shapes() {
    let _ = sum_to_shape(&Tensor::zeros(&[3, 4]), &[2]);
}

#[test]
#[should_panic(
    expected = "gather: index shape [2, 2] (4 indices) does not fit [3, 4] along axis 0"
)]
fn gather_mismatch_names_shapes() {
    let _ = Tensor::zeros(&[3, 4]).gather(0, &[0; 4], &[2, 2]);
}

#[test]
#[should_panic(expected = "concat: shapes [2, 3] and [3, 3] differ off axis 1")]
fn concat_mismatch_names_shapes() {
    let _ = Tensor::concat(&[&Tensor::zeros(&[2, 3]), &Tensor::zeros(&[3, 3])], 1);
}
