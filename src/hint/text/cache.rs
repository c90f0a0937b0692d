//! Encoded captions on disk, so that training encodes each distinct caption once.
//!
//! One file per caption, named by the sha256 of (format tag, model sha256, caption text): a
//! different model or a changed caption can never return stale states. Each file repeats the
//! model checksum and the text in its header, so a hash collision or a damaged file is
//! detected and treated as a miss (the caption is encoded again and the file rewritten).
//!
//! File layout (little-endian): `b"HINTTXT1"`, 64 bytes of model sha256 hex, `u32` text length
//! and the UTF-8 text, `u8` truncated flag, `u32` L, `u32` D, L `u32` token ids, L·D `f32` token
//! states (row-major `[L, D]`), D `f32` sentence embedding.
//!
//! Writes go to a temporary file in the same directory and are renamed into place, so a
//! reader never sees half an entry, even with several processes filling the cache.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use sha2::{Digest, Sha256};

use super::{EncodedText, TextError};
use crate::tensor::Tensor;

const MAGIC: &[u8; 8] = b"HINTTXT1";

/// Distinguishes temporary files written by different threads of one process.
static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A directory of encoded captions for one model.
pub struct CaptionCache {
    dir: PathBuf,
    model_sha256: String,
}

impl CaptionCache {
    /// Opens (creating if needed) the cache in `dir` for the model with this sha256.
    pub fn open(dir: &Path, model_sha256: &str) -> Result<CaptionCache, TextError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| TextError::io(dir, "create the caption cache", e))?;
        if model_sha256.len() != 64 || !model_sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(TextError::Input(format!(
                "caption cache: model checksum {model_sha256:?} is not 64 hex digits"
            )));
        }
        Ok(CaptionCache {
            dir: dir.to_path_buf(),
            model_sha256: model_sha256.to_ascii_lowercase(),
        })
    }

    /// The default location, `$HINT_HOME/text/captions`.
    pub fn default_dir() -> Result<PathBuf, TextError> {
        Ok(super::fetch::hint_home()?.join("text").join("captions"))
    }

    /// The directory holding the entries.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file that holds (or would hold) `text`.
    pub fn path_for(&self, text: &str) -> PathBuf {
        let mut h = Sha256::new();
        h.update(MAGIC);
        h.update(self.model_sha256.as_bytes());
        h.update([0u8]);
        h.update(text.as_bytes());
        let key: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        self.dir.join(format!("{key}.bin"))
    }

    /// The cached encoding of `text`, or `None` when absent, damaged or for another model.
    pub fn get(&self, text: &str) -> Option<EncodedText> {
        let bytes = std::fs::read(self.path_for(text)).ok()?;
        decode(&bytes, &self.model_sha256, text)
    }

    /// Stores the encoding of `text` (temporary file, then rename).
    pub fn put(&self, text: &str, enc: &EncodedText) -> Result<(), TextError> {
        let path = self.path_for(text);
        let bytes = encode(&self.model_sha256, text, enc);
        let tmp = path.with_extension(format!(
            "tmp-{}-{}",
            std::process::id(),
            TMP_COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&tmp, &bytes).map_err(|e| TextError::io(&tmp, "write a cache entry", e))?;
        std::fs::rename(&tmp, &path).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            TextError::io(&path, "move a cache entry into place", e)
        })
    }
}

fn encode(model_sha256: &str, text: &str, enc: &EncodedText) -> Vec<u8> {
    let l = enc.ids.len();
    let d = enc.sentence.numel();
    let mut b = Vec::with_capacity(96 + text.len() + 4 * (l + l * d + d));
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(model_sha256.as_bytes());
    b.extend_from_slice(&(text.len() as u32).to_le_bytes());
    b.extend_from_slice(text.as_bytes());
    b.push(enc.truncated as u8);
    b.extend_from_slice(&(l as u32).to_le_bytes());
    b.extend_from_slice(&(d as u32).to_le_bytes());
    for id in &enc.ids {
        b.extend_from_slice(&id.to_le_bytes());
    }
    for v in enc.tokens.data().iter().chain(enc.sentence.data()) {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b
}

/// A little cursor over the entry's bytes; every read is bounds-checked.
struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.0.len() < n {
            return None;
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Some(head)
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn f32s(&mut self, n: usize) -> Option<Vec<f32>> {
        let raw = self.take(n.checked_mul(4)?)?;
        Some(
            raw.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }
}

fn decode(bytes: &[u8], model_sha256: &str, text: &str) -> Option<EncodedText> {
    let mut r = Reader(bytes);
    if r.take(8)? != MAGIC || r.take(64)? != model_sha256.as_bytes() {
        return None;
    }
    let n = r.u32()? as usize;
    if r.take(n)? != text.as_bytes() {
        return None;
    }
    let truncated = r.take(1)?[0] != 0;
    let l = r.u32()? as usize;
    let d = r.u32()? as usize;
    let ids: Vec<u32> = (0..l).map(|_| r.u32()).collect::<Option<_>>()?;
    let tokens = r.f32s(l.checked_mul(d)?)?;
    let sentence = r.f32s(d)?;
    if !r.0.is_empty() {
        return None;
    }
    Some(EncodedText {
        ids,
        truncated,
        tokens: Tensor::from_vec(tokens, &[l, d]),
        sentence: Tensor::from_vec(sentence, &[d]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> EncodedText {
        EncodedText {
            ids: vec![101, 7, 102],
            truncated: false,
            tokens: Tensor::from_vec((0..12).map(|i| i as f32 * 0.5).collect(), &[3, 4]),
            sentence: Tensor::from_vec(vec![0.5, -0.5, 0.5, -0.5], &[4]),
        }
    }

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hint-cache-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn round_trip_and_key_separation() {
        let dir = tmpdir("rt");
        let sha_a = "a".repeat(64);
        let sha_b = "b".repeat(64);
        let cache = CaptionCache::open(&dir, &sha_a).unwrap();
        assert!(cache.get("hug").is_none());
        cache.put("hug", &sample()).unwrap();
        assert_eq!(cache.get("hug"), Some(sample()));
        assert!(cache.get("hug ").is_none(), "a different text must miss");
        let other = CaptionCache::open(&dir, &sha_b).unwrap();
        assert!(other.get("hug").is_none(), "a different model must miss");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn damaged_entries_are_misses() {
        let dir = tmpdir("dmg");
        let cache = CaptionCache::open(&dir, &"c".repeat(64)).unwrap();
        cache.put("wave", &sample()).unwrap();
        let path = cache.path_for("wave");
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.pop();
        std::fs::write(&path, &bytes).unwrap();
        assert!(cache.get("wave").is_none(), "a truncated entry must miss");
        std::fs::write(&path, b"garbage").unwrap();
        assert!(cache.get("wave").is_none());
        assert!(CaptionCache::open(&dir, "not-a-sha").is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
