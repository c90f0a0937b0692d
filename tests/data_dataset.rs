//! Datasets: normalisation statistics, the run sampler, augmentations, splits, tensors.

mod data_support;
use data_support as common;

use hint::hint::canonical::{H, K};
use hint::hint::dataset::{
    batch, split_of_trial, Clip, MotionSource, NormStats, Split, WindowSampler,
};
use hint::hint::features::D;
use hint::hint::retarget::floor_person;
use hint::hint::skeleton::{PersonMotion, Scene};

fn clip(frames: usize, phase: f32, persons: usize) -> Clip {
    let persons = (0..persons)
        .map(|k| {
            let mut m = PersonMotion::from_positions(common::synthetic_motion(
                frames,
                phase + 1.7 * k as f32,
            ));
            floor_person(&mut m);
            m
        })
        .collect();
    Clip::new(Scene {
        id: format!("c{phase}"),
        persons,
        fps: 30.0,
        captions: vec!["walk to the left".into(), "wave".into()],
    })
}

#[test]
fn statistics_are_symmetric_serialisable_and_invert() {
    let clips = vec![clip(120, 0.0, 2), clip(90, 3.0, 2)];
    let stats = NormStats::compute(&clips);
    assert_eq!((stats.mean.len(), stats.std.len()), (D, D));
    // Mirrored copies are included, so left and right hips have opposite mean x.
    assert!(
        (stats.mean[3] + stats.mean[6]).abs() < 1e-5,
        "{} {}",
        stats.mean[3],
        stats.mean[6]
    );
    assert!(
        stats.mean[0].abs() < 1e-5,
        "pelvis x mean {}",
        stats.mean[0]
    );
    let path = common::temp_dir("stats").join("stats.json");
    stats.save(&path).unwrap();
    assert_eq!(NormStats::load(&path).unwrap(), stats);
    std::fs::write(&path, "{\"mean\": [1.0], \"std\": [1.0]}").unwrap();
    assert!(NormStats::load(&path).unwrap_err().contains("262"));
    let w = clips[0].window(0);
    let mut x = w.persons[0].features.clone();
    stats.normalize(&mut x);
    stats.denormalize(&mut x);
    let e = x
        .iter()
        .zip(&w.persons[0].features)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(e < 1e-4);
}

#[test]
fn sampler_yields_consecutive_windows_deterministically() {
    let clips = vec![clip(150, 0.0, 2), clip(200, 1.0, 2)];
    let stats = NormStats::compute(&clips);
    let mut a = WindowSampler::new(clips.clone(), 3, true, 42).unwrap();
    let mut b = WindowSampler::new(clips.clone(), 3, true, 42).unwrap();
    let mut c = WindowSampler::new(clips.clone(), 3, true, 43).unwrap();
    for _ in 0..5 {
        let (wa, _) = a.next_run();
        let (wb, _) = b.next_run();
        assert_eq!(wa.len(), 3);
        for k in 0..3 {
            assert_eq!(wa[k].persons[0].features, wb[k].persons[0].features);
        }
        for k in 0..2 {
            assert_eq!(wa[k + 1].start, wa[k].start + K);
            // Window k+1's history is the tail of window k: map both back to the world.
            for p in 0..2 {
                let back_next = wa[k + 1].persons[p]
                    .transform
                    .inverse()
                    .apply_poses(&wa[k + 1].persons[p].positions[..H]);
                let back_prev = wa[k].persons[p]
                    .transform
                    .inverse()
                    .apply_poses(&wa[k].persons[p].positions[K..K + H]);
                for (x, y) in back_next.iter().zip(&back_prev) {
                    for j in 0..22 {
                        assert!((x[j] - y[j]).length() < 1e-4);
                    }
                }
            }
        }
    }
    let ba = a.next_batches(4, &stats);
    let bc = c.next_batches(4, &stats);
    assert_eq!(ba.len(), 3);
    assert_eq!(ba[0].history.shape(), &[4, 2, H, D]);
    assert_eq!(ba[0].future.shape(), &[4, 2, K, D]);
    assert_eq!(ba[0].partner_history.shape(), &[4, 2, 2, H, D]);
    assert_eq!(ba[0].relative.shape(), &[4, 2, 2, 9]);
    assert_ne!(
        ba[0].future.data(),
        bc[0].future.data(),
        "another seed gives other samples"
    );
    assert!(WindowSampler::new(vec![clip(30, 0.0, 2)], 3, false, 1).is_err());
}

#[test]
fn person_swap_and_mirror_follow_intergen() {
    let c = clip(60, 0.5, 3);
    let w = c.window(0);
    let swapped = c.reordered(&[1, 0, 2]).window(0);
    assert!(swapped.relative[0][1].max_diff(&w.relative[1][0]) < 1e-6);
    assert_eq!(swapped.persons[0].features, w.persons[1].features);
    let m = c.mirrored();
    assert_eq!(m.scene.captions[0], "walk to the right");
    assert_eq!(
        hint::hint::features::mirror_caption("turn counterclockwise, then clockwise"),
        "turn clockwise, then counterclockwise"
    );
    // Batches of three-person windows have N = 3 everywhere.
    let stats = NormStats::compute(std::slice::from_ref(&c));
    let b = batch(&[(w, "x".into())], &stats);
    assert_eq!(b.partner_history.shape(), &[1, 3, 3, H, D]);
}

#[test]
fn trial_split_is_deterministic_disjoint_and_complete() {
    let counts = (0..23).map(split_of_trial).fold([0; 3], |mut a, s| {
        a[s as usize] += 1;
        a
    });
    assert_eq!(counts, [19, 2, 2]);
    let Some(root) = common::real_data("cmu-salsa") else {
        return;
    };
    let src = MotionSource::open(&root).unwrap();
    let all = src.all_ids().unwrap();
    let mut seen: Vec<String> = Vec::new();
    for s in [Split::Train, Split::Val, Split::Test] {
        let ids = src.split_ids(s).unwrap();
        assert!(!ids.is_empty(), "{s:?} empty");
        assert_eq!(ids, src.split_ids(s).unwrap());
        seen.extend(ids);
    }
    seen.sort();
    let mut all_sorted = all.clone();
    all_sorted.sort();
    assert_eq!(seen, all_sorted);
}

#[test]
fn tiny_stds_are_floored_at_a_quarter_of_their_block_median() {
    use hint::hint::dataset::{floor_stds, STD_FLOOR_FRACTION};
    use hint::hint::features::{ROT, VEL};
    // Two persons' widths: blocks are floored per person.
    let mut std: Vec<f32> = (0..2 * D).map(|k| 0.1 + 0.001 * (k % D) as f32).collect();
    std[ROT + 12] = 0.008;
    std[D + VEL + 1] = 1e-3;
    let before = std.clone();
    floor_stds(&mut std);
    let median = |a: usize, b: usize, s: &[f32]| {
        let mut v = s[a..b].to_vec();
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let rot_floor = STD_FLOOR_FRACTION * median(ROT, ROT + 126, &before);
    assert!(
        (std[ROT + 12] - rot_floor).abs() < 1e-7,
        "{}",
        std[ROT + 12]
    );
    let vel_floor = STD_FLOOR_FRACTION * median(D + VEL, D + ROT, &before);
    assert!((std[D + VEL + 1] - vel_floor).abs() < 1e-7);
    let changed = std.iter().zip(&before).filter(|(a, b)| a != b).count();
    assert_eq!(changed, 2, "ordinary channels are untouched");
}

#[test]
fn median_bone_lengths_recover_the_body_of_the_data() {
    use hint::hint::dataset::median_bone_lengths;
    use hint::hint::skeleton::{bone_lengths, PARENTS};
    let rest = hint::hint::generate::rest_pose();
    // 40 frames of the rest pose walking forward, with every fifth frame's left
    // forearm stretched by 5 cm: the median ignores the outliers.
    let poses: Vec<_> = (0..40)
        .map(|t| {
            let mut p = rest.map(|v| v + glam::Vec3::new(0.0, 0.0, 0.03 * t as f32));
            if t % 5 == 0 {
                let (elbow, wrist) = (18, 20);
                let d = (p[wrist] - p[elbow]).normalize();
                p[wrist] += 0.05 * d;
            }
            p
        })
        .collect();
    let m = PersonMotion::from_positions(poses);
    let c = Clip::new(Scene {
        id: "rest".into(),
        persons: vec![m.clone(), m],
        fps: 30.0,
        captions: vec![],
    });
    let got = median_bone_lengths(&[c]);
    let want = bone_lengths(&rest);
    assert_eq!(got[0], 0.0);
    for j in 1..22 {
        assert!(
            (got[j] - want[j - 1]).abs() < 1e-5,
            "joint {j} (parent {}): {} vs {}",
            PARENTS[j],
            got[j],
            want[j - 1]
        );
    }
}
