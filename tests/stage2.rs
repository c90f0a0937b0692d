//! Stage II (`hint train diffusion`) end to end through its library entry point
//! [`train`], with arguments parsed exactly as the command line parses them: exact
//! resume (also across rayon thread counts), errors that name what is wrong, atomic
//! checkpoints, and a falling denoising loss. Real data (CMU interaction pairs) come
//! from `HINT_DATA` or `../shared/data`, the text encoder from its usual places; each
//! test prints a notice and passes when either is absent. A tiny motion VAE is trained
//! once (a few seconds) and shared.

mod data_support;

use clap::Parser;
use data_support::{real_data, temp_dir};
use hint::hint::text::fetch;
use hint::hint::train_diffusion_cli::{train, Stage2Report, TrainDiffusionArgs};
use hint::hint::train_vae::{load_datasets, train as train_vae, TrainOptions};
use hint::hint::vae::{LatentSpace, VaeConfig};
use hint::hint::vae_loss::LossWeights;
use hint::nn::checkpoint::format::temp_path;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The command line's parser around the arguments (`hint train diffusion ARGS`).
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: TrainDiffusionArgs,
}

struct Setup {
    data: PathBuf,
    vae: PathBuf,
    root: PathBuf,
}

/// Data, encoder and the shared tiny VAE, or `None` (with a notice).
fn setup() -> Option<&'static Setup> {
    static SETUP: OnceLock<Option<Setup>> = OnceLock::new();
    SETUP
        .get_or_init(|| {
            let data = real_data("cmu-interaction")?;
            if let Err(e) = fetch::locate(None, false) {
                println!("skipping: no text encoder ({e})");
                return None;
            }
            let root = temp_dir("stage2");
            let opts = TrainOptions {
                preset: "tiny".into(),
                config: VaeConfig::preset("tiny", LatentSpace::Canonical).unwrap(),
                steps: 60,
                batch: 8,
                lr: 2e-3,
                ema_decay: 0.9,
                run_len: 2,
                val_every: 1000,
                ckpt_every: 1000,
                seed: 1,
                out: root.join("vae"),
                resume: false,
                progress: false,
                weights: LossWeights::default(),
                stop_at: None,
            };
            let datasets = load_datasets(std::slice::from_ref(&data)).unwrap();
            train_vae(&opts, &datasets).unwrap();
            Some(Setup {
                vae: root.join("vae").join("model"),
                data,
                root,
            })
        })
        .as_ref()
}

/// Parses `hint train diffusion` arguments: the shared tiny setup's flags, each
/// unless `extra` gives it, then `extra`.
fn args(s: &Setup, out: &Path, extra: &[&str]) -> TrainDiffusionArgs {
    let base = [
        ("--vae", s.vae.to_str().unwrap()),
        ("--data", s.data.to_str().unwrap()),
        ("--out", out.to_str().unwrap()),
        ("--preset", "tiny"),
        ("--batch", "2"),
        ("--run-len", "2"),
        ("--val-windows", "2"),
        ("--lr", "1e-3"),
        ("--seed", "3"),
    ];
    let mut argv = vec!["train-diffusion"];
    for (flag, value) in base {
        if !extra.contains(&flag) {
            argv.extend([flag, value]);
        }
    }
    argv.extend(extra);
    Cli::try_parse_from(argv)
        .unwrap_or_else(|e| panic!("{e}"))
        .args
}

/// Runs Stage II on a pool of `threads` rayon workers (the binary enters its pool once
/// at the top, as here).
fn run_on(threads: usize, s: &Setup, out: &Path, extra: &[&str]) -> Result<Stage2Report, String> {
    let a = args(s, out, extra);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| train(&a))
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A safetensors file's content, independent of the order in which its header lists
/// keys (the writer takes its metadata from a `HashMap`, so two saves of the same
/// state may order the header differently): the header as a JSON value (objects
/// compare as maps) and the data bytes.
fn safetensors_content(p: &Path) -> (serde_json::Value, Vec<u8>) {
    let bytes = read(p);
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = serde_json::from_slice(bytes[8..8 + n].trim_ascii_end()).unwrap();
    (header, bytes[8 + n..].to_vec())
}

fn loss_bits(r: &[&Stage2Report]) -> Vec<[u32; 4]> {
    r.iter()
        .flat_map(|r| &r.losses)
        .map(|l| {
            [
                l.total.to_bits(),
                l.denoise.to_bits(),
                l.rec.to_bits(),
                l.interaction.to_bits(),
            ]
        })
        .collect()
}

#[test]
fn resume_is_bit_exact_on_one_and_two_threads() {
    let Some(s) = setup() else { return };
    let (straight, split, one) = (
        s.root.join("straight"),
        s.root.join("split"),
        s.root.join("one-thread"),
    );
    let common = ["--steps", "8", "--val-every", "2", "--ckpt-every", "100"];
    let a = run_on(2, s, &straight, &common).unwrap();
    let b1 = run_on(2, s, &split, &[&common[..], &["--stop-at", "4"]].concat()).unwrap();
    assert_eq!(b1.steps, 4);
    let b2 = run_on(2, s, &split, &[&common[..], &["--resume"]].concat()).unwrap();
    let c = run_on(1, s, &one, &common).unwrap();
    assert_eq!((a.steps, b2.steps, c.steps), (8, 8, 8));
    assert_eq!(b1.losses.len() + b2.losses.len(), 8);
    assert_eq!(
        loss_bits(&[&a]),
        loss_bits(&[&b1, &b2]),
        "losses after resume"
    );
    assert_eq!(loss_bits(&[&a]), loss_bits(&[&c]), "losses on one thread");
    for f in ["train.safetensors", "model/denoiser.safetensors"] {
        let want = safetensors_content(&straight.join(f));
        assert!(
            safetensors_content(&split.join(f)) == want,
            "{f} differs after resume"
        );
        assert!(
            safetensors_content(&one.join(f)) == want,
            "{f} differs on one thread"
        );
    }
    let log = read(&straight.join("log.jsonl"));
    assert!(
        read(&split.join("log.jsonl")) == log,
        "log differs after resume"
    );
    assert!(
        read(&one.join("log.jsonl")) == log,
        "log differs on one thread"
    );
    // The log holds one line per validation (steps 2, 4, 6, 8) with the metres metrics.
    let log = String::from_utf8(read(&straight.join("log.jsonl"))).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<u64> = lines.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [2, 4, 6, 8]);
    for v in &lines {
        for k in [
            "val_mpjpe",
            "val_x0_mpjpe",
            "val_x0_last_mpjpe",
            "fit_mpjpe",
            "fit_x0_last_mpjpe",
            "vae_val_mpjpe",
            "vae_zero_fit_mpjpe",
        ] {
            let m = v[k].as_f64().unwrap();
            assert!(m > 0.0 && m < 3.0, "{k} = {m} m");
        }
    }
    assert_eq!(
        a.val.sampled_mpjpe.to_bits(),
        b2.val.sampled_mpjpe.to_bits()
    );
}

fn err(r: Result<Stage2Report, String>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e,
    }
}

fn assert_names(e: &str, parts: &[&str]) {
    for p in parts {
        assert!(e.contains(p), "error {e:?} does not name {p:?}");
    }
}

#[test]
fn errors_name_what_is_wrong() {
    let Some(s) = setup() else { return };
    let out = s.root.join("errors");
    let run = |a: TrainDiffusionArgs| train(&a);
    let tiny = |extra: &[&str]| args(s, &out, extra);

    // --vae: a missing folder, a truncated and a corrupt model file.
    let mut a = tiny(&[]);
    a.vae = s.root.join("no-such-vae");
    assert_names(&err(run(a)), &["--vae", "no-such-vae", "model.safetensors"]);
    let bytes = read(&s.vae.join("model.safetensors"));
    for (name, content) in [
        ("truncated", bytes[..bytes.len() / 2].to_vec()),
        (
            "corrupt",
            b"\xff\xff\xff\xff\xff\xff\xff\x7fnot a safetensors file".to_vec(),
        ),
    ] {
        let dir = s.root.join(format!("vae-{name}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(s.vae.join("config.json"), dir.join("config.json")).unwrap();
        std::fs::write(dir.join("model.safetensors"), content).unwrap();
        let mut a = tiny(&[]);
        a.vae = dir;
        let e = err(run(a));
        assert_names(&e, &["--vae", &format!("vae-{name}"), "model.safetensors"]);
        assert!(e.contains(name) || e.contains("header"), "{e}");
    }
    // --data that does not exist.
    let mut a = tiny(&[]);
    a.data = vec![s.root.join("no-such-data")];
    assert_names(&err(run(a)), &["--data", "no-such-data"]);
    // Bad names.
    assert_names(
        &err(run(tiny(&["--preset", "huge"]))),
        &["--preset", "huge"],
    );
    assert_names(
        &err(run(tiny(&["--without", "words,colour"]))),
        &["--without", "colour"],
    );
    assert_names(
        &err(run(tiny(&["--stop-at", "3"]))),
        &["--stop-at", "--run-len"],
    );
    assert_names(&err(run(tiny(&["--val-every", "0"]))), &["--val-every"]);
    // --resume with nothing to resume.
    assert_names(
        &err(run(tiny(&["--resume"]))),
        &["--resume", "train.safetensors"],
    );
    // A checkpoint of a tiny run: refused by another preset, another --steps, another
    // condition set, and by a fresh run that would overwrite it.
    let r = run(tiny(&["--steps", "6", "--stop-at", "2"])).unwrap();
    assert_eq!(r.steps, 2);
    let ckpt = out.join("train.safetensors");
    let before = read(&ckpt);
    let e = err(run(tiny(&[
        "--preset", "small", "--steps", "6", "--resume",
    ])));
    assert_names(&e, &["train.safetensors", "\"tiny\"", "\"small\""]);
    let e = err(run(tiny(&["--steps", "9", "--resume"])));
    assert_names(&e, &["train.safetensors", "6 steps", "--steps 9"]);
    let e = err(run(tiny(&[
        "--steps",
        "6",
        "--without",
        "position",
        "--resume",
    ])));
    assert_names(&e, &["train.safetensors", "--without"]);
    let e = err(run(tiny(&["--steps", "6"])));
    assert_names(&e, &["train.safetensors", "--resume"]);
    assert!(
        read(&ckpt) == before,
        "a refused run changed the checkpoint"
    );
}

/// Names under `dir` (recursively) that look like temporary files.
fn temp_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(temp_files(&p));
        } else if p.file_name().unwrap().to_string_lossy().contains("tmp") {
            out.push(p);
        }
    }
    out
}

#[test]
fn a_failed_checkpoint_save_keeps_the_old_one() {
    let Some(s) = setup() else { return };
    let out = s.root.join("atomic");
    let go = |extra: &[&str]| {
        run_on(
            2,
            s,
            &out,
            &[&["--steps", "6", "--val-every", "1"], extra].concat(),
        )
    };
    go(&["--stop-at", "2"]).unwrap();
    let ckpt = out.join("train.safetensors");
    let before = read(&ckpt);
    assert!(temp_files(&out).is_empty(), "{:?}", temp_files(&out));
    // Block the save: a folder where the temporary file of this process would go.
    let blocker = temp_path(&ckpt);
    std::fs::create_dir(&blocker).unwrap();
    let e = err(go(&["--stop-at", "4", "--resume"]));
    assert_names(&e, &["train.safetensors"]);
    assert!(read(&ckpt) == before, "the old checkpoint did not survive");
    std::fs::remove_dir(&blocker).unwrap();
    // The failed attempt logged steps 3 and 4; resuming from step 2 drops them.
    let r = go(&["--resume"]).unwrap();
    assert_eq!((r.steps, r.losses.len()), (6, 4));
    assert!(temp_files(&out).is_empty(), "{:?}", temp_files(&out));
    let log = String::from_utf8(read(&out.join("log.jsonl"))).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, [1, 2, 3, 4, 5, 6]);
}

#[test]
fn denoising_loss_falls() {
    let Some(s) = setup() else { return };
    let out = s.root.join("learn");
    let r = run_on(
        2,
        s,
        &out,
        &[
            "--steps",
            "150",
            "--batch",
            "4",
            "--lr",
            "2e-3",
            "--val-every",
            "1000",
        ],
    )
    .unwrap();
    let mean = |l: &[hint::hint::train_diffusion::StepLosses]| {
        l.iter().map(|x| x.denoise).sum::<f32>() / l.len() as f32
    };
    let (first, last) = (
        mean(&r.losses[..10]),
        mean(&r.losses[r.losses.len() - 30..]),
    );
    println!("denoising loss: first 10 steps {first:.4}, last 30 steps {last:.4}");
    assert!(first > 2.0 * last, "loss fell only from {first} to {last}");
}
