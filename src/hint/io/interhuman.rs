//! The InterHuman folder layout (METHOD-NOTES §3.1), read and written:
//!
//! ```text
//! <root>/motions_processed/person1/<id>.npy   [T, W] float, Z-up, 30 fps
//! <root>/motions_processed/person2/<id>.npy   (person3/, ... for N > 2 persons)
//! <root>/annots/<id>.txt                      one caption per line
//! <root>/split/{train,val,test}.txt           one id per line
//! <root>/ignore_list.txt                      ids to skip (optional)
//! ```
//!
//! Columns of a motion row: `0..66` the 22 body joint positions (x, y, z per joint),
//! `186..312` the 6D rotations of joints 1..21 (InterGen keeps exactly these 192 columns).
//! A compact `W = 192` file stores `[positions | rotations]` directly. The writer emits
//! InterGen's full width `W = 492`, zero outside the two blocks it owns, so InterGen's
//! own loader reads its output.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::features::{yup_to_zup, zup_to_yup};
use crate::hint::io::npy::{read_npy, write_npy_f32, NpyArray};
use crate::hint::io::write_atomic;
use crate::hint::skeleton::{PersonMotion, Pose, Scene, J};
use glam::Vec3;
use std::path::{Path, PathBuf};

/// InterHuman's frame rate.
pub const FPS: f32 = 30.0;
/// Full row width written by [`write_scene`].
pub const FULL_WIDTH: usize = 492;
/// First column of the rotation block in full-width rows.
pub const ROT_COL: usize = 186;

/// An opened InterHuman-layout folder.
#[derive(Clone, Debug)]
pub struct InterHumanFolder {
    /// The folder.
    pub root: PathBuf,
    /// Number of person folders (`person1..personN`).
    pub persons: usize,
}

impl InterHumanFolder {
    /// Opens `root`, checking that `motions_processed/person1` and `person2` exist.
    pub fn open(root: &Path) -> Result<InterHumanFolder, String> {
        let mp = root.join("motions_processed");
        let mut persons = 0;
        while mp.join(format!("person{}", persons + 1)).is_dir() {
            persons += 1;
        }
        if persons < 2 {
            return Err(format!(
                "{}: not an InterHuman folder: needs motions_processed/person1 and person2 (found {persons} person folders)",
                root.display()
            ));
        }
        Ok(InterHumanFolder {
            root: root.to_path_buf(),
            persons,
        })
    }

    /// Every clip id present for person 1, sorted.
    pub fn ids(&self) -> Result<Vec<String>, String> {
        let dir = self.root.join("motions_processed/person1");
        let rd =
            std::fs::read_dir(&dir).map_err(|e| format!("{}: cannot list: {e}", dir.display()))?;
        let mut ids: Vec<String> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_string_lossy()
                    .strip_suffix(".npy")
                    .map(str::to_string)
            })
            .collect();
        ids.sort();
        Ok(ids)
    }

    /// Ids listed in `split/<name>.txt` (or `<name>.txt` at the root, as InterGen reads
    /// it), minus `ignore_list.txt`.
    pub fn split(&self, name: &str) -> Result<Vec<String>, String> {
        let a = self.root.join("split").join(format!("{name}.txt"));
        let b = self.root.join(format!("{name}.txt"));
        let path = if a.is_file() {
            a
        } else if b.is_file() {
            b
        } else {
            return Err(format!(
                "{}: missing split file (looked for split/{name}.txt and {name}.txt)",
                self.root.display()
            ));
        };
        let ignore = self.ignore_list()?;
        Ok(read_lines(&path)?
            .into_iter()
            .filter(|id| !ignore.contains(id))
            .collect())
    }

    /// Ids in `ignore_list.txt` (empty when the file is absent).
    pub fn ignore_list(&self) -> Result<Vec<String>, String> {
        let p = self.root.join("ignore_list.txt");
        if p.is_file() {
            read_lines(&p)
        } else {
            Ok(Vec::new())
        }
    }

    /// Loads clip `id` as a [`Scene`] (Y-up metres, each person floored at its lowest joint).
    pub fn load(&self, id: &str) -> Result<Scene, String> {
        let mut persons = Vec::new();
        for k in 1..=self.persons {
            let p = self
                .root
                .join(format!("motions_processed/person{k}/{id}.npy"));
            persons.push(read_person(&p)?);
        }
        let annot = self.root.join("annots").join(format!("{id}.txt"));
        if !annot.is_file() {
            return Err(format!(
                "{}: missing caption file for clip {id}",
                annot.display()
            ));
        }
        let captions = read_lines(&annot)?;
        let scene = Scene {
            id: id.to_string(),
            persons,
            fps: FPS,
            captions,
        };
        scene.validate(
            &self
                .root
                .join(format!("motions_processed/*/{id}.npy"))
                .display()
                .to_string(),
        )?;
        Ok(scene)
    }
}

fn read_lines(path: &Path) -> Result<Vec<String>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    Ok(text
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect())
}

/// Reads one person's `[T, W]` motion file.
pub fn read_person(path: &Path) -> Result<PersonMotion, String> {
    person_from_array(&read_npy(path)?, &path.display().to_string())
}

/// Interprets a decoded `[T, W]` array as one person's motion (`what` names the source).
pub fn person_from_array(a: &NpyArray, what: &str) -> Result<PersonMotion, String> {
    if a.shape.len() != 2 {
        return Err(format!(
            "{what}: expected a [T, W] array, found shape {:?}",
            a.shape
        ));
    }
    let (t, w) = (a.shape[0], a.shape[1]);
    let rot_at = match w {
        192 => 66,
        w if w >= ROT_COL + 126 => ROT_COL,
        _ => {
            return Err(format!(
                "{what}: rows have {w} columns; expected 192 (compact) or at least {} (InterHuman)",
                ROT_COL + 126
            ))
        }
    };
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "{what}: value at row {} column {} is not finite",
            i / w,
            i % w
        ));
    }
    let mut positions = Vec::with_capacity(t);
    let mut rotations = Vec::with_capacity(t);
    for row in a.data.chunks_exact(w) {
        let mut p = [Vec3::ZERO; J];
        for (j, v) in p.iter_mut().enumerate() {
            *v = zup_to_yup(Vec3::from_slice(&row[j * 3..j * 3 + 3]));
        }
        positions.push(p);
        let mut r = [0.0f32; 126];
        r.copy_from_slice(&row[rot_at..rot_at + 126]);
        rotations.push(r);
    }
    let mut m = PersonMotion {
        positions,
        rotations: Some(rotations),
    };
    crate::hint::retarget::floor_person(&mut m);
    Ok(m)
}

/// Writes one person's motion as a full-width InterHuman row file. Rotations absent from
/// `m` are derived with [`crate::hint::rotations::motion_rotations_6d`].
pub fn write_person(path: &Path, m: &PersonMotion) -> Result<(), String> {
    let derived;
    let rots: &[[f32; 126]] = match &m.rotations {
        Some(r) => r,
        None => {
            derived = crate::hint::rotations::motion_rotations_6d(&m.positions);
            &derived
        }
    };
    let mut data = vec![0.0f32; m.frames() * FULL_WIDTH];
    for (t, (p, r)) in m.positions.iter().zip(rots).enumerate() {
        let row = &mut data[t * FULL_WIDTH..(t + 1) * FULL_WIDTH];
        for j in 0..J {
            row[j * 3..j * 3 + 3].copy_from_slice(&yup_to_zup(p[j]).to_array());
        }
        row[ROT_COL..ROT_COL + 126].copy_from_slice(r);
    }
    write_npy_f32(path, &[m.frames(), FULL_WIDTH], &data)
}

/// Writes a scene into an InterHuman-layout folder (motions and captions).
pub fn write_scene(root: &Path, scene: &Scene) -> Result<(), String> {
    scene.validate(&scene.id)?;
    for (k, p) in scene.persons.iter().enumerate() {
        write_person(
            &root.join(format!(
                "motions_processed/person{}/{}.npy",
                k + 1,
                scene.id
            )),
            p,
        )?;
    }
    let mut text = scene.captions.join("\n");
    text.push('\n');
    write_atomic(
        &root.join("annots").join(format!("{}.txt", scene.id)),
        text.as_bytes(),
    )
}

/// Writes `split/<name>.txt` with one id per line.
pub fn write_split(root: &Path, name: &str, ids: &[String]) -> Result<(), String> {
    let mut text = ids.join("\n");
    text.push('\n');
    write_atomic(
        &root.join("split").join(format!("{name}.txt")),
        text.as_bytes(),
    )
}

/// Positions of a scene's person as Z-up rows (for tests and exporters).
pub fn zup_rows(poses: &[Pose]) -> Vec<f32> {
    poses
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| yup_to_zup(*v).to_array()))
        .collect()
}
