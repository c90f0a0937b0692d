//! The InterHuman layout on a tiny folder the test writes; npy variants and bad inputs;
//! an InterHuman folder and a BVH-pair folder as interchangeable sources.

mod data_support;
use data_support as common;

use hint::hint::data_cli::{run, DataCommand};
use hint::hint::dataset::{MotionSource, Split};
use hint::hint::io::bvh_pairs::{PairsDescription, TakeDescription, DESCRIPTION_FILE};
use hint::hint::io::bvh_write::smpl_bvh_string;
use hint::hint::io::interhuman::{write_scene, write_split, zup_rows, InterHumanFolder};
use hint::hint::retarget::{floor_person, BvhConversion, Units};
use hint::hint::skeleton::{PersonMotion, Scene};
use std::path::Path;

fn scene(id: &str, frames: usize, phase: f32) -> Scene {
    let persons = (0..2)
        .map(|k| {
            let mut m =
                PersonMotion::from_positions(common::synthetic_motion(frames, phase + k as f32));
            floor_person(&mut m);
            m
        })
        .collect();
    Scene {
        id: id.into(),
        persons,
        fps: 30.0,
        captions: vec![
            format!("{id} one"),
            format!("{id} two"),
            format!("{id} three"),
        ],
    }
}

/// Hand-made npy bytes: version, dtype, values as f64 written in that dtype.
fn npy_bytes(version: u8, descr: &str, shape: &str, values: &[f64]) -> Vec<u8> {
    let h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}\n");
    let mut out = b"\x93NUMPY".to_vec();
    out.extend_from_slice(&[version, 0]);
    if version == 1 {
        out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(h.as_bytes());
    for v in values {
        match descr {
            "<f8" => out.extend_from_slice(&v.to_le_bytes()),
            "<i4" => out.extend_from_slice(&(*v as i32).to_le_bytes()),
            _ => out.extend_from_slice(&(*v as f32).to_le_bytes()),
        }
    }
    out
}

fn compact_rows(m: &PersonMotion) -> Vec<f64> {
    // W = 192: [positions | rotations]; rotations zero here.
    let pos = zup_rows(&m.positions);
    let mut out = Vec::new();
    for t in 0..m.frames() {
        out.extend(pos[t * 66..(t + 1) * 66].iter().map(|&v| v as f64));
        out.extend(std::iter::repeat_n(0.0, 126));
    }
    out
}

fn build_folder(root: &Path) -> Vec<Scene> {
    let scenes = vec![
        scene("1001", 50, 0.0),
        scene("1002", 45, 2.0),
        scene("1003", 60, 4.0),
    ];
    for s in &scenes[..2] {
        write_scene(root, s).unwrap();
    }
    // Clip 1003 by hand: person 1 as f64 version 2, person 2 as f32 version 3, compact width.
    let s = &scenes[2];
    let t = s.frames();
    for (k, (v, d)) in [(2u8, "<f8"), (3u8, "<f4")].iter().enumerate() {
        let dir = root.join(format!("motions_processed/person{}", k + 1));
        std::fs::write(
            dir.join("1003.npy"),
            npy_bytes(*v, d, &format!("({t}, 192)"), &compact_rows(&s.persons[k])),
        )
        .unwrap();
    }
    std::fs::write(root.join("annots/1003.txt"), s.captions.join("\n")).unwrap();
    write_split(root, "train", &["1001".into(), "1003".into()]).unwrap();
    write_split(root, "val", &["1002".into()]).unwrap();
    write_split(root, "test", &[]).unwrap();
    std::fs::write(root.join("ignore_list.txt"), "1003\n").unwrap();
    scenes
}

#[test]
fn tiny_interhuman_folder_loads_exactly() {
    let root = common::temp_dir("interhuman-tiny");
    let scenes = build_folder(&root);
    let f = InterHumanFolder::open(&root).unwrap();
    assert_eq!(f.persons, 2);
    assert_eq!(f.ids().unwrap(), vec!["1001", "1002", "1003"]);
    assert_eq!(
        f.split("train").unwrap(),
        vec!["1001"],
        "ignore_list must drop 1003"
    );
    for s in &scenes {
        let got = f.load(&s.id).unwrap();
        assert_eq!(got.captions, s.captions);
        assert_eq!(got.frames(), s.frames());
        for (a, b) in got.persons.iter().zip(&s.persons) {
            for (p, q) in a.positions.iter().zip(&b.positions) {
                for j in 0..22 {
                    assert!((p[j] - q[j]).length() < 1e-5, "clip {} joint {j}", s.id);
                }
            }
        }
    }
}

#[test]
fn bad_interhuman_inputs_are_named() {
    let root = common::temp_dir("interhuman-bad");
    build_folder(&root);
    let f = InterHumanFolder::open(&root).unwrap();
    let p1 = root.join("motions_processed/person1");
    // Missing captions.
    std::fs::remove_file(root.join("annots/1002.txt")).unwrap();
    let e = f.load("1002").unwrap_err();
    assert!(
        e.contains("1002.txt") && e.contains("missing caption"),
        "{e}"
    );
    // Wrong dtype, wrong rank, wrong width, Fortran order, big-endian.
    for (bytes, want) in [
        (npy_bytes(1, "<i4", "(10, 192)", &[0.0; 1920]), "dtype"),
        (npy_bytes(1, "<f4", "(1920,)", &[0.0; 1920]), "[T, W]"),
        (npy_bytes(1, "<f4", "(10, 100)", &[0.0; 1000]), "columns"),
        (npy_bytes(1, ">f4", "(10, 192)", &[0.0; 1920]), "big-endian"),
        (npy_bytes(1, "<f4", "(10, 192)", &[0.0; 1919]), "payload"),
        (
            npy_bytes(1, "<f4", "(1, 192)", &[f64::NAN; 192]),
            "not finite",
        ),
    ] {
        std::fs::write(p1.join("1001.npy"), bytes).unwrap();
        let e = f.load("1001").unwrap_err();
        assert!(
            e.contains("person1/1001.npy") && e.contains(want),
            "expected {want:?}: {e}"
        );
    }
    let mut fortran = npy_bytes(1, "<f4", "(10, 192)", &[0.0; 1920]);
    let at = fortran.windows(5).position(|w| w == b"False").unwrap();
    fortran[at..at + 5].copy_from_slice(b"True ");
    std::fs::write(p1.join("1001.npy"), fortran).unwrap();
    assert!(f.load("1001").unwrap_err().contains("Fortran"));
    // Persons of different lengths.
    let short = scene("x", 30, 0.0);
    hint::hint::io::interhuman::write_person(&p1.join("1001.npy"), &short.persons[0]).unwrap();
    let e = f.load("1001").unwrap_err();
    assert!(e.contains("different frame counts"), "{e}");
    // Missing split.
    std::fs::remove_file(root.join("split/test.txt")).unwrap();
    assert!(f.split("test").unwrap_err().contains("missing split"));
    assert!(InterHumanFolder::open(&root.join("annots"))
        .unwrap_err()
        .contains("not an InterHuman folder"));
}

fn write_pair_folder(root: &Path) {
    let mut takes = Vec::new();
    for (k, frames) in [70usize, 64, 90].iter().enumerate() {
        let s = scene(&format!("t{k}"), *frames, k as f32);
        let mut files = Vec::new();
        for (p, m) in s.persons.iter().enumerate() {
            let name = format!("s{p}/t{k}.bvh");
            std::fs::create_dir_all(root.join(format!("s{p}"))).unwrap();
            std::fs::write(root.join(&name), smpl_bvh_string(&m.positions, 30.0)).unwrap();
            files.push(name);
        }
        takes.push(TakeDescription {
            id: s.id.clone(),
            files,
            captions: s.captions.clone(),
            trial: format!("{k:02}"),
        });
    }
    let d = PairsDescription {
        name: "synthetic".into(),
        conversion: BvhConversion {
            family: Some("smpl22".into()),
            drop_first_frame: false,
            units: Units::MetresPerUnit(1.0),
            ..BvhConversion::default()
        },
        takes,
    };
    std::fs::write(
        root.join(DESCRIPTION_FILE),
        serde_json::to_string_pretty(&d).unwrap(),
    )
    .unwrap();
}

fn assert_same_windows(a: &MotionSource, b: &MotionSource) -> usize {
    let ids = a.all_ids().unwrap();
    assert_eq!(ids, b.all_ids().unwrap());
    for split in [Split::Train, Split::Val, Split::Test] {
        assert_eq!(a.split_ids(split).unwrap(), b.split_ids(split).unwrap());
    }
    let mut windows = 0;
    for id in &ids {
        let (ca, cb) = (
            hint::hint::dataset::Clip::new(a.load(id).unwrap()),
            hint::hint::dataset::Clip::new(b.load(id).unwrap()),
        );
        assert_eq!(ca.scene.captions, cb.scene.captions);
        for s in ca.window_starts() {
            let (wa, wb) = (ca.window(s), cb.window(s));
            for (pa, pb) in wa.persons.iter().zip(&wb.persons) {
                let e = pa
                    .features
                    .iter()
                    .zip(&pb.features)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max);
                assert!(e < 1e-4, "clip {id} window {s}: {e}");
            }
            windows += 1;
        }
    }
    windows
}

#[test]
fn bvh_pair_folder_and_its_interhuman_conversion_are_interchangeable() {
    let src = common::temp_dir("pairs-src");
    write_pair_folder(&src);
    let out = common::temp_dir("pairs-out");
    run(DataCommand::Convert {
        input: src.clone(),
        output: out.clone(),
        to: None,
        describe: None,
    })
    .unwrap();
    let a = MotionSource::open(&src).unwrap();
    let b = MotionSource::open(&out).unwrap();
    assert!(matches!(a, MotionSource::BvhPairs(..)) && matches!(b, MotionSource::InterHuman(_)));
    let n = assert_same_windows(&a, &b);
    assert!(n >= 6, "{n} windows compared");
}

#[test]
fn real_cmu_interaction_converts_to_an_equivalent_interhuman_folder() {
    let Some(src) = common::real_data("cmu-interaction") else {
        return;
    };
    let out = common::temp_dir("cmu-interaction-out");
    run(DataCommand::Convert {
        input: src.clone(),
        output: out.clone(),
        to: None,
        describe: None,
    })
    .unwrap();
    let n = assert_same_windows(
        &MotionSource::open(&src).unwrap(),
        &MotionSource::open(&out).unwrap(),
    );
    println!("cmu-interaction: {n} windows identical through the InterHuman layout");
}
