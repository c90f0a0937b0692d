//! The two cross-attention memories of the denoiser, projected once per batch: the
//! partners' histories with their relative transforms (Eq. 6–7) and the text tokens
//! (Eq. 8).
//!
//! [`WindowConditions`] lays both out for the general case: `max_partners · H` partner
//! slots per row, most of them empty padding for two persons, and one text per row, the
//! same caption repeated for every person of a scene (and for every scene of a clip).
//! Projecting that layout as it stands does work whose result is thrown away or
//! repeated, so [`Denoiser::memories`] builds a tighter one that gives the same
//! attention:
//!
//! - **Occupied partner slots only.** Each row keeps its occupied slots, in slot order,
//!   with the slot embedding of the slot each token came from, and rows are padded only
//!   to the largest number of partners in the batch. A padded slot is a masked key, and a
//!   masked key adds exactly zero to the attention, so dropping it changes nothing but
//!   the order of a softmax sum (a few ulps). For a 2-person batch this is 4 keys instead
//!   of 12.
//! - **One text memory per distinct caption.** Rows whose text tokens and mask are equal
//!   (bit for bit) share one projection; each block's keys/values are computed for the
//!   distinct captions and copied out to the rows ([`Memories::text_rows`]). A row's
//!   projection does not depend on the other rows of the GEMM, so this gives the same
//!   bits. The backward sums the shared rows' gradients before the weight gradient,
//!   which changes the order of that sum only.
//!
//! [`MemoryLayout::Padded`] keeps the plain layout, as the reference the tests compare
//! the compact one against.

use super::Denoiser;
use crate::autograd::Var;
use crate::hint::conditions::{WindowConditions, TEXT_DIM};
use crate::hint::features::D;
use std::collections::HashMap;

/// How [`Denoiser::memories_with`] lays out the memories.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum MemoryLayout {
    /// Occupied partner slots only; one text projection per distinct caption.
    Compact,
    /// Every slot of every row, one text projection per row (the layout of
    /// [`WindowConditions`]); the reference for the tests.
    #[cfg_attr(not(test), allow(dead_code))]
    Padded,
}

/// The projected cross-attention memories of one batch (B rows).
pub(crate) struct Memories {
    /// Partner tokens `[B, P'·H, d]` and their key-padding mask `[B·P'·H]` (true = empty),
    /// when the partner condition is on.
    pub partners: Option<(Var, Vec<bool>)>,
    /// Text tokens `[U, L, d]`, one per distinct caption (`U = B` without sharing).
    pub text: Var,
    /// The distinct caption of each row (`[B]`, into `text`), or `None` when `text` has
    /// one entry per row.
    pub text_rows: Option<Vec<usize>>,
    /// The text key-padding mask `[B·L]`, per row.
    pub text_mask: Vec<bool>,
}

impl Memories {
    /// A block's text keys/values `[U, L, 2d]` moved out to the rows `[B, L, 2d]`.
    pub fn text_per_row(&self, kv: Var) -> Var {
        match &self.text_rows {
            Some(rows) => kv.index_select(0, rows),
            None => kv,
        }
    }
}

/// Which partner tokens a compact memory keeps, for `b` rows of `ph` slots.
#[derive(Debug, PartialEq)]
struct Occupied {
    /// Tokens per row in the compact memory (the most occupied slots of any row, ≥ 1).
    width: usize,
    /// For each compact token (`[B·width]`), the slot it was read from.
    slots: Vec<usize>,
    /// The compact key-padding mask (`[B·width]`, true = empty).
    mask: Vec<bool>,
}

/// The occupied slots of each row (in slot order), then empty ones as padding up to
/// the widest row. A batch without any partner keeps one (empty) slot, so the attention
/// still sees a fully masked memory, which gives zeros, as before.
fn occupied_slots(mask: &[bool], b: usize, ph: usize) -> Occupied {
    assert_eq!(mask.len(), b * ph, "occupied_slots: mask length");
    let rows: Vec<&[bool]> = mask.chunks(ph.max(1)).collect();
    let width = rows
        .iter()
        .map(|r| r.iter().filter(|&&m| !m).count())
        .max()
        .unwrap_or(0)
        .max(1);
    let mut slots = Vec::with_capacity(b * width);
    let mut out = Vec::with_capacity(b * width);
    for r in rows {
        let full = (0..ph).filter(|&s| !r[s]);
        let empty = (0..ph).filter(|&s| r[s]);
        for s in full.chain(empty).take(width) {
            slots.push(s);
            out.push(r[s]);
        }
    }
    Occupied {
        width,
        slots,
        mask: out,
    }
}

/// Groups the `b` rows of `text` (`[B, L, E]` values) with their masks (`[B·L]`) by equal
/// content: the first row of each group, in row order, and each row's group.
fn distinct_rows(text: &[f32], mask: &[bool], b: usize) -> (Vec<usize>, Vec<usize>) {
    let (tw, mw) = (text.len() / b.max(1), mask.len() / b.max(1));
    let row = |i: usize| (&text[i * tw..(i + 1) * tw], &mask[i * mw..(i + 1) * mw]);
    let key = |i: usize| {
        // FNV-1a over the bits: only a bucket; equality is checked on the values.
        let (t, m) = row(i);
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for x in t
            .iter()
            .map(|x| x.to_bits())
            .chain(m.iter().map(|&m| m as u32))
        {
            h = (h ^ x as u64).wrapping_mul(0x0100_0000_01b3);
        }
        h
    };
    let mut firsts: Vec<usize> = Vec::new();
    let mut buckets: HashMap<u64, Vec<usize>> = HashMap::new();
    let mut group = Vec::with_capacity(b);
    for i in 0..b {
        let (t, m) = row(i);
        let same = |&&u: &&usize| {
            let (tu, mu) = row(firsts[u]);
            mu == m && tu.iter().zip(t).all(|(x, y)| x.to_bits() == y.to_bits())
        };
        let bucket = buckets.entry(key(i)).or_default();
        let g = match bucket.iter().find(same) {
            Some(&u) => u,
            None => {
                bucket.push(firsts.len());
                firsts.push(i);
                firsts.len() - 1
            }
        };
        group.push(g);
    }
    (firsts, group)
}

impl Denoiser {
    /// The batch's memories in the compact layout (module docs).
    pub(super) fn memories(&self, c: &WindowConditions) -> Memories {
        self.memories_with(c, MemoryLayout::Compact)
    }

    /// The batch's memories in the given layout.
    pub(crate) fn memories_with(&self, c: &WindowConditions, layout: MemoryLayout) -> Memories {
        let s = self.config.switches;
        let b = c.rows();
        let partners = s.partners.then(|| match layout {
            MemoryLayout::Padded => {
                let p = self
                    .partner_in
                    .forward(&Var::constant(c.partners.clone()))
                    .add(&self.relative_in.forward(&Var::constant(c.relative.clone())));
                (self.partner_slots.forward(&p), c.partner_mask.clone())
            }
            MemoryLayout::Compact => self.compact_partners(c),
        });
        // [E_word ; e]: keep the word tokens and/or the command token per the switches.
        // Each row's command token is its last unmasked token.
        let l = c.text_len();
        let mut text = c.text.clone();
        let mut mask = c.text_mask.clone();
        for i in 0..b {
            let valid = (0..l).filter(|&k| !c.text_mask[i * l + k]).count();
            for k in 0..valid {
                let is_command = k + 1 == valid;
                let keep = if is_command { s.command } else { s.words };
                if !keep {
                    mask[i * l + k] = true;
                    let row = (i * l + k) * TEXT_DIM;
                    text.data_mut()[row..row + TEXT_DIM].fill(0.0);
                }
            }
        }
        let (text, text_rows) = match layout {
            MemoryLayout::Compact => {
                let (firsts, group) = distinct_rows(text.data(), &mask, b);
                if firsts.len() < b {
                    (text.index_select(0, &firsts), Some(group))
                } else {
                    (text, None)
                }
            }
            MemoryLayout::Padded => (text, None),
        };
        Memories {
            partners,
            text: self.text_in.forward(&Var::constant(text)),
            text_rows,
            text_mask: mask,
        }
    }

    /// The partner memory on occupied slots only (module docs): `[B, P'·H, d]` and its
    /// mask.
    fn compact_partners(&self, c: &WindowConditions) -> (Var, Vec<bool>) {
        let (b, ph, d) = (c.rows(), c.partners.shape()[1], self.config.hidden);
        let occ = occupied_slots(&c.partner_mask, b, ph);
        let w = occ.width;
        // Token k of row i in the padded layout is entry i·ph + k of the flattened axis.
        let flat: Vec<usize> = occ
            .slots
            .iter()
            .enumerate()
            .map(|(j, &s)| (j / w) * ph + s)
            .collect();
        let hist = c.partners.reshape(&[b * ph, D]).index_select(0, &flat);
        let rel = c.relative.reshape(&[b * ph, 9]).index_select(0, &flat);
        let p = self
            .partner_in
            .forward(&Var::constant(hist.reshape(&[b, w, D])))
            .add(
                &self
                    .relative_in
                    .forward(&Var::constant(rel.reshape(&[b, w, 9]))),
            );
        let pe = self
            .partner_slots
            .pe
            .index_select(0, &occ.slots)
            .reshape(&[b, w, d]);
        (p.add(&pe), occ.mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::canonical::H;
    use crate::hint::conditions::{PersonConditions, TextCondition};
    use crate::hint::denoiser::DenoiserConfig;
    use crate::nn::module::{named_params, Ctx};
    use crate::tensor::{SeededRng, Tensor};
    use std::sync::Arc;

    /// Four rows: partner counts 1, 2, 0, 1 at shifted slots; rows 0 and 1 share a
    /// caption, row 2 has its own, row 3 has its text dropped.
    fn batch(max_partners: usize) -> WindowConditions {
        let mut rng = SeededRng::new(4);
        let caption = |rng: &mut SeededRng| {
            Arc::new(TextCondition {
                words: Tensor::from_vec(rng.normal_vec(3 * TEXT_DIM), &[3, TEXT_DIM]),
                sentence: rng.normal_vec(TEXT_DIM),
            })
        };
        let (shared, own) = (caption(&mut rng), caption(&mut rng));
        let rows: Vec<PersonConditions> = [
            (1, &shared, false),
            (2, &shared, false),
            (0, &own, false),
            (1, &own, true),
        ]
        .into_iter()
        .enumerate()
        .map(|(i, (n, text, dropped))| PersonConditions {
            history: rng.normal_vec(H * D),
            partners: (0..n)
                .map(|_| {
                    let mut r = [0.0; 9];
                    r.iter_mut().for_each(|x| *x = rng.normal());
                    (rng.normal_vec(H * D), r)
                })
                .collect(),
            text: text.clone(),
            text_dropped: dropped,
            seq_index: i,
            total_frames: 120,
        })
        .collect();
        WindowConditions::build(&rows, max_partners, Some(&mut SeededRng::new(9)))
    }

    /// x̂₀ and every parameter's gradient of `sum(x̂₀²)` with the memories in `layout`.
    fn run(m: &Denoiser, c: &WindowConditions, layout: MemoryLayout) -> (Vec<f32>, Vec<Vec<f32>>) {
        let t = [0, 3, 7, 9];
        let x_t = Var::constant(Tensor::randn(&[4, m.config.latent_dim], 2));
        let cond = m.condition(&t, c);
        let mem = m.memories_with(c, layout);
        let inputs: Vec<_> = m
            .blocks
            .iter()
            .map(|blk| (blk.modulations(&cond), blk.memory_kv(&mem)))
            .collect();
        let x = m.tokens(&x_t, c);
        let out = m.run(
            &Ctx::eval(),
            x,
            inputs.iter().map(|(a, kv)| (a.clone(), kv)),
            &mem,
        );
        let grads = out.square().sum().backward();
        let g = named_params(m, "")
            .iter()
            .map(|(_, p)| grads.get(p).map_or(vec![], |g| g.data().to_vec()))
            .collect();
        (out.value().data().to_vec(), g)
    }

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = a.iter().fold(1e-3f32, |s, x| s.max(x.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-5 * scale,
                "{what}[{i}]: {x} against {y}"
            );
        }
    }

    #[test]
    fn compact_memories_give_the_padded_layouts_outputs_and_gradients() {
        let mut cfg = DenoiserConfig::preset("tiny", 8).unwrap();
        cfg.max_partners = 3;
        let m = Denoiser::new(cfg, 1);
        // Gates start at zero, which would hide the memories: randomise every weight.
        let mut rng = SeededRng::new(5);
        for (_, p) in named_params(&m, "") {
            p.update(|t| {
                t.data_mut()
                    .iter_mut()
                    .for_each(|x| *x += 0.2 * rng.normal())
            });
        }
        let c = batch(cfg.max_partners);
        let mem = m.memories_with(&c, MemoryLayout::Compact);
        // 2 partners at most: 2·H keys instead of 3·H; three distinct captions of four rows.
        assert_eq!(
            mem.partners.as_ref().unwrap().0.shape(),
            &[4, 2 * H, cfg.hidden]
        );
        assert_eq!(mem.text_rows, Some(vec![0, 0, 1, 2]));
        let (y, g) = run(&m, &c, MemoryLayout::Compact);
        let (y_ref, g_ref) = run(&m, &c, MemoryLayout::Padded);
        close(&y, &y_ref, "x̂₀");
        let names = named_params(&m, "");
        for ((a, b), (name, _)) in g.iter().zip(&g_ref).zip(&names) {
            assert!(!b.is_empty(), "{name}: no gradient");
            close(a, b, name);
        }
        // The partner and text paths really are in the graph: their gradients are not zero.
        for key in ["partner_in.weight", "partner_slots.pe", "text_in.weight"] {
            let i = names.iter().position(|(n, _)| n == key).expect(key);
            assert!(g[i].iter().any(|&x| x != 0.0), "{key}: zero gradient");
        }
    }

    #[test]
    fn occupied_slots_keep_order_and_pad_to_the_widest_row() {
        // Two rows of 3 slots × H: row 0 has its partner in slot 1, row 1 in slots 0 and 2.
        let ph = 3 * H;
        let mut mask = vec![true; 2 * ph];
        (H..2 * H).for_each(|k| mask[k] = false);
        (0..H)
            .chain(2 * H..3 * H)
            .for_each(|k| mask[ph + k] = false);
        let occ = occupied_slots(&mask, 2, ph);
        assert_eq!(occ.width, 2 * H);
        let row0: Vec<usize> = (H..2 * H).chain(0..H).collect();
        let row1: Vec<usize> = (0..H).chain(2 * H..3 * H).collect();
        assert_eq!(occ.slots, [row0, row1].concat());
        let m0: Vec<bool> = (0..2 * H).map(|k| k >= H).collect();
        assert_eq!(occ.mask, [m0, vec![false; 2 * H]].concat());
        // No partner anywhere: one empty slot per row.
        let none = occupied_slots(&vec![true; 2 * ph], 2, ph);
        assert_eq!((none.width, none.mask), (1, vec![true, true]));
    }

    #[test]
    fn distinct_rows_group_equal_captions_only() {
        let mut text = vec![0.0f32; 4 * 6];
        text[..6].copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        text[12..18].copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        text[18..24].copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let mut mask = vec![false; 4 * 2];
        mask[7] = true; // row 3 masks its second token: not the same as rows 0 and 2
        let (firsts, group) = distinct_rows(&text, &mask, 4);
        assert_eq!(firsts, vec![0, 1, 3]);
        assert_eq!(group, vec![0, 1, 0, 2]);
        // -0.0 and 0.0 differ in bits, so they are kept apart (no false sharing).
        let (firsts, _) = distinct_rows(&[0.0, -0.0], &[false, false], 2);
        assert_eq!(firsts, vec![0, 1]);
    }
}
