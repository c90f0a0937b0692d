//! Parity of the 262-d features and the two-person transform with InterGen's reference
//! numbers (`tests/fixtures/interhuman-features.json`, or `HINT_FEATURE_FIXTURE`).

use glam::Vec3;
use hint::hint::features::{process_person, relative_angle_xz, two_person_features, zup_to_yup};
use hint::hint::skeleton::{Pose, J};
use serde_json::Value;

const TOL: f32 = 1e-5;

fn fixture() -> Value {
    let path = std::env::var("HINT_FEATURE_FIXTURE").unwrap_or_else(|_| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/interhuman-features.json"
        )
        .to_string()
    });
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn floats(v: &Value, key: &str) -> Vec<f32> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("fixture lacks {key}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn poses_zup(flat: &[f32]) -> Vec<Pose> {
    flat.chunks_exact(J * 3)
        .map(|f| {
            let mut p = [Vec3::ZERO; J];
            for j in 0..J {
                p[j] = zup_to_yup(Vec3::from_slice(&f[j * 3..j * 3 + 3]));
            }
            p
        })
        .collect()
}

/// Largest absolute difference, or an error naming the first index beyond `TOL`.
fn compare(name: &str, ours: &[f32], reference: &[f32]) -> Result<f32, String> {
    if ours.len() != reference.len() {
        return Err(format!(
            "{name}: {} values vs {} in the fixture",
            ours.len(),
            reference.len()
        ));
    }
    let mut worst = 0.0f32;
    for (i, (a, b)) in ours.iter().zip(reference).enumerate() {
        let d = (a - b).abs();
        if d > TOL {
            return Err(format!("{name}[{i}]: ours {a} vs reference {b}"));
        }
        worst = worst.max(d);
    }
    Ok(worst)
}

struct Computed {
    f1: Vec<f32>,
    f2_own: Vec<f32>,
    f2_in_1: Vec<f32>,
    rel: Vec<f32>,
    q1: Vec<f32>,
    q2: Vec<f32>,
}

fn compute(fx: &Value) -> Computed {
    let p1 = poses_zup(&floats(fx, "person1_positions_zup"));
    let p2 = poses_zup(&floats(fx, "person2_positions_zup"));
    let a = process_person(&p1, &[]);
    let b = process_person(&p2, &[]);
    let rel = relative_angle_xz(&a, &b);
    let (f1, f2_in_1, rel2) = two_person_features((&p1, &[]), (&p2, &[]));
    assert_eq!(rel, rel2);
    let wxyz = |q: glam::Quat| vec![q.w, q.x, q.y, q.z];
    Computed {
        f1,
        f2_own: b.features,
        f2_in_1,
        rel: rel.to_vec(),
        q1: wxyz(a.root_quat),
        q2: wxyz(b.root_quat),
    }
}

fn check_all(c: &Computed, fx: &Value) -> Result<f32, String> {
    let mut worst = 0.0f32;
    for (name, ours) in [
        ("person1_features", &c.f1),
        ("person2_features_own_frame", &c.f2_own),
        ("person2_features_in_person1_frame", &c.f2_in_1),
        ("relative_angle_xz", &c.rel),
        ("person1_root_quat_wxyz", &c.q1),
        ("person2_root_quat_wxyz", &c.q2),
    ] {
        worst = worst.max(compare(name, ours, &floats(fx, name))?);
    }
    Ok(worst)
}

#[test]
fn features_match_the_reference_to_1e5() {
    let fx = fixture();
    let c = compute(&fx);
    let worst = check_all(&c, &fx).unwrap_or_else(|e| panic!("{e}"));
    println!("feature fixture: max abs error {worst:.3e}");
}

#[test]
fn a_reference_value_perturbed_by_1e3_is_caught() {
    let fx = fixture();
    let c = compute(&fx);
    // Perturb one value in each compared array in turn: the check must fail every time.
    for key in [
        "person1_features",
        "person2_features_own_frame",
        "person2_features_in_person1_frame",
        "relative_angle_xz",
    ] {
        let mut bad = fx.clone();
        let arr = bad[key].as_array_mut().unwrap();
        let i = arr.len() / 3;
        let v = arr[i].as_f64().unwrap();
        arr[i] = Value::from(v + 1e-3);
        let r = check_all(&c, &bad);
        assert!(r.is_err(), "perturbing {key}[{i}] by 1e-3 was not detected");
        assert!(r.unwrap_err().contains(key));
    }
}
