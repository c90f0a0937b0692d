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

/// `meta.source` of the fixture, e.g. "60_10_scaled.bvh + 61_10_scaled.bvh, frames
/// 121:243:2, scale 1.6": file names, raw BVH frame range and step, scale.
/// (files, (first, end, step), scale).
type Source = (Vec<String>, (usize, usize, usize), f32);

fn parse_source(meta: &str) -> Option<Source> {
    let (files, rest) = meta.split_once(", frames ")?;
    let (range, scale) = rest.split_once(", scale ")?;
    let r: Vec<usize> = range
        .split(':')
        .map(|s| s.trim().parse().ok())
        .collect::<Option<_>>()?;
    let files = files.split('+').map(|f| f.trim().to_string()).collect();
    Some((
        files,
        (*r.first()?, *r.get(1)?, *r.get(2)?),
        scale.trim().parse().ok()?,
    ))
}

#[test]
fn bvh_reader_and_daz_mapping_reproduce_the_fixture_positions() {
    use hint::hint::features::yup_to_zup;
    use hint::hint::io::bvh::Bvh;
    use hint::hint::retarget::daz_mapping;
    let fx = fixture();
    let Some((files, (a, b, step), scale)) = fx["meta"]["source"].as_str().and_then(parse_source)
    else {
        println!(
            "skipping: fixture source {:?} is not a salsa BVH range",
            fx["meta"]["source"]
        );
        return;
    };
    let Some(root) = common_data() else { return };
    let mut worst = 0.0f32;
    for (file, key) in files
        .iter()
        .zip(["person1_positions_zup", "person2_positions_zup"])
    {
        let subject = file.split('_').next().unwrap_or("");
        let Ok(bvh) = Bvh::read(&root.join(subject).join(file)) else {
            println!("skipping: {file} is not in {}", root.display());
            return;
        };
        let reference = floats(&fx, key);
        let mapping = daz_mapping();
        for (k, t) in (a..b).step_by(step).enumerate() {
            let pose = mapping.apply(&bvh, &bvh.fk_frame(t));
            for j in 0..J {
                let ours = yup_to_zup(pose[j] * scale);
                let r = Vec3::from_slice(&reference[(k * J + j) * 3..(k * J + j) * 3 + 3]);
                worst = worst.max((ours - r).length());
            }
        }
    }
    println!("fixture positions from our BVH reader + Daz mapping: max error {worst:.2e} m");
    assert!(worst < 1e-5, "{worst}");
}

fn common_data() -> Option<std::path::PathBuf> {
    let base = std::env::var("HINT_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| {
            std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
        });
    let p = base.join("cmu-salsa");
    if p.is_dir() {
        Some(p)
    } else {
        println!("skipping: real data {} is absent", p.display());
        None
    }
}
