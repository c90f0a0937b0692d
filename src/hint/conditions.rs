//! The Hierarchical Motion Conditions of the interaction-aware denoiser (paper §3.3,
//! Fig. 3c, App. B.1), gathered for a batch of (window, target person) rows.
//!
//! Local conditions (inside the window):
//! 1. the target person A's own history `h_A^{1:H}` (normalised, A's canonical frame);
//! 2. the step index e_s of each token inside the window;
//! 3. the partners' histories moved into A's frame, `h_{B→A}^{1:H}` (Eq. 6), with the
//!    relative transform (R^{A←B} as 6D, T^{A←B}) of Eq. 4;
//! 4. the word-level text tokens `E_word = [e_1 … e_L]`.
//!
//! Global conditions (across windows):
//! 5. the window's sequence index t and the text segment's total frame count T_N (AdaLN);
//! 6. the compositional-command embedding `e` (one sentence token).
//!
//! [`ConditionSwitches`] turns each of the six off (Table 2's ablations). With N ≥ 2
//! persons (§3.5, App. A) the partner condition is the concatenation of all partners'
//! transformed histories, H tokens each, zero-padded to `max_partners · H` tokens with a
//! key-padding mask; in training the partners are placed at a random slot offset, so the
//! model never learns that partner 1 always sits in slot 0 and runs unchanged for 3 or 4
//! persons.
//!
//! Layouts of [`WindowConditions`] (B rows = windows × persons, D = 262, P = max partners,
//! L = longest text of the batch incl. the command token, E = 384):
//! `history [B, H, D]`, `partners [B, P·H, D]`, `relative [B, P·H, 9]` (each partner's
//! 9 numbers repeated on its H tokens), `partner_mask [B·P·H]` (true = empty slot),
//! `text [B, L, E]` (`[word tokens ; command token]`), `text_mask [B·L]`,
//! `seq_index [B]`, `total_frames [B]`.

use crate::hint::canonical::H;
use crate::hint::features::D;
use crate::hint::text::EncodedText;
use crate::tensor::{SeededRng, Tensor};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Width of the MiniLM text states.
pub const TEXT_DIM: usize = 384;

/// Which of the six hierarchical conditions the denoiser uses (all on by default).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConditionSwitches {
    /// Local 1: the target person's own history tokens.
    pub history: bool,
    /// Local 2: the step-index embedding e_s of the tokens inside the window.
    pub step_index: bool,
    /// Local 3: interaction cross-attention to the partners' histories and relative transforms.
    pub partners: bool,
    /// Local 4: word-level text tokens.
    pub words: bool,
    /// Global 5: sequence index and total frame count T_N through AdaLN.
    pub position: bool,
    /// Global 6: the compositional-command (sentence) token.
    pub command: bool,
}

impl Default for ConditionSwitches {
    fn default() -> Self {
        ConditionSwitches {
            history: true,
            step_index: true,
            partners: true,
            words: true,
            position: true,
            command: true,
        }
    }
}

impl ConditionSwitches {
    /// Parses a comma-separated list of conditions to switch off
    /// (`history,step,partners,words,position,command`; empty = none).
    pub fn without(list: &str) -> Result<ConditionSwitches, String> {
        let mut s = ConditionSwitches::default();
        for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            match name {
                "history" => s.history = false,
                "step" | "step_index" => s.step_index = false,
                "partners" | "relative" => s.partners = false,
                "words" => s.words = false,
                "position" => s.position = false,
                "command" => s.command = false,
                other => {
                    return Err(format!(
                        "--without {other:?}: expected history, step, partners, words, position or command"
                    ))
                }
            }
        }
        if !s.words && !s.command {
            return Err("--without words,command leaves the text cross-attention empty".into());
        }
        Ok(s)
    }
}

/// One caption's text condition: word tokens `[L, 384]` and the sentence embedding.
#[derive(Clone, Debug)]
pub struct TextCondition {
    /// `[L, 384]` MiniLM token states (L ≥ 1).
    pub words: Tensor,
    /// The 384-d sentence embedding (the compositional command).
    pub sentence: Vec<f32>,
}

impl TextCondition {
    /// From the text encoder's output.
    pub fn from_encoded(e: &EncodedText) -> TextCondition {
        TextCondition {
            words: e.tokens.clone(),
            sentence: e.sentence.data().to_vec(),
        }
    }

    /// A condition with `l` zero tokens: what classifier-free guidance feeds for the
    /// unconditional branch (DART sets the dropped text to the zero vector).
    pub fn empty(l: usize) -> TextCondition {
        TextCondition {
            words: Tensor::zeros(&[l.max(1), TEXT_DIM]),
            sentence: vec![0.0; TEXT_DIM],
        }
    }

    /// Number of word tokens.
    pub fn len(&self) -> usize {
        self.words.shape()[0]
    }

    /// Whether there is no word token (never for a valid condition).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The conditions of one (window, target person) row, de-batched.
#[derive(Clone, Debug)]
pub struct PersonConditions {
    /// `[H, D]` normalised history in the person's own frame.
    pub history: Vec<f32>,
    /// Each partner's `[H, D]` normalised history in this person's frame and the 9
    /// numbers of (R^{A←B}, T^{A←B}).
    pub partners: Vec<(Vec<f32>, [f32; 9])>,
    /// The text segment's condition.
    pub text: Arc<TextCondition>,
    /// Classifier-free-guidance drop: the text is replaced by zeros.
    pub text_dropped: bool,
    /// Index of this window inside its text segment.
    pub seq_index: usize,
    /// T_N: total frames of the text segment.
    pub total_frames: usize,
}

/// Batched conditions (layouts in the module docs).
#[derive(Clone, Debug)]
pub struct WindowConditions {
    /// `[B, H, D]`.
    pub history: Tensor,
    /// `[B, P·H, D]`.
    pub partners: Tensor,
    /// `[B, P·H, 9]`.
    pub relative: Tensor,
    /// `[B·P·H]`, true = empty slot.
    pub partner_mask: Vec<bool>,
    /// `[B, L, 384]`.
    pub text: Tensor,
    /// `[B·L]`, true = padding.
    pub text_mask: Vec<bool>,
    /// `[B]`.
    pub seq_index: Vec<usize>,
    /// `[B]`.
    pub total_frames: Vec<usize>,
}

impl WindowConditions {
    /// Batches rows. Partner j of a row goes to slot `(offset + j)` where `offset` is 0,
    /// or drawn uniformly from the free offsets when `shift` is given (training).
    /// Panics (a programming error) when a row has more than `max_partners` partners.
    pub fn build(
        rows: &[PersonConditions],
        max_partners: usize,
        mut shift: Option<&mut SeededRng>,
    ) -> WindowConditions {
        let b = rows.len();
        let ph = max_partners * H;
        let l = rows.iter().map(|r| r.text.len() + 1).max().unwrap_or(1);
        let mut history = Vec::with_capacity(b * H * D);
        let mut partners = vec![0.0; b * ph * D];
        let mut relative = vec![0.0; b * ph * 9];
        let mut partner_mask = vec![true; b * ph];
        let mut text = vec![0.0; b * l * TEXT_DIM];
        let mut text_mask = vec![true; b * l];
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r.history.len(), H * D, "WindowConditions: history length");
            assert!(
                r.partners.len() <= max_partners,
                "WindowConditions: {} partners but max_partners = {max_partners}",
                r.partners.len()
            );
            history.extend_from_slice(&r.history);
            let free = max_partners - r.partners.len();
            let offset = match shift.as_deref_mut() {
                Some(rng) if free > 0 => rng.below(free + 1),
                _ => 0,
            };
            for (j, (hist, rel)) in r.partners.iter().enumerate() {
                assert_eq!(
                    hist.len(),
                    H * D,
                    "WindowConditions: partner history length"
                );
                for h in 0..H {
                    let slot = (offset + j) * H + h;
                    let row = i * ph + slot;
                    partners[row * D..(row + 1) * D].copy_from_slice(&hist[h * D..(h + 1) * D]);
                    relative[row * 9..(row + 1) * 9].copy_from_slice(rel);
                    partner_mask[row] = false;
                }
            }
            // [word tokens ; command token]: the command token sits right after the words.
            let lw = r.text.len();
            if !r.text_dropped {
                let dst = &mut text[i * l * TEXT_DIM..];
                dst[..lw * TEXT_DIM].copy_from_slice(r.text.words.data());
                dst[lw * TEXT_DIM..(lw + 1) * TEXT_DIM].copy_from_slice(&r.text.sentence);
            }
            for k in 0..=lw {
                text_mask[i * l + k] = false;
            }
        }
        WindowConditions {
            history: Tensor::from_vec(history, &[b, H, D]),
            partners: Tensor::from_vec(partners, &[b, ph, D]),
            relative: Tensor::from_vec(relative, &[b, ph, 9]),
            partner_mask,
            text: Tensor::from_vec(text, &[b, l, TEXT_DIM]),
            text_mask,
            seq_index: rows.iter().map(|r| r.seq_index).collect(),
            total_frames: rows.iter().map(|r| r.total_frames).collect(),
        }
    }

    /// Number of rows B.
    pub fn rows(&self) -> usize {
        self.seq_index.len()
    }

    /// Longest text L (words + command token).
    pub fn text_len(&self) -> usize {
        self.text.shape()[1]
    }

    /// These rows with the text zeroed: the unconditional branch of classifier-free
    /// guidance on its own (the second half of [`WindowConditions::with_unconditional`]).
    pub fn unconditional(&self) -> WindowConditions {
        let mut text = self.text.clone();
        text.data_mut().fill(0.0);
        WindowConditions {
            text,
            ..self.clone()
        }
    }

    /// These rows twice: first as they are, then with the text zeroed (the
    /// unconditional branch of classifier-free guidance, batched in one pass).
    pub fn with_unconditional(&self) -> WindowConditions {
        let cat = |t: &Tensor, zero: bool| {
            let mut v = t.data().to_vec();
            if zero {
                v.extend(std::iter::repeat_n(0.0, t.numel()));
            } else {
                v.extend_from_slice(t.data());
            }
            let mut s = t.shape().to_vec();
            s[0] *= 2;
            Tensor::from_vec(v, &s)
        };
        let twice = |m: &[bool]| [m, m].concat();
        WindowConditions {
            history: cat(&self.history, false),
            partners: cat(&self.partners, false),
            relative: cat(&self.relative, false),
            partner_mask: twice(&self.partner_mask),
            text: cat(&self.text, true),
            text_mask: twice(&self.text_mask),
            seq_index: twice_usize(&self.seq_index),
            total_frames: twice_usize(&self.total_frames),
        }
    }
}

fn twice_usize(v: &[usize]) -> Vec<usize> {
    [v, v].concat()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(partners: usize, l: usize, seed: u64) -> PersonConditions {
        let mut rng = SeededRng::new(seed);
        PersonConditions {
            history: rng.normal_vec(H * D),
            partners: (0..partners)
                .map(|k| (rng.normal_vec(H * D), [k as f32 + 1.0; 9]))
                .collect(),
            text: Arc::new(TextCondition {
                words: Tensor::from_vec(rng.normal_vec(l * TEXT_DIM), &[l, TEXT_DIM]),
                sentence: rng.normal_vec(TEXT_DIM),
            }),
            text_dropped: false,
            seq_index: 3,
            total_frames: 120,
        }
    }

    #[test]
    fn partners_are_padded_masked_and_shifted() {
        let rows = vec![row(1, 2, 1), row(2, 5, 2)];
        let c = WindowConditions::build(&rows, 3, None);
        assert_eq!(c.partners.shape(), &[2, 3 * H, D]);
        assert_eq!(c.text.shape(), &[2, 6, TEXT_DIM]);
        // Row 0: one partner at slot 0, two empty slots.
        assert!(c.partner_mask[..H].iter().all(|m| !m));
        assert!(c.partner_mask[H..3 * H].iter().all(|&m| m));
        assert_eq!(&c.partners.data()[..D], &rows[0].partners[0].0[..D]);
        // Row 0's text: 2 words + command, then padding.
        assert_eq!(&c.text_mask[..6], &[false, false, false, true, true, true]);
        let cmd = &c.text.data()[2 * TEXT_DIM..3 * TEXT_DIM];
        assert_eq!(cmd, &rows[0].text.sentence[..]);
        // With shifting, the single partner lands in every slot over many draws.
        let mut rng = SeededRng::new(9);
        let mut seen = [false; 3];
        for _ in 0..50 {
            let c = WindowConditions::build(&rows[..1], 3, Some(&mut rng));
            let slot = (0..3).find(|&s| !c.partner_mask[s * H]).unwrap();
            assert_eq!(c.relative.data()[slot * H * 9], 1.0);
            seen[slot] = true;
        }
        assert_eq!(seen, [true; 3]);
    }

    #[test]
    fn unconditional_copy_zeroes_only_the_text() {
        let c = WindowConditions::build(&[row(1, 3, 4)], 1, None);
        let alone = c.unconditional();
        assert!(alone.text.data().iter().all(|&x| x == 0.0));
        assert_eq!(alone.history, c.history);
        assert_eq!(alone.text_mask, c.text_mask);
        let u = c.with_unconditional();
        assert_eq!(u.rows(), 2);
        let n = c.history.numel();
        assert_eq!(&u.history.data()[n..], c.history.data());
        let t = c.text.numel();
        assert!(u.text.data()[t..].iter().all(|&x| x == 0.0));
        assert_eq!(&u.text.data()[..t], c.text.data());
    }

    #[test]
    fn switches_parse() {
        let s = ConditionSwitches::without("words, position").unwrap();
        assert!(!s.words && !s.position && s.command && s.history);
        assert!(ConditionSwitches::without("bogus").is_err());
        assert!(ConditionSwitches::without("words,command").is_err());
        assert_eq!(
            ConditionSwitches::without("").unwrap(),
            ConditionSwitches::default()
        );
    }
}
