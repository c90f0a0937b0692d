//! Fuzz-style robustness: thousands of random mutations of a valid BVH and of valid
//! `.npy` files (fixed seed). Every case must return Ok or Err, never panic, through the
//! whole chain reader → retarget → rotations → features.

mod data_support;
use data_support as common;

use hint::hint::features::process_person;
use hint::hint::io::bvh::Bvh;
use hint::hint::io::bvh_write::smpl_bvh_string;
use hint::hint::io::interhuman::person_from_array;
use hint::hint::io::npy::{encode_npy_f32, parse_npy};
use hint::hint::retarget::{convert_bvh, kept_range, BvhConversion};
use hint::hint::rotations::motion_rotations_6d;
use hint::tensor::SeededRng;

const CASES: usize = 3000;

const TOKENS: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "1e39",
    "-1e30",
    "1e-30",
    "99999999999999999999",
    "0",
    "-0",
    "7",
    "{",
    "}",
    "JOINT",
    "ROOT",
    "End",
    "Site",
    "OFFSET",
    "CHANNELS",
    "MOTION",
    "Frames:",
    "Frame",
    "Time:",
    "Xrotation",
    "Zposition",
    "",
    "\n",
];

fn mutate_text(base: &str, rng: &mut SeededRng) -> String {
    let mut toks: Vec<String> = base.split(' ').map(str::to_string).collect();
    for _ in 0..1 + rng.below(3) {
        match rng.below(5) {
            0 => {
                let i = rng.below(toks.len());
                toks[i] = TOKENS[rng.below(TOKENS.len())].to_string();
            }
            1 => {
                let i = rng.below(toks.len());
                toks.remove(i);
            }
            2 => {
                let i = rng.below(toks.len());
                let t = toks[i].clone();
                toks.insert(i, t);
            }
            3 => {
                let keep = rng.below(toks.len() + 1);
                toks.truncate(keep.max(1));
            }
            _ => {
                let i = rng.below(toks.len());
                let mut b = toks[i].clone().into_bytes();
                if !b.is_empty() {
                    let k = rng.below(b.len());
                    b[k] = (rng.below(95) + 32) as u8;
                }
                toks[i] = String::from_utf8_lossy(&b).into_owned();
            }
        }
    }
    toks.join(" ")
}

fn mutate_bytes(base: &[u8], rng: &mut SeededRng) -> Vec<u8> {
    let mut b = base.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(4) {
            0 => {
                // Header bytes are the interesting ones: bias flips to the first 128.
                let k = if rng.below(2) == 0 {
                    rng.below(b.len().min(128))
                } else {
                    rng.below(b.len())
                };
                b[k] = rng.below(256) as u8;
            }
            1 => b.truncate(rng.below(b.len() + 1)),
            2 => {
                let k = rng.below(b.len() + 1);
                b.insert(k, rng.below(256) as u8);
            }
            _ => {
                let k = rng.below(b.len().clamp(1, 128));
                if k < b.len() {
                    b.remove(k);
                }
            }
        }
        if b.is_empty() {
            break;
        }
    }
    b
}

fn bvh_chain(text: &str) -> bool {
    let Ok(b) = Bvh::parse(text, "fuzz.bvh") else {
        return false;
    };
    let conv = BvhConversion::default();
    let Ok((start, _)) = kept_range(&b, &conv, "fuzz.bvh") else {
        return false;
    };
    let Ok(m) = convert_bvh(&b, &conv, start, "fuzz.bvh") else {
        return false;
    };
    let rots = motion_rotations_6d(&m.positions);
    let _ = process_person(&m.positions, &rots);
    true
}

#[test]
fn mutated_bvh_never_panics() {
    let base = smpl_bvh_string(&common::synthetic_motion(6, 0.2), 30.0);
    assert!(bvh_chain(&base), "the unmutated file must convert");
    let mut rng = SeededRng::new(2024);
    let mut accepted = 0;
    for case in 0..CASES {
        let text = mutate_text(&base, &mut rng);
        let r = std::panic::catch_unwind(|| bvh_chain(&text));
        match r {
            Ok(ok) => accepted += usize::from(ok),
            Err(_) => panic!("case {case} panicked on:\n{text}"),
        }
    }
    println!("bvh fuzz: {CASES} cases, {accepted} still valid after mutation");
    assert!(accepted > 0 && accepted < CASES);
}

fn npy_chain(bytes: &[u8]) -> bool {
    let Ok(a) = parse_npy(bytes, "fuzz.npy") else {
        return false;
    };
    let Ok(m) = person_from_array(&a, "fuzz.npy") else {
        return false;
    };
    let _ = process_person(&m.positions, m.rotations.as_deref().unwrap_or(&[]));
    true
}

#[test]
fn mutated_npy_never_panics() {
    let vals: Vec<f32> = (0..5 * 192).map(|i| (i as f32 * 0.37).sin()).collect();
    let bases = [
        encode_npy_f32(&[5, 192], &vals),
        encode_npy_f32(&[4, 492], &vec![0.25; 4 * 492]),
    ];
    let mut rng = SeededRng::new(99);
    let mut accepted = 0;
    for base in &bases {
        assert!(npy_chain(base));
        for case in 0..CASES {
            let bytes = mutate_bytes(base, &mut rng);
            match std::panic::catch_unwind(|| npy_chain(&bytes)) {
                Ok(ok) => accepted += usize::from(ok),
                Err(_) => panic!(
                    "case {case} panicked on {} bytes: {:?}",
                    bytes.len(),
                    &bytes[..bytes.len().min(128)]
                ),
            }
        }
    }
    println!(
        "npy fuzz: {} cases, {accepted} still valid after mutation",
        2 * CASES
    );
    assert!(accepted > 0 && accepted < 2 * CASES);
}
