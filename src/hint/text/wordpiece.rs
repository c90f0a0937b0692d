//! BERT uncased WordPiece: text to token ids, exactly as all-MiniLM-L6-v2 was trained.
//!
//! The pipeline has four stages, each a function below so it can be read and tested alone:
//!
//! 1. [`normalize`]: remove control characters (and U+0000, U+FFFD), turn every whitespace
//!    character into a space, put spaces around CJK ideographs, lowercase, decompose (NFD)
//!    and drop the non-spacing marks (Unicode category Mn), which is how "Café" becomes "cafe".
//! 2. [`pre_tokenize`]: split on whitespace and isolate every punctuation character, using
//!    BERT's definition of punctuation: every ASCII character that is not a letter, digit or
//!    space (so `$`, `+`, `^` and `` ` `` count), plus every Unicode category P* character.
//! 3. [`WordPiece::word_pieces`]: greedy longest-match-first pieces, later pieces carrying the
//!    `##` prefix; a word with a part that matches nothing, or longer than 100 characters,
//!    becomes one `[UNK]`.
//! 4. [`WordPiece::encode`]: `[CLS] pieces… [SEP]`, truncated to [`MAX_TOKENS`] tokens in all.
//!
//! Definitions this crate makes (and tests):
//! - Empty or all-whitespace text encodes to `[CLS] [SEP]` (two tokens); the encoder handles it.
//! - Special-token spellings inside the text (`"[MASK]"`) are plain text here: they become
//!   `[`, `mask`, `]`. User captions can therefore never inject control tokens.
//! - Emoji and other symbols missing from the vocabulary turn their whole word into `[UNK]`.
//!
//! Checked against the Hugging Face `tokenizers` library (which all-MiniLM-L6-v2 ships for, and
//! which produced the reference fixtures) on every code point of U+0000–U+31FFF and
//! U+E0000–U+10FFFF: the two agree except on about 700 rare code points whose Unicode category
//! is newer than that library's tables (our tables, from `unicode-properties`, are more recent)
//! and on U+2B820–U+2B91F, which that library's CJK range misses by a typo (we follow BERT's
//! original definition). `tests/text_tokenizer.rs` checks 217 texts against it.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use unicode_normalization::UnicodeNormalization;
use unicode_properties::{GeneralCategory, GeneralCategoryGroup, UnicodeGeneralCategory};

use super::TextError;

/// Longest sequence the encoder sees, `[CLS]` and `[SEP]` included (sentence-transformers'
/// `max_seq_length` for all-MiniLM-L6-v2).
pub const MAX_TOKENS: usize = 256;

/// Words longer than this many characters become `[UNK]` without being split (BERT's rule).
pub const MAX_WORD_CHARS: usize = 100;

/// Set once the first truncation warning has been printed, so long corpora do not flood stderr.
static TRUNCATION_WARNED: AtomicBool = AtomicBool::new(false);

/// The token ids of one text, `[CLS]` first and `[SEP]` last.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Encoding {
    /// Vocabulary ids, length L (2 ≤ L ≤ [`MAX_TOKENS`]).
    pub ids: Vec<u32>,
    /// True when the text had more word pieces than fit and the tail was dropped.
    pub truncated: bool,
}

/// A WordPiece vocabulary and the ids of its special tokens.
pub struct WordPiece {
    ids: HashMap<String, u32>,
    tokens: Vec<String>,
    unk: u32,
    cls: u32,
    sep: u32,
    pad: u32,
}

impl WordPiece {
    /// Reads `vocab.txt` (one token per line; the line number is the id).
    pub fn from_vocab_file(path: &Path) -> Result<WordPiece, TextError> {
        let bytes =
            std::fs::read(path).map_err(|e| TextError::io(path, "read the vocabulary", e))?;
        let text = String::from_utf8(bytes).map_err(|e| {
            TextError::Format(format!(
                "{}: the vocabulary is not UTF-8 (first bad byte at offset {})",
                path.display(),
                e.utf8_error().valid_up_to()
            ))
        })?;
        WordPiece::from_vocab_str(&text, &path.display().to_string())
    }

    /// Builds the vocabulary from the text of a `vocab.txt`; `origin` names it in errors.
    pub fn from_vocab_str(text: &str, origin: &str) -> Result<WordPiece, TextError> {
        let mut ids = HashMap::new();
        let mut tokens = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let id = u32::try_from(i)
                .map_err(|_| TextError::Format(format!("{origin}: too many lines")))?;
            // A repeated line keeps its first id; the shipped vocabulary has no repeats.
            ids.entry(line.to_string()).or_insert(id);
            tokens.push(line.to_string());
        }
        let special = |name: &str| {
            ids.get(name).copied().ok_or_else(|| {
                TextError::Format(format!(
                    "{origin}: the vocabulary has no {name} token ({} lines read); is this a BERT vocab.txt?",
                    tokens.len()
                ))
            })
        };
        let (unk, cls, sep, pad) = (
            special("[UNK]")?,
            special("[CLS]")?,
            special("[SEP]")?,
            special("[PAD]")?,
        );
        Ok(WordPiece {
            ids,
            tokens,
            unk,
            cls,
            sep,
            pad,
        })
    }

    /// Number of entries (30522 for all-MiniLM-L6-v2).
    pub fn vocab_size(&self) -> usize {
        self.tokens.len()
    }

    /// The id of `[UNK]`.
    pub fn unk_id(&self) -> u32 {
        self.unk
    }

    /// The id of `[CLS]`.
    pub fn cls_id(&self) -> u32 {
        self.cls
    }

    /// The id of `[SEP]`.
    pub fn sep_id(&self) -> u32 {
        self.sep
    }

    /// The id of `[PAD]` (never produced by [`WordPiece::encode`]; batches mask padding instead).
    pub fn pad_id(&self) -> u32 {
        self.pad
    }

    /// The token spelled by `id`, or `None` outside the vocabulary.
    pub fn token(&self, id: u32) -> Option<&str> {
        self.tokens.get(id as usize).map(String::as_str)
    }

    /// The id of `token`, if it is in the vocabulary.
    pub fn id(&self, token: &str) -> Option<u32> {
        self.ids.get(token).copied()
    }

    /// Appends the word pieces of one pre-tokenized `word` to `out`.
    ///
    /// Greedy longest-match-first: from the current position take the longest vocabulary entry
    /// (with `##` in front unless at the word's start), then continue after it. If some position
    /// matches nothing, the whole word is one `[UNK]` (pieces already found are discarded).
    pub fn word_pieces(&self, word: &str, out: &mut Vec<u32>) {
        if word.chars().count() > MAX_WORD_CHARS {
            out.push(self.unk);
            return;
        }
        let first = out.len();
        // Char-boundary byte offsets, so candidate pieces are cut between characters.
        let bounds: Vec<usize> = word
            .char_indices()
            .map(|(i, _)| i)
            .chain(std::iter::once(word.len()))
            .collect();
        let mut candidate = String::with_capacity(word.len() + 2);
        let mut start = 0;
        while start + 1 < bounds.len() {
            let mut found = None;
            for end in (start + 1..bounds.len()).rev() {
                candidate.clear();
                if start > 0 {
                    candidate.push_str("##");
                }
                candidate.push_str(&word[bounds[start]..bounds[end]]);
                if let Some(&id) = self.ids.get(candidate.as_str()) {
                    found = Some((id, end));
                    break;
                }
            }
            match found {
                Some((id, end)) => {
                    out.push(id);
                    start = end;
                }
                None => {
                    out.truncate(first);
                    out.push(self.unk);
                    return;
                }
            }
        }
    }

    /// Token ids of `text`: `[CLS]`, the word pieces, `[SEP]`, at most [`MAX_TOKENS`] in all.
    ///
    /// Over-long text keeps its first `MAX_TOKENS - 2` pieces (then `[SEP]`); the first time
    /// that happens in a process a warning goes to stderr.
    pub fn encode(&self, text: &str) -> Encoding {
        let normalized = normalize(text);
        let mut ids = vec![self.cls];
        for word in pre_tokenize(&normalized) {
            self.word_pieces(word, &mut ids);
        }
        let truncated = ids.len() > MAX_TOKENS - 1;
        if truncated {
            ids.truncate(MAX_TOKENS - 1);
            if !TRUNCATION_WARNED.swap(true, Ordering::Relaxed) {
                let preview: String = text.chars().take(60).collect();
                eprintln!(
                    "warning: text longer than {MAX_TOKENS} tokens was truncated (\"{preview}…\"); \
                     later over-long texts are truncated without a warning"
                );
            }
        }
        ids.push(self.sep);
        Encoding { ids, truncated }
    }

    /// The spelled tokens of an encoding (for display).
    pub fn tokens_of(&self, ids: &[u32]) -> Vec<&str> {
        ids.iter()
            .map(|&id| self.token(id).unwrap_or("<?>"))
            .collect()
    }
}

/// Whether `c` is a CJK ideograph that BERT splits out as a word of its own.
///
/// These are the CJK Unified Ideographs blocks and their extensions A–E plus the two
/// compatibility blocks; Japanese kana and Korean Hangul are not included (BERT writes
/// those with spaces already).
pub fn is_cjk_ideograph(c: char) -> bool {
    matches!(
        c as u32,
        0x4E00..=0x9FFF
            | 0x3400..=0x4DBF
            | 0x20000..=0x2A6DF
            | 0x2A700..=0x2B73F
            | 0x2B740..=0x2B81F
            | 0x2B820..=0x2CEAF
            | 0xF900..=0xFAFF
            | 0x2F800..=0x2FA1F
    )
}

/// Whitespace for BERT: tab, newline, carriage return and everything Rust calls whitespace.
pub fn is_whitespace(c: char) -> bool {
    matches!(c, '\t' | '\n' | '\r') || c.is_whitespace()
}

/// Control characters BERT deletes: categories Cc, Cf and Co, except tab/newline/CR (which
/// are whitespace).
///
/// Unassigned code points (Cn) are kept, as the Hugging Face tokenizer that all-MiniLM-L6-v2
/// ships with keeps them: they end up inside an `[UNK]` word rather than silently vanishing.
pub fn is_control(c: char) -> bool {
    if matches!(c, '\t' | '\n' | '\r') {
        return false;
    }
    matches!(
        c.general_category(),
        GeneralCategory::Control | GeneralCategory::Format | GeneralCategory::PrivateUse
    )
}

/// BERT's punctuation: any ASCII character that is not a letter, digit or whitespace
/// (33–47, 58–64, 91–96, 123–126), and any character of Unicode category P*.
pub fn is_punctuation(c: char) -> bool {
    c.is_ascii_punctuation() || c.general_category_group() == GeneralCategoryGroup::Punctuation
}

/// Stage 1: clean, space out CJK ideographs, lowercase, strip accents (NFD minus Mn).
pub fn normalize(text: &str) -> String {
    let mut cleaned = String::with_capacity(text.len());
    for c in text.chars() {
        if c == '\0' || c == '\u{FFFD}' || is_control(c) {
            continue;
        }
        if is_whitespace(c) {
            cleaned.push(' ');
        } else if is_cjk_ideograph(c) {
            cleaned.push(' ');
            cleaned.push(c);
            cleaned.push(' ');
        } else {
            cleaned.push(c);
        }
    }
    let lowered = cleaned.to_lowercase();
    lowered
        .nfd()
        .filter(|&c| c.general_category() != GeneralCategory::NonspacingMark)
        .collect()
}

/// Stage 2: words of normalized text; whitespace separates, punctuation stands alone.
pub fn pre_tokenize(normalized: &str) -> Vec<&str> {
    let mut words = Vec::new();
    let mut start: Option<usize> = None;
    for (i, c) in normalized.char_indices() {
        if is_whitespace(c) || is_punctuation(c) {
            if let Some(s) = start.take() {
                words.push(&normalized[s..i]);
            }
            if !is_whitespace(c) {
                words.push(&normalized[i..i + c.len_utf8()]);
            }
        } else if start.is_none() {
            start = Some(i);
        }
    }
    if let Some(s) = start {
        words.push(&normalized[s..]);
    }
    words
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> WordPiece {
        let vocab = "[PAD]\n[UNK]\n[CLS]\n[SEP]\nun\n##aff\n##able\nhug\n##s\n.\n,\na\n!\ncafe\n";
        WordPiece::from_vocab_str(vocab, "tiny").unwrap()
    }

    #[test]
    fn greedy_longest_match_with_continuation_pieces() {
        let wp = tiny();
        let mut out = Vec::new();
        wp.word_pieces("unaffable", &mut out);
        assert_eq!(wp.tokens_of(&out), ["un", "##aff", "##able"]);
        out.clear();
        wp.word_pieces("hugs", &mut out);
        assert_eq!(wp.tokens_of(&out), ["hug", "##s"]);
        out.clear();
        // "unx": "un" matches but "##x" does not, so the whole word is one [UNK].
        wp.word_pieces("unx", &mut out);
        assert_eq!(out, [wp.unk_id()]);
    }

    #[test]
    fn normalization_and_splitting() {
        assert_eq!(normalize("Café\tNAÏVE\u{0007}x"), "cafe naivex");
        assert_eq!(pre_tokenize("a,b  c!"), ["a", ",", "b", "c", "!"]);
        assert_eq!(pre_tokenize("  "), Vec::<&str>::new());
        assert_eq!(normalize("中文"), " 中  文 ");
        assert!(is_punctuation('$') && is_punctuation('¿') && !is_punctuation('°'));
    }

    #[test]
    fn empty_text_is_cls_sep() {
        let wp = tiny();
        let e = wp.encode("");
        assert_eq!(e.ids, [wp.cls_id(), wp.sep_id()]);
        assert!(!e.truncated);
        assert_eq!(wp.encode(" \n\u{200B} ").ids, e.ids);
    }

    #[test]
    fn truncates_to_max_tokens() {
        let wp = tiny();
        let long = "a ".repeat(400);
        let e = wp.encode(&long);
        assert!(e.truncated);
        assert_eq!(e.ids.len(), MAX_TOKENS);
        assert_eq!(e.ids[0], wp.cls_id());
        assert_eq!(*e.ids.last().unwrap(), wp.sep_id());
        let exact = "a ".repeat(MAX_TOKENS - 2);
        let e = wp.encode(&exact);
        assert!(!e.truncated);
        assert_eq!(e.ids.len(), MAX_TOKENS);
    }

    #[test]
    fn vocabulary_without_specials_is_an_error() {
        let err = WordPiece::from_vocab_str("a\nb\n", "v.txt").err().unwrap();
        assert!(err.to_string().contains("v.txt") && err.to_string().contains("[UNK]"));
    }
}
