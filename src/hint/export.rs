//! Writing a generated scene: one InterHuman-layout `.npy` per person (`[T, 492]`,
//! Z-up, what InterGen's loader reads; [`crate::hint::io::interhuman`]), one BVH per
//! person ([`crate::hint::io::bvh_write`]), and the self-contained HTML viewer
//! ([`crate::hint::viewer`]). Every file is written to a temporary name and renamed.
//!
//! Output folder layout: `person1.npy`, `person2.npy`, …, `person1.bvh`, …, `viewer.html`,
//! `scene.json` (frame rate, the window layout, per-segment captions and frame ranges).

use crate::hint::io::bvh_write::write_smpl_bvh;
use crate::hint::io::interhuman::write_person;
use crate::hint::skeleton::{PersonMotion, Pose};
use crate::hint::viewer::viewer_html;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One caption and the frames it drove (`start..end`, scene frame numbers).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Segment {
    /// The caption.
    pub caption: String,
    /// First frame.
    pub start: usize,
    /// One past the last frame.
    pub end: usize,
}

/// A generated scene in world space (Y-up metres).
#[derive(Clone, Debug)]
pub struct GeneratedScene {
    /// `persons[i]` = person i's frames.
    pub persons: Vec<Vec<Pose>>,
    /// Frame rate.
    pub fps: f32,
    /// The text segments in order.
    pub segments: Vec<Segment>,
}

/// Writes the scene into `dir` (created if needed); returns the written paths.
pub fn write_scene(dir: &Path, scene: &GeneratedScene) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: cannot create: {e}", dir.display()))?;
    let mut written = Vec::new();
    for (i, poses) in scene.persons.iter().enumerate() {
        let npy = dir.join(format!("person{}.npy", i + 1));
        write_person(&npy, &PersonMotion::from_positions(poses.clone()))?;
        written.push(npy);
        let bvh = dir.join(format!("person{}.bvh", i + 1));
        write_smpl_bvh(&bvh, poses, scene.fps)?;
        written.push(bvh);
    }
    let html = dir.join("viewer.html");
    crate::hint::io::write_atomic(&html, viewer_html(scene).as_bytes())?;
    written.push(html);
    #[derive(Serialize)]
    struct Meta<'a> {
        fps: f32,
        persons: usize,
        frames: usize,
        /// The start pose's frames before the first generated window (H).
        history_frames: usize,
        /// Frames per generated window (K): window seams fall at
        /// `history_frames + m · window_frames`.
        window_frames: usize,
        segments: &'a [Segment],
    }
    let meta = Meta {
        fps: scene.fps,
        persons: scene.persons.len(),
        frames: scene.persons.first().map_or(0, Vec::len),
        history_frames: crate::hint::canonical::H,
        window_frames: crate::hint::canonical::K,
        segments: &scene.segments,
    };
    let json = serde_json::to_string_pretty(&meta).map_err(|e| format!("scene.json: {e}"))?;
    let path = dir.join("scene.json");
    crate::hint::io::write_atomic(&path, json.as_bytes())?;
    written.push(path);
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::generate::rest_histories;
    use crate::hint::io::interhuman::read_person;

    #[test]
    fn scene_round_trips_through_npy() {
        let dir = std::env::temp_dir().join(format!("hint-export-{}", std::process::id()));
        let persons: Vec<Vec<Pose>> = rest_histories(3, 0.7);
        let scene = GeneratedScene {
            persons: persons.clone(),
            fps: 30.0,
            segments: vec![Segment {
                caption: "wave".into(),
                start: 0,
                end: 5,
            }],
        };
        let files = write_scene(&dir, &scene).unwrap();
        assert_eq!(files.len(), 3 * 2 + 2);
        let back = read_person(&dir.join("person3.npy")).unwrap();
        for (a, b) in back.positions.iter().zip(&persons[2]) {
            for j in 0..a.len() {
                assert!((a[j] - b[j]).length() < 1e-5);
            }
        }
        let html = std::fs::read_to_string(dir.join("viewer.html")).unwrap();
        assert!(html.contains("<canvas") && html.contains("wave"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
