//! A folder of synchronised BVH files, one file per person per take, described by a
//! [`PairsDescription`]: which files form a scene, its captions, its trial id, and how
//! the files are converted ([`BvhConversion`]: frame-rate override, T-pose, trimming,
//! units). The description comes from `hint-dataset.json` in the folder when present;
//! otherwise from the two CMU layouts in `../shared/data` (see [`PairsDescription::detect`]).

use crate::hint::io::bvh::Bvh;
use crate::hint::retarget::{convert_bvh, floor_person, kept_range, BvhConversion};
use crate::hint::skeleton::Scene;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Name of the description file a BVH-pair folder may hold.
pub const DESCRIPTION_FILE: &str = "hint-dataset.json";

/// One scene: its persons' files (relative to the folder), captions and trial id.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TakeDescription {
    /// Scene id (unique in the folder).
    pub id: String,
    /// One BVH per person (N ≥ 2), relative to the folder, sharing one world frame.
    pub files: Vec<String>,
    /// Captions (one per line in InterHuman's `annots/<id>.txt`).
    pub captions: Vec<String>,
    /// Trial identifier that the train/val/test split is keyed on.
    pub trial: String,
}

/// A BVH-pair dataset description.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairsDescription {
    /// Dataset name.
    pub name: String,
    /// How every file is converted.
    pub conversion: BvhConversion,
    /// The scenes.
    pub takes: Vec<TakeDescription>,
}

impl PairsDescription {
    /// The description of the folder `root`: `hint-dataset.json` if present, else the
    /// CMU interaction layout (`PAIRS.tsv`), else the CMU salsa layout (folders `60/` and
    /// `61/` with `NN_NN_scaled.bvh`). Errors name the folder and what is missing.
    pub fn detect(root: &Path) -> Result<PairsDescription, String> {
        let desc = root.join(DESCRIPTION_FILE);
        if desc.is_file() {
            return PairsDescription::read(&desc);
        }
        let tsv = root.join("PAIRS.tsv");
        if tsv.is_file() {
            return cmu_interaction(&tsv);
        }
        if root.join("60").is_dir() && root.join("61").is_dir() {
            return Ok(cmu_salsa(root));
        }
        Err(format!(
            "{}: not a BVH-pair folder: no {DESCRIPTION_FILE}, no PAIRS.tsv, no 60/ and 61/ salsa folders",
            root.display()
        ))
    }

    /// Reads a description file (JSON; the schema is this struct's serde form).
    pub fn read(path: &Path) -> Result<PairsDescription, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        serde_json::from_str(&text)
            .map_err(|e| format!("{}: not a dataset description: {e}", path.display()))
    }

    /// Loads every take as a [`Scene`] (22 joints, metres, Y-up, each person floored).
    pub fn load(&self, root: &Path) -> Result<Vec<Scene>, String> {
        self.takes.iter().map(|t| self.load_take(root, t)).collect()
    }

    /// Loads one take.
    pub fn load_take(&self, root: &Path, take: &TakeDescription) -> Result<Scene, String> {
        if take.files.len() < 2 {
            return Err(format!(
                "{}: take {} lists {} file(s); a scene needs at least 2 persons",
                root.display(),
                take.id,
                take.files.len()
            ));
        }
        let paths: Vec<PathBuf> = take.files.iter().map(|f| root.join(f)).collect();
        let bvhs: Vec<Bvh> = paths
            .iter()
            .map(|p| Bvh::read(p))
            .collect::<Result<_, _>>()?;
        for (b, p) in bvhs.iter().zip(&paths).skip(1) {
            if b.frames() != bvhs[0].frames() {
                return Err(format!(
                    "{}: {} frames, but {} (person 1 of take {}) has {}: persons must have equal frame counts",
                    p.display(),
                    b.frames(),
                    paths[0].display(),
                    take.id,
                    bvhs[0].frames()
                ));
            }
        }
        // One start frame for all persons keeps them synchronised.
        let mut start = 0;
        for (b, p) in bvhs.iter().zip(&paths) {
            start = start.max(kept_range(b, &self.conversion, &p.display().to_string())?.0);
        }
        let mut persons = Vec::new();
        for (b, p) in bvhs.iter().zip(&paths) {
            let mut m = convert_bvh(b, &self.conversion, start, &p.display().to_string())?;
            floor_person(&mut m);
            persons.push(m);
        }
        let scene = Scene {
            id: take.id.clone(),
            persons,
            fps: self.conversion.target_fps,
            captions: take.captions.clone(),
        };
        scene.validate(&paths[0].display().to_string())?;
        Ok(scene)
    }
}

/// CMU subjects 18↔19, 20↔21, 22↔23 (`PAIRS.tsv`: pair_id, file_A, file_B, description,
/// frames, fps). The listed fps becomes the conversion's source rate.
fn cmu_interaction(tsv: &Path) -> Result<PairsDescription, String> {
    let text =
        std::fs::read_to_string(tsv).map_err(|e| format!("{}: cannot read: {e}", tsv.display()))?;
    let mut takes = Vec::new();
    let mut fps: Option<f32> = None;
    for (i, line) in text.lines().enumerate().skip(1) {
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split('\t').collect();
        if cols.len() < 6 {
            return Err(format!(
                "{}: line {}: expected 6 tab-separated columns, found {}",
                tsv.display(),
                i + 1,
                cols.len()
            ));
        }
        let f: f32 = cols[5].trim().parse().map_err(|_| {
            format!(
                "{}: line {}: fps {:?} is not a number",
                tsv.display(),
                i + 1,
                cols[5]
            )
        })?;
        if fps.is_some_and(|p| p != f) {
            return Err(format!(
                "{}: line {}: takes with different fps in one folder",
                tsv.display(),
                i + 1
            ));
        }
        fps = Some(f);
        let file = |stem: &str| {
            let subject = stem.split('_').next().unwrap_or(stem);
            format!("{subject}/{stem}.bvh")
        };
        takes.push(TakeDescription {
            id: cols[0].to_string(),
            files: vec![file(cols[1]), file(cols[2])],
            captions: vec![cols[3].to_string()],
            trial: cols[0].to_string(),
        });
    }
    if takes.is_empty() {
        return Err(format!("{}: no pairs listed", tsv.display()));
    }
    Ok(PairsDescription {
        name: "cmu-interaction".into(),
        conversion: BvhConversion {
            family: Some("cmu31".into()),
            fps_override: fps,
            ..BvhConversion::default()
        },
        takes,
    })
}

/// CMU subjects 60 (lead) and 61 (follow): `60/60_NN_scaled.bvh` with `61/61_NN_scaled.bvh`.
/// The header's Frame Time says 120 fps, but CMU lists these takes at 60 fps and joint
/// speeds are only plausible at 60 fps: the description overrides the rate.
fn cmu_salsa(root: &Path) -> PairsDescription {
    let mut trials: Vec<String> = std::fs::read_dir(root.join("60"))
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    let nn = n
                        .strip_prefix("60_")?
                        .strip_suffix("_scaled.bvh")?
                        .to_string();
                    root.join("61")
                        .join(format!("61_{nn}_scaled.bvh"))
                        .is_file()
                        .then_some(nn)
                })
                .collect()
        })
        .unwrap_or_default();
    trials.sort();
    PairsDescription {
        name: "cmu-salsa".into(),
        conversion: BvhConversion {
            family: Some("daz43".into()),
            fps_override: Some(60.0),
            ..BvhConversion::default()
        },
        takes: trials
            .into_iter()
            .map(|nn| TakeDescription {
                id: format!("60_{nn}+61_{nn}"),
                files: vec![
                    format!("60/60_{nn}_scaled.bvh"),
                    format!("61/61_{nn}_scaled.bvh"),
                ],
                captions: vec!["salsa dance".into()],
                trial: nn,
            })
            .collect(),
    }
}
