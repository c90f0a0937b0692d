//! BVH: read → 22 joints → write → read round trips, retargeting of the real CMU and
//! Daz skeletons, resampling, and the errors malformed files give.

mod data_support;
use data_support as common;

use hint::hint::io::bvh::Bvh;
use hint::hint::io::bvh_pairs::{PairsDescription, TakeDescription};
use hint::hint::io::bvh_write::smpl_bvh_string;
use hint::hint::retarget::{convert_bvh, kept_range, BvhConversion, Units};
use hint::hint::skeleton::{bone_lengths, Pose, J};

/// Reading back hint's own BVH: no T-pose, no trimming, metres, header fps.
fn reread_conversion() -> BvhConversion {
    BvhConversion {
        family: Some("smpl22".into()),
        fps_override: None,
        drop_first_frame: false,
        trim_stuck_channels: false,
        units: Units::MetresPerUnit(1.0),
        target_fps: 30.0,
    }
}

fn max_error(a: &[Pose], b: &[Pose]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| (0..J).map(move |j| (p[j] - q[j]).length()))
        .fold(0.0, f32::max)
}

fn round_trip(poses: &[Pose]) -> f32 {
    let text = smpl_bvh_string(poses, 30.0);
    let back = Bvh::parse(&text, "written.bvh").unwrap();
    let m = convert_bvh(&back, &reread_conversion(), 0, "written.bvh").unwrap();
    max_error(poses, &m.positions)
}

#[test]
fn synthetic_motion_round_trips_through_bvh_to_1e4_m() {
    let poses = common::synthetic_motion(90, 0.3);
    let e = round_trip(&poses);
    println!("synthetic write/read round trip: max joint error {e:.2e} m");
    assert!(e < 1e-4, "round trip error {e} m");
}

#[test]
fn real_clips_round_trip_through_bvh_to_1e4_m() {
    let Some(root) = common::real_data("") else {
        return;
    };
    for file in [
        "cmu-salsa/60/60_10_scaled.bvh",
        "cmu-interaction/18/18_04.bvh",
    ] {
        let path = root.join(file);
        let bvh = Bvh::read(&path).unwrap();
        let what = path.display().to_string();
        let conv = if file.contains("salsa") {
            BvhConversion {
                fps_override: Some(60.0),
                ..BvhConversion::default()
            }
        } else {
            BvhConversion::default()
        };
        let (start, _) = kept_range(&bvh, &conv, &what).unwrap();
        let m = convert_bvh(&bvh, &conv, start, &what).unwrap();
        let e = round_trip(&m.positions);
        println!(
            "{file}: read → write → read max joint error {e:.2e} m over {} frames",
            m.frames()
        );
        assert!(e < 1e-4, "{file}: round trip error {e} m");
    }
}

#[test]
fn real_skeletons_retarget_with_constant_bones_and_plausible_height() {
    let Some(root) = common::real_data("") else {
        return;
    };
    for dir in ["cmu-salsa", "cmu-interaction"] {
        let d = PairsDescription::detect(&root.join(dir)).unwrap();
        let take: &TakeDescription = &d.takes[0];
        let scene = d.load_take(&root.join(dir), take).unwrap();
        for p in &scene.persons {
            let b0 = bone_lengths(&p.positions[0]);
            for pose in &p.positions {
                let b = bone_lengths(pose);
                for k in 0..J - 1 {
                    assert!(
                        (b[k] - b0[k]).abs() <= 0.01 * b0[k],
                        "{dir}: bone {k} varies"
                    );
                }
            }
            let mean: f32 = p.positions.iter().map(|q| q[0].y).sum::<f32>() / p.frames() as f32;
            assert!(
                (0.75..1.05).contains(&mean),
                "{dir}: mean pelvis height {mean}"
            );
        }
    }
}

#[test]
fn fps_override_changes_the_resampled_length() {
    let Some(root) = common::real_data("cmu-salsa/60/60_10_scaled.bvh") else {
        return;
    };
    let bvh = Bvh::read(&root).unwrap();
    let n = bvh.frames() - 1;
    let header = convert_bvh(&bvh, &BvhConversion::default(), 1, "s").unwrap();
    let over = BvhConversion {
        fps_override: Some(60.0),
        ..BvhConversion::default()
    };
    let sixty = convert_bvh(&bvh, &over, 1, "s").unwrap();
    // 120 fps header: every 4th frame; 60 fps (CMU's listed rate): every 2nd frame.
    assert_eq!(header.frames(), (n - 1) / 4 + 1);
    assert_eq!(sixty.frames(), (n - 1) / 2 + 1);
    // Resampling at an integer ratio picks source frames exactly.
    let direct = convert_bvh(
        &bvh,
        &BvhConversion {
            target_fps: 60.0,
            ..over.clone()
        },
        1,
        "s",
    )
    .unwrap();
    assert!(
        max_error(
            &sixty.positions[..10],
            &direct
                .positions
                .iter()
                .step_by(2)
                .take(10)
                .copied()
                .collect::<Vec<_>>()
        ) < 1e-6
    );
}

const GOOD: &str = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n JOINT Spine\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Yrotation Xrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.0083333\n0 10 0 0 0 0 0 0 0\n0 10 0 5 0 0 0 0 0\n";

#[test]
fn malformed_files_give_errors_naming_file_and_problem() {
    let cases = [
        (GOOD.replace("0 10 0 5 0 0 0 0 0\n", ""), "truncated"),
        (
            GOOD.replace("0 10 0 5 0 0 0 0 0", "0 10 0 5 0 0 0 0"),
            "9 channels",
        ),
        (GOOD.replace("0 10 0 5", "0 inf 0 5"), "non-finite"),
        (GOOD.replace("0 10 0 5", "0 x 0 5"), "not a number"),
        (GOOD.replace("MOTION", "MOTON"), "no MOTION"),
        (
            GOOD.replace("Frame Time: 0.0083333", "Frame Time: 0"),
            "frame time",
        ),
        (GOOD.replace("  End Site", "  Bogus"), "unexpected"),
        (GOOD.replacen("}\n}", "}\n", 1), "unclosed"),
        (
            GOOD.replace(
                "Zrotation Yrotation Xrotation\n  End",
                "Zrotation Yrotation Wrotation\n  End",
            ),
            "unknown channel",
        ),
    ];
    for (text, want) in cases {
        let e = Bvh::parse(&text, "bad.bvh").unwrap_err();
        assert!(
            e.contains("bad.bvh") && e.contains(want),
            "expected {want:?} in {e:?}"
        );
    }
    // A well-formed file of an unknown skeleton: the error lists what each mapping expects.
    let b = Bvh::parse(GOOD, "other.bvh").unwrap();
    let e = convert_bvh(&b, &BvhConversion::default(), 1, "other.bvh").unwrap_err();
    assert!(
        e.contains("other.bvh")
            && e.contains("unknown joint names")
            && e.contains("LeftUpLeg")
            && e.contains("lThigh"),
        "{e}"
    );
}

#[test]
fn persons_with_different_frame_counts_are_rejected() {
    let dir = common::temp_dir("bvh-pairs-mismatch");
    let a = common::synthetic_motion(40, 0.0);
    let b = common::synthetic_motion(41, 1.0);
    std::fs::write(dir.join("a.bvh"), smpl_bvh_string(&a, 30.0)).unwrap();
    std::fs::write(dir.join("b.bvh"), smpl_bvh_string(&b, 30.0)).unwrap();
    let d = PairsDescription {
        name: "t".into(),
        conversion: reread_conversion(),
        takes: vec![TakeDescription {
            id: "x".into(),
            files: vec!["a.bvh".into(), "b.bvh".into()],
            captions: vec![],
            trial: "x".into(),
        }],
    };
    let e = d.load(&dir).unwrap_err();
    assert!(
        e.contains("b.bvh") && e.contains("equal frame counts"),
        "{e}"
    );
}

#[test]
fn real_positions_to_6d_rotations_to_fk_round_trip() {
    use hint::hint::rotations::{fk_from_6d, rotations_6d, RestSkeleton};
    let Some(root) = common::real_data("") else {
        return;
    };
    for (file, fps, tol) in [
        ("cmu-salsa/61/61_10_scaled.bvh", Some(60.0), 1e-4f32),
        ("cmu-interaction/22/22_07.bvh", None, 0.05),
    ] {
        let path = root.join(file);
        let bvh = Bvh::read(&path).unwrap();
        let conv = BvhConversion {
            fps_override: fps,
            ..BvhConversion::default()
        };
        let (start, _) = kept_range(&bvh, &conv, file).unwrap();
        let m = convert_bvh(&bvh, &conv, start, file).unwrap();
        let rest = RestSkeleton::from_pose(&m.positions[0]);
        let mut worst = 0.0f32;
        for p in &m.positions {
            let (root_pos, local) = rest.solve(p);
            let block = rotations_6d(&rest, p);
            let back = fk_from_6d(&rest, root_pos, local[0], &block);
            for j in 0..J {
                worst = worst.max((back[j] - p[j]).length());
            }
        }
        // Salsa's Daz skeleton is rigid in the pelvis and spine3 frames: exact. CMU's hip
        // and collar joints rotate, so rotations alone miss that drift (the BVH writer
        // carries it in position channels).
        println!("{file}: positions → 6D rotations → FK max joint error {worst:.2e} m");
        assert!(worst < tol, "{file}: {worst}");
    }
}

#[test]
fn non_integer_resampling_slerps_and_keeps_bones_rigid() {
    // 30 fps written, read as 45 fps source resampled to 30 fps: ratio 1.5, so every
    // other output frame falls halfway between two source frames.
    let poses = common::synthetic_motion(61, 0.7);
    let b = Bvh::parse(&smpl_bvh_string(&poses, 30.0), "r.bvh").unwrap();
    let conv = BvhConversion {
        fps_override: Some(45.0),
        ..reread_conversion()
    };
    let m = convert_bvh(&b, &conv, 0, "r.bvh").unwrap();
    assert_eq!(m.frames(), 60 * 2 / 3 + 1);
    let b0 = bone_lengths(&poses[0]);
    for (k, p) in m.positions.iter().enumerate() {
        let bl = bone_lengths(p);
        for i in 0..J - 1 {
            assert!(
                (bl[i] - b0[i]).abs() < 1e-4,
                "frame {k} bone {i}: {} vs {}",
                bl[i],
                b0[i]
            );
        }
        if k % 2 == 0 {
            assert!(
                max_error(&[*p], &[poses[k * 3 / 2]]) < 1e-4,
                "frame {k} is a source frame"
            );
        } else {
            let mid = poses[k * 3 / 2][0].lerp(poses[k * 3 / 2 + 1][0], 0.5);
            assert!((p[0] - mid).length() < 1e-4, "root interpolates linearly");
        }
    }
}
