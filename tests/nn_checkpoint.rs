//! Checkpoints: exact round trips, the standard safetensors layout read by an
//! independent parser, atomic saves, and one distinct error per class of
//! broken file.

use hint::nn::checkpoint::{
    self, format, Checkpoint, CheckpointError, ModelConfig, NormStats, TrainingState,
};
use hint::nn::ema::Ema;
use hint::nn::optim::{AdamW, AdamWConfig};
use hint::nn::params::NamedTensors;
use hint::tensor::{SeededRng, Tensor};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A fresh directory under the target dir for one test's files.
fn scratch(test: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("nn_checkpoint_{test}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch dir");
    dir
}

fn params() -> NamedTensors {
    let mut p = NamedTensors::new();
    p.insert("vae.skel_embedding.weight", Tensor::randn(&[4, 3], 1));
    p.insert("vae.skel_embedding.bias", Tensor::randn(&[4], 2));
    p.insert(
        "vae.encoder.layers.0.self_attn.in_proj_weight",
        Tensor::randn(&[12, 4], 3),
    );
    p.insert("vae.latent_std", Tensor::scalar(0.731));
    // Values whose bits must survive: subnormal, negative zero, extremes.
    p.insert(
        "vae.odd",
        Tensor::from_slice(&[1e-40, -0.0, f32::MAX, f32::MIN_POSITIVE, -3.5e-8], &[5]),
    );
    p
}

fn config() -> ModelConfig {
    let mut normalisation = BTreeMap::new();
    let mut rng = SeededRng::new(9);
    normalisation.insert(
        "motion".to_string(),
        NormStats {
            mean: rng.normal_vec(262),
            std: rng.uniform_vec(262, 1e-3, 3.0),
        },
    );
    ModelConfig {
        architecture: "hint-vae".to_string(),
        preset: "tiny".to_string(),
        hyperparameters: serde_json::json!({"h_dim": 4, "num_layers": 1}),
        normalisation,
    }
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|x| x.to_bits()).collect()
}

fn assert_same_bits(a: &NamedTensors, b: &NamedTensors) {
    assert_eq!(
        a.names().collect::<std::collections::BTreeSet<_>>(),
        b.names().collect::<std::collections::BTreeSet<_>>()
    );
    for (n, t) in a.iter() {
        let u = b.get(n).expect("name present");
        assert_eq!(t.shape(), u.shape(), "{n}");
        assert_eq!(bits(t), bits(u), "{n}");
    }
}

#[test]
fn model_round_trip_is_bit_exact_and_keeps_the_config() {
    let dir = scratch("round_trip");
    let path = dir.join("model.safetensors");
    let (p, c) = (params(), config());
    checkpoint::save_model(&path, &p, &c).expect("save");
    let back = checkpoint::load_for(&path, &p.shapes()).expect("load");
    assert_same_bits(&p, &back.params);
    assert_eq!(back.config, c);
    let m = &back.config.normalisation["motion"];
    assert_eq!(m.mean.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), {
        c.normalisation["motion"]
            .mean
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    });
    assert!(back.training.is_none());
}

/// Reads the file with a parser written here from the format's definition,
/// sharing no code with the crate: what `safetensors.torch.load_file` sees.
#[test]
fn the_file_is_standard_safetensors() {
    let dir = scratch("standard");
    let path = dir.join("model.safetensors");
    let p = params();
    checkpoint::save_model(&path, &p, &config()).expect("save");
    let bytes = std::fs::read(&path).expect("read");
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + n]).expect("header is JSON");
    let data = &bytes[8 + n..];
    let meta = header["__metadata__"].as_object().expect("metadata");
    assert_eq!(meta["format"], "pt");
    assert!(meta.contains_key("hint.config"));
    let mut covered = 0usize;
    for (name, t) in p.iter() {
        let e = &header[name];
        assert_eq!(e["dtype"], "F32", "{name}");
        let shape: Vec<usize> = serde_json::from_value(e["shape"].clone()).expect("shape");
        assert_eq!(shape, t.shape(), "{name}");
        let [b, end]: [usize; 2] =
            serde_json::from_value(e["data_offsets"].clone()).expect("offsets");
        let vals: Vec<f32> = data[b..end]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        assert_eq!(
            vals.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            bits(t)
        );
        covered += end - b;
    }
    assert_eq!(covered, data.len());
    // One entry per tensor plus the metadata, nothing else.
    assert_eq!(header.as_object().expect("object").len(), p.len() + 1);
}

fn training_state(p: &NamedTensors) -> TrainingState {
    let mut opt = AdamW::new(AdamWConfig {
        weight_decay: 0.05,
        ..AdamWConfig::default()
    });
    let mut q = p.clone();
    let mut grads = NamedTensors::new();
    // Only two parameters get gradients: the others have no optimiser state,
    // which must survive the round trip as "no state".
    for name in ["vae.skel_embedding.weight", "vae.latent_std"] {
        let shape = p.get(name).expect("param").shape().to_vec();
        grads.insert(name, Tensor::randn(&shape, 77));
    }
    for _ in 0..3 {
        opt.step_tensors(1e-3, &mut q, &grads);
    }
    let mut rng = SeededRng::new(5);
    let _ = rng.normal_vec(7);
    TrainingState {
        step: 3,
        rng_state: rng.state(),
        optimizer: opt,
        ema: Some(Ema::new(0.999, &q)),
        extra: serde_json::json!({"stage": 1}),
    }
}

#[test]
fn training_round_trip_restores_optimizer_rng_and_ema() {
    let dir = scratch("training");
    let path = dir.join("train.safetensors");
    let p = params();
    let tr = training_state(&p);
    checkpoint::save_training(&path, &p, &config(), &tr).expect("save");
    let back = checkpoint::load_for(&path, &p.shapes()).expect("load");
    assert_same_bits(&p, &back.params);
    assert_eq!(back.training.as_ref(), Some(&tr));
    let mut r1 = SeededRng::from_state(tr.rng_state);
    let mut r2 = SeededRng::from_state(back.training.expect("training").rng_state);
    assert_eq!(r1.next_u64_raw(), r2.next_u64_raw());
}

#[test]
fn a_failed_save_leaves_the_previous_checkpoint_and_no_temporary_file() {
    let dir = scratch("atomic");
    let path = dir.join("model.safetensors");
    let p = params();
    checkpoint::save_model(&path, &p, &config()).expect("first save");
    let before = std::fs::read(&path).expect("read");
    // Saving over it again replaces it whole.
    let mut p2 = p.clone();
    *p2.get_mut("vae.latent_std").expect("param") = Tensor::scalar(2.0);
    checkpoint::save_model(&path, &p2, &config()).expect("second save");
    let back = checkpoint::load(&path).expect("load");
    assert_eq!(
        back.params.get("vae.latent_std"),
        Some(&Tensor::scalar(2.0))
    );
    // A save whose rename must fail (the target is a non-empty directory)
    // reports an I/O error naming the file and leaves no temporary behind.
    let blocked = dir.join("blocked.safetensors");
    std::fs::create_dir_all(blocked.join("inside")).expect("mkdir");
    let err = checkpoint::save_model(&blocked, &p, &config()).expect_err("must fail");
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
    assert!(err.to_string().contains("blocked.safetensors"), "{err}");
    assert!(!format::temp_path(&blocked).exists());
    assert_eq!(
        std::fs::read(&path).map(|b| b.len()).ok(),
        Some(before.len())
    );
}

/// Builds a safetensors file by hand from a header and a data section.
fn raw_file(header: &str, data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

const META: &str = r#""__metadata__":{"format":"pt"}"#;

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).expect("write test file");
    path
}

fn load_err(path: &Path) -> CheckpointError {
    let err = checkpoint::load(path).expect_err("loading must fail");
    let text = err.to_string();
    let name = path
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    assert!(text.contains(&name), "error does not name the file: {text}");
    err
}

#[test]
fn truncated_files_are_reported_as_truncated() {
    let dir = scratch("truncated");
    let good = dir.join("good.safetensors");
    checkpoint::save_model(&good, &params(), &config()).expect("save");
    let bytes = std::fs::read(&good).expect("read");
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8")) as usize;
    for (label, cut) in [
        ("data", bytes.len() - 3),
        ("header", 8 + n / 2),
        ("length", 5),
    ] {
        let path = write(&dir, &format!("cut_{label}.safetensors"), &bytes[..cut]);
        let err = load_err(&path);
        assert!(
            matches!(err, CheckpointError::Truncated { .. }),
            "{label}: {err}"
        );
    }
}

#[test]
fn corrupt_headers_are_reported_as_corrupt() {
    let dir = scratch("corrupt");
    let data = [0u8; 8];
    let cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "not_json",
            raw_file(
                r#"{"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]"#,
                &data,
            ),
        ),
        (
            "no_offsets",
            raw_file(r#"{"w":{"dtype":"F32","shape":[2]}}"#, &data),
        ),
        (
            "bad_dtype",
            raw_file(
                r#"{"w":{"dtype":"F33","shape":[2],"data_offsets":[0,8]}}"#,
                &data,
            ),
        ),
        ("not_utf8", {
            let mut b = raw_file(
                r#"{"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
                &data,
            );
            b[10] = 0xff;
            b
        }),
        ("huge_length", {
            let mut b = raw_file("{}", &[]);
            b[..8].copy_from_slice(&u64::MAX.to_le_bytes());
            b
        }),
    ];
    for (label, bytes) in cases {
        let path = write(&dir, &format!("{label}.safetensors"), &bytes);
        let err = load_err(&path);
        assert!(
            matches!(err, CheckpointError::CorruptHeader { .. }),
            "{label}: {err}"
        );
    }
}

#[test]
fn headers_lying_about_offsets_are_reported_as_such() {
    let dir = scratch("offsets");
    let data = [0u8; 16];
    let cases = [
        // 2 floats need 8 bytes, the header claims 12 for the first.
        (
            "size",
            format!(
                r#"{{{META},"a":{{"dtype":"F32","shape":[2],"data_offsets":[0,12]}},"b":{{"dtype":"F32","shape":[1],"data_offsets":[12,16]}}}}"#
            ),
        ),
        // b starts inside a.
        (
            "overlap",
            format!(
                r#"{{{META},"a":{{"dtype":"F32","shape":[2],"data_offsets":[0,8]}},"b":{{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}}}"#
            ),
        ),
        // b leaves a 4-byte hole after a.
        (
            "gap",
            format!(
                r#"{{{META},"a":{{"dtype":"F32","shape":[2],"data_offsets":[0,8]}},"b":{{"dtype":"F32","shape":[1],"data_offsets":[12,16]}}}}"#
            ),
        ),
        // The tensors end 8 bytes before the data does.
        (
            "trailing",
            format!(r#"{{{META},"a":{{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}}}"#),
        ),
        (
            "reversed",
            format!(
                r#"{{{META},"a":{{"dtype":"F32","shape":[0],"data_offsets":[8,0]}},"b":{{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}}}"#
            ),
        ),
    ];
    for (label, header) in cases {
        let path = write(
            &dir,
            &format!("{label}.safetensors"),
            &raw_file(&header, &data),
        );
        let err = load_err(&path);
        assert!(
            matches!(err, CheckpointError::BadOffsets { .. }),
            "{label}: {err}"
        );
    }
}

#[test]
fn wrong_dtype_names_the_tensor() {
    let dir = scratch("dtype");
    let cfg = serde_json::to_string(&config()).expect("json");
    let header = format!(
        r#"{{"__metadata__":{{"format":"pt","hint.config":{}}},"w":{{"dtype":"F64","shape":[2],"data_offsets":[0,16]}}}}"#,
        serde_json::to_string(&cfg).expect("json string")
    );
    let path = write(&dir, "f64.safetensors", &raw_file(&header, &[0u8; 16]));
    match load_err(&path) {
        CheckpointError::WrongDtype { tensor, found, .. } => {
            assert_eq!((tensor.as_str(), found.as_str()), ("w", "F64"))
        }
        other => panic!("expected WrongDtype, got {other}"),
    }
}

#[test]
fn names_and_shapes_are_checked_against_the_model() {
    let dir = scratch("names");
    let path = dir.join("model.safetensors");
    let p = params();
    checkpoint::save_model(&path, &p, &config()).expect("save");
    let ckpt: Checkpoint = checkpoint::load(&path).expect("load");

    let mut want = p.shapes();
    want.push(("vae.final_layer.weight".to_string(), vec![4, 4]));
    match ckpt.expect_params(&want) {
        Err(CheckpointError::Missing { names, .. }) => {
            assert_eq!(names, vec!["vae.final_layer.weight".to_string()])
        }
        other => panic!("expected Missing, got {other:?}"),
    }
    let want: Vec<_> = p
        .shapes()
        .into_iter()
        .filter(|(n, _)| n != "vae.odd")
        .collect();
    match ckpt.expect_params(&want) {
        Err(CheckpointError::Unexpected { names, .. }) => assert_eq!(names, vec!["vae.odd"]),
        other => panic!("expected Unexpected, got {other:?}"),
    }
    let mut want = p.shapes();
    want[0].1 = vec![3, 4];
    match ckpt.expect_params(&want) {
        Err(CheckpointError::WrongShape {
            tensor,
            expected,
            found,
            ..
        }) => {
            assert_eq!(tensor, "vae.skel_embedding.weight");
            assert_eq!((expected, found), (vec![3, 4], vec![4, 3]));
        }
        other => panic!("expected WrongShape, got {other:?}"),
    }
    let err = checkpoint::load_for(&path, &want).expect_err("shape mismatch");
    assert!(err.to_string().contains("model.safetensors"), "{err}");
}

#[test]
fn missing_or_broken_metadata_and_missing_files_have_their_own_errors() {
    let dir = scratch("metadata");
    let plain = format!(r#"{{{META},"w":{{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}}}"#);
    let path = write(&dir, "plain.safetensors", &raw_file(&plain, &[0u8; 4]));
    assert!(matches!(
        load_err(&path),
        CheckpointError::BadMetadata { .. }
    ));
    let broken = r#"{"__metadata__":{"hint.config":"{\"architecture\":1}"},"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
    let path = write(&dir, "broken.safetensors", &raw_file(broken, &[0u8; 4]));
    assert!(matches!(
        load_err(&path),
        CheckpointError::BadMetadata { .. }
    ));
    let err = load_err(&dir.join("absent.safetensors"));
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
}

#[test]
fn training_state_must_match_the_weights() {
    let dir = scratch("train_mismatch");
    let p = params();
    let tr = training_state(&p);
    let good = dir.join("good.safetensors");
    checkpoint::save_training(&good, &p, &config(), &tr).expect("save");
    let raw = format::read(&good).expect("read");
    // Drop one optimiser moment: reported as missing, with its full name.
    let mut t = raw.tensors.clone();
    t.remove("optimizer.vae.latent_std.exp_avg_sq");
    let refs: Vec<(&str, &Tensor)> = t.iter().collect();
    let bytes = format::to_bytes(&good, &refs, raw.metadata.clone()).expect("bytes");
    let path = write(&dir, "no_moment.safetensors", &bytes);
    match load_err(&path) {
        CheckpointError::Missing { names, .. } => {
            assert_eq!(names, vec!["optimizer.vae.latent_std.exp_avg_sq"])
        }
        other => panic!("expected Missing, got {other}"),
    }
    // An EMA tensor of the wrong shape.
    let mut t = raw.tensors.clone();
    *t.get_mut("ema.vae.skel_embedding.bias").expect("ema") = Tensor::zeros(&[5]);
    let refs: Vec<(&str, &Tensor)> = t.iter().collect();
    let bytes = format::to_bytes(&good, &refs, raw.metadata.clone()).expect("bytes");
    let path = write(&dir, "ema_shape.safetensors", &bytes);
    assert!(matches!(
        load_err(&path),
        CheckpointError::WrongShape { .. }
    ));
}

/// No byte string makes the loader panic: every truncation of a training
/// checkpoint is an error, and random corruptions of its header (bytes, and
/// digits changed to other digits, which keeps the JSON valid but makes the
/// sizes and offsets lie) and of its data either load or give an error.
#[test]
fn no_corruption_makes_the_loader_panic() {
    let dir = scratch("fuzz");
    let path = dir.join("small.safetensors");
    let mut p = NamedTensors::new();
    p.insert("a.weight", Tensor::randn(&[2, 3], 1));
    p.insert("a.bias", Tensor::randn(&[2], 2));
    let mut optimizer = AdamW::new(AdamWConfig::default());
    let (mut q, grads) = (p.clone(), p.clone());
    optimizer.step_tensors(1e-3, &mut q, &grads);
    let tr = TrainingState {
        step: 1,
        rng_state: SeededRng::new(3).state(),
        optimizer,
        ema: Some(Ema::new(0.99, &p)),
        extra: serde_json::json!({"stage": 2}),
    };
    let cfg = ModelConfig {
        normalisation: BTreeMap::new(),
        ..config()
    };
    checkpoint::save_training(&path, &p, &cfg, &tr).expect("save");
    let bytes = std::fs::read(&path).expect("read");
    assert!(checkpoint::load_from_bytes(&path, &bytes).is_ok());
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8")) as usize;

    let try_load = |b: &[u8]| {
        std::panic::catch_unwind(|| checkpoint::load_from_bytes(&path, b).map(|_| ()))
            .unwrap_or_else(|_| panic!("the loader panicked on {} bytes", b.len()))
    };
    for cut in 0..bytes.len() {
        let r = try_load(&bytes[..cut]);
        assert!(r.is_err(), "a file cut at {cut} bytes loaded");
    }
    let digits: Vec<usize> = (8..8 + n).filter(|&i| bytes[i].is_ascii_digit()).collect();
    let mut rng = SeededRng::new(11);
    let (mut ok, mut err) = (0, 0);
    for trial in 0..3000 {
        let mut b = bytes.clone();
        match trial % 3 {
            0 => {
                let i = digits[rng.below(digits.len())];
                b[i] = b'0' + rng.below(10) as u8;
            }
            1 => {
                let i = 8 + rng.below(n);
                b[i] = rng.below(256) as u8;
            }
            _ => {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
        }
        match try_load(&b) {
            Ok(()) => ok += 1,
            Err(_) => err += 1,
        }
    }
    // Both outcomes occur: flips inside tensor data load fine, header damage does not.
    assert!(ok > 0 && err > 0, "ok {ok} err {err}");
}

#[test]
fn the_same_content_gives_the_same_bytes() {
    // A training checkpoint carries several metadata keys; the writer's HashMap would
    // order them differently from save to save.
    let dir = scratch("same_bytes");
    let p = params();
    let mut files = Vec::new();
    for k in 0..4 {
        let path = dir.join(format!("train{k}.safetensors"));
        checkpoint::save_training(&path, &p, &config(), &training_state(&p)).expect("save");
        files.push(std::fs::read(&path).unwrap());
    }
    for f in &files[1..] {
        assert!(f == &files[0], "two saves of one state differ");
    }
    let n = u64::from_le_bytes(files[0][..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0, "header padded to 8 bytes");
}
