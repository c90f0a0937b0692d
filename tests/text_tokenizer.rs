//! The WordPiece tokenizer on the real vocabulary: parity with the Hugging Face tokenizer and
//! the bad inputs captions can contain.
//!
//! `tests/fixtures/minilm-reference-tokenizer.json` holds token ids computed by the Hugging Face
//! `tokenizers` library (0.23.3) from the model's own `tokenizer.json` (padding off, truncation
//! at 256): hand-picked bad inputs plus random texts over ASCII, punctuation, accents, CJK,
//! emoji, control and whitespace characters.

use std::path::PathBuf;
use std::sync::OnceLock;

use hint::hint::text::fetch;
use hint::hint::text::wordpiece::{normalize, MAX_TOKENS};
use hint::hint::text::WordPiece;
use hint::tensor::SeededRng;
use serde_json::Value;

fn vocab() -> &'static WordPiece {
    static WP: OnceLock<WordPiece> = OnceLock::new();
    WP.get_or_init(|| {
        let files = fetch::locate(None, true)
            .unwrap_or_else(|e| panic!("the tokenizer tests need the model's vocab.txt: {e}"));
        WordPiece::from_vocab_file(&files.vocab).unwrap_or_else(|e| panic!("{e}"))
    })
}

fn ids_of(wp: &WordPiece, text: &str) -> Vec<u32> {
    wp.encode(text).ids
}

#[test]
fn matches_the_hugging_face_tokenizer() {
    let wp = vocab();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/minilm-reference-tokenizer.json");
    let fx: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let cases = fx["cases"].as_array().unwrap();
    assert!(cases.len() > 200);
    let mut wrong = Vec::new();
    for case in cases {
        let text = case["text"].as_str().unwrap();
        let want: Vec<u32> = case["token_ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let got = ids_of(wp, text);
        if got != want {
            wrong.push(format!("{text:?}: {got:?} vs {want:?}"));
        }
    }
    assert!(
        wrong.is_empty(),
        "{} of {} cases differ:\n{}",
        wrong.len(),
        cases.len(),
        wrong.join("\n")
    );
}

#[test]
fn special_ids_and_the_empty_caption() {
    let wp = vocab();
    assert_eq!(
        (wp.pad_id(), wp.unk_id(), wp.cls_id(), wp.sep_id()),
        (0, 100, 101, 102)
    );
    assert_eq!(wp.vocab_size(), 30522);
    // Empty (or only whitespace / control characters) is defined as [CLS] [SEP].
    for empty in ["", "   ", "\u{0007}\u{200B}\t\n"] {
        assert_eq!(ids_of(wp, empty), [101, 102], "{empty:?}");
    }
}

#[test]
fn special_token_spellings_are_plain_text() {
    // Unlike the Hugging Face tokenizer, which turns "[CLS]" typed in a caption into the
    // control token, captions here can never inject special tokens.
    let wp = vocab();
    let ids = ids_of(wp, "[MASK] [CLS]");
    assert_eq!(
        wp.tokens_of(&ids),
        ["[CLS]", "[", "mask", "]", "[", "cl", "##s", "]", "[SEP]"]
    );
}

#[test]
fn emoji_and_unknown_symbols_become_unk() {
    let wp = vocab();
    let ids = ids_of(wp, "they hug 🤗");
    assert_eq!(
        wp.tokens_of(&ids),
        ["[CLS]", "they", "hug", "[UNK]", "[SEP]"]
    );
    // An emoji glued to a word makes the whole word unknown, as in BERT.
    let ids = ids_of(wp, "wave👋");
    assert_eq!(wp.tokens_of(&ids), ["[CLS]", "[UNK]", "[SEP]"]);
}

#[test]
fn control_characters_are_removed_and_whitespace_separates() {
    let wp = vocab();
    assert_eq!(
        ids_of(wp, "sh\u{0000}ake\u{200B} hands"),
        ids_of(wp, "shake hands")
    );
    assert_eq!(ids_of(wp, "shake\thands\r\n"), ids_of(wp, "shake hands"));
    assert_eq!(normalize("A\u{00A0}B\u{3000}C"), "a b c");
}

#[test]
fn overlong_text_is_truncated_to_256_tokens() {
    let wp = vocab();
    let long = "the person walks forward and waves ".repeat(60);
    let e = wp.encode(&long);
    assert!(e.truncated);
    assert_eq!(e.ids.len(), MAX_TOKENS);
    assert_eq!((e.ids[0], e.ids[MAX_TOKENS - 1]), (101, 102));
    // The kept pieces are the first ones, in order.
    let short = wp.encode("the person walks forward and waves the");
    assert_eq!(
        &e.ids[..short.ids.len() - 1],
        &short.ids[..short.ids.len() - 1]
    );
    // A 101-character word is one [UNK]; 100 characters are still split into pieces.
    assert_eq!(ids_of(wp, &"x".repeat(101)), [101, 100, 102]);
    assert_ne!(ids_of(wp, &"x".repeat(100)), [101, 100, 102]);
}

#[test]
fn random_unicode_never_panics_and_keeps_the_frame() {
    let wp = vocab();
    let mut rng = SeededRng::new(17);
    for case in 0..3000 {
        let len = rng.below(40);
        let text: String = (0..len)
            .filter_map(|_| {
                // Mostly low planes (where scripts live), some anywhere in Unicode.
                let cp = if rng.below(4) == 0 {
                    rng.below(0x110000)
                } else {
                    rng.below(0x3000)
                };
                char::from_u32(cp as u32)
            })
            .collect();
        let e = wp.encode(&text);
        assert!(e.ids.len() >= 2 && e.ids.len() <= MAX_TOKENS, "case {case}");
        assert_eq!(
            (e.ids[0], *e.ids.last().unwrap()),
            (101, 102),
            "case {case}: {text:?}"
        );
        assert!(e.ids.iter().all(|&id| (id as usize) < wp.vocab_size()));
        assert!(
            e.ids[1..e.ids.len() - 1]
                .iter()
                .all(|&id| id != 101 && id != 102),
            "{text:?}"
        );
    }
}
