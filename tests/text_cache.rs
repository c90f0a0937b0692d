//! The caption cache with the real encoder: misses are encoded and stored, hits are read back
//! instead of re-encoded, and a different model never sees another model's entries.

use std::sync::OnceLock;

use hint::hint::text::{CaptionCache, TextEncoder};
use hint::tensor::Tensor;

fn encoder() -> &'static TextEncoder {
    static ENC: OnceLock<TextEncoder> = OnceLock::new();
    ENC.get_or_init(|| TextEncoder::open(None).unwrap_or_else(|e| panic!("{e}")))
}

fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("hint-captions-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn misses_are_stored_and_hits_are_read_not_recomputed() {
    let enc = encoder();
    let dir = temp_dir("hits");
    let cache = CaptionCache::open(&dir, enc.model_sha256()).unwrap();
    let texts = [
        "two people shake hands",
        "one person pushes the other",
        "two people shake hands",
    ];
    let first = enc.encode_cached(&cache, &texts).unwrap();
    let direct = enc.encode_batch(&texts);
    assert_eq!(first.len(), 3);
    for (a, b) in first.iter().zip(&direct) {
        assert_eq!(a.ids, b.ids);
        let diff = a
            .tokens
            .data()
            .iter()
            .zip(b.tokens.data())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(
            diff < 1e-6,
            "cached states differ from a direct encoding by {diff}"
        );
    }
    let entries = std::fs::read_dir(&dir).unwrap().count();
    assert_eq!(entries, 2, "one file per distinct caption");
    // Replace one entry with recognisable values: the next call must return them, which it
    // can only do by reading the cache rather than encoding again.
    let mut planted = first[1].clone();
    planted.sentence = Tensor::full(&[384], 0.25);
    cache.put(texts[1], &planted).unwrap();
    let second = enc.encode_cached(&cache, &texts).unwrap();
    assert_eq!(second[1].sentence, planted.sentence);
    assert_eq!(second[0], first[0]);
    // Another model's cache over the same directory shares nothing.
    let other = CaptionCache::open(&dir, &"0".repeat(64)).unwrap();
    assert!(other.get(texts[0]).is_none());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn parallel_writers_leave_whole_entries() {
    let enc = encoder();
    let dir = temp_dir("race");
    let cache = CaptionCache::open(&dir, enc.model_sha256()).unwrap();
    let e = enc.encode("they walk towards each other and hug");
    std::thread::scope(|s| {
        for _ in 0..4 {
            s.spawn(|| {
                for _ in 0..20 {
                    cache
                        .put("they walk towards each other and hug", &e)
                        .unwrap();
                    let got = cache.get("they walk towards each other and hug");
                    assert_eq!(got.as_ref(), Some(&e), "a reader saw a partial entry");
                }
            });
        }
    });
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|d| d.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 1, "temporary files left behind: {names:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
