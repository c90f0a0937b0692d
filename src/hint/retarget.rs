//! From a BVH of any skeleton family to the 22-joint SMPL layout, in metres at 30 fps.
//!
//! Steps, in order (each one a field of [`BvhConversion`], so a dataset description
//! states them instead of code special-casing files):
//! 1. Drop the added T-pose first frame (`drop_first_frame`).
//! 2. Trim leading frames in which a rotation channel is still stuck at exactly 0 before
//!    the capture starts (`trim_stuck_channels`, rule in [`stuck_leading_frames`]); the
//!    persons of a scene share the largest trim so they stay synchronised.
//! 3. Resample to `target_fps` from the source rate (`fps_override`, else the header's
//!    Frame Time) by slerping local joint rotations and interpolating root translation.
//! 4. Forward kinematics, then map source joints to the 22 SMPL joints by name
//!    ([`JointMapping`]): a joint, a joint's End Site, or the midpoint of two joints.
//! 5. Units: metres = file units × `metres_per_unit`; in `Auto` mode the scale is
//!    derived from the skeleton: **the rest pose (all channels zero) has its pelvis
//!    0.93 m above its lowest mapped joint**. Measured on ../shared/data: CMU subject 18
//!    gets 0.056461 m/unit, within 0.03 % of CMU's documented unit (1/0.45 inch =
//!    0.056444 m); subjects 19, 22 and 23 get 3–4 % less (the rule gives every actor the
//!    same rest pelvis height, so it removes body-size differences); the salsa skeleton
//!    gets 1.4345 m/unit. A description that wants true body sizes sets
//!    `Units::MetresPerUnit(0.056444)` for CMU instead.

use crate::hint::io::bvh::{Bvh, FkFrame};
use crate::hint::skeleton::{PersonMotion, Pose, J, JOINT_NAMES};
use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Rest-pose pelvis height above the lowest mapped joint used by the `Auto` unit rule.
pub const REST_PELVIS_HEIGHT_M: f32 = 0.93;

/// Where one SMPL joint comes from in the source skeleton.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum JointSource {
    /// A source joint's position.
    Joint(&'static str),
    /// The End Site of a source joint.
    EndSite(&'static str),
    /// The midpoint of two source joints.
    Mid(&'static str, &'static str),
}

/// A named joint-name mapping from a skeleton family to the 22 SMPL joints.
#[derive(Clone, Debug, PartialEq)]
pub struct JointMapping {
    /// Family name (used in messages and dataset descriptions).
    pub family: &'static str,
    /// Source of each SMPL joint, in SMPL joint order.
    pub sources: [JointSource; J],
}

use JointSource::{EndSite, Joint, Mid};

/// CMU's MotionBuilder-style 31-joint skeleton (subjects 18–23 in the cgspeed BVHs).
/// CMU's collar joints coincide with Spine1, so a collar is the midpoint of Spine1 and
/// the shoulder (LeftArm); spine2 is the midpoint of Spine and Spine1.
pub fn cmu_mapping() -> JointMapping {
    JointMapping {
        family: "cmu31",
        sources: [
            Joint("Hips"),
            Joint("LeftUpLeg"),
            Joint("RightUpLeg"),
            Joint("Spine"),
            Joint("LeftLeg"),
            Joint("RightLeg"),
            Mid("Spine", "Spine1"),
            Joint("LeftFoot"),
            Joint("RightFoot"),
            Joint("Spine1"),
            Joint("LeftToeBase"),
            Joint("RightToeBase"),
            Joint("Neck1"),
            Mid("Spine1", "LeftArm"),
            Mid("Spine1", "RightArm"),
            Joint("Head"),
            Joint("LeftArm"),
            Joint("RightArm"),
            Joint("LeftForeArm"),
            Joint("RightForeArm"),
            Joint("LeftHand"),
            Joint("RightHand"),
        ],
    }
}

/// The Daz/SecondLife-style 43-joint skeleton (salsa subjects 60, 61). It has no toe
/// joint: the foot is the End Site of lFoot/rFoot; spine2 is the midpoint of abdomen and
/// chest.
pub fn daz_mapping() -> JointMapping {
    JointMapping {
        family: "daz43",
        sources: [
            Joint("hip"),
            Joint("lThigh"),
            Joint("rThigh"),
            Joint("abdomen"),
            Joint("lShin"),
            Joint("rShin"),
            Mid("abdomen", "chest"),
            Joint("lFoot"),
            Joint("rFoot"),
            Joint("chest"),
            EndSite("lFoot"),
            EndSite("rFoot"),
            Joint("neck"),
            Joint("lCollar"),
            Joint("rCollar"),
            Joint("head"),
            Joint("lShldr"),
            Joint("rShldr"),
            Joint("lForeArm"),
            Joint("rForeArm"),
            Joint("lHand"),
            Joint("rHand"),
        ],
    }
}

/// hint's own 22-joint BVH (written by [`crate::hint::export_bvh`]): names are the SMPL names.
pub fn smpl_mapping() -> JointMapping {
    let mut sources = [Joint("pelvis"); J];
    for (j, s) in sources.iter_mut().enumerate() {
        *s = Joint(JOINT_NAMES[j]);
    }
    JointMapping {
        family: "smpl22",
        sources,
    }
}

/// Every known mapping.
pub fn mappings() -> Vec<JointMapping> {
    vec![cmu_mapping(), daz_mapping(), smpl_mapping()]
}

impl JointMapping {
    /// Source names this mapping needs that `bvh` lacks.
    pub fn missing(&self, bvh: &Bvh) -> Vec<&'static str> {
        let mut out = Vec::new();
        for s in &self.sources {
            let names: Vec<&'static str> = match *s {
                Joint(a) => vec![a],
                EndSite(a) => vec![a],
                Mid(a, b) => vec![a, b],
            };
            for n in names {
                let ok = match (s, bvh.joint_index(n)) {
                    (EndSite(_), Some(i)) => bvh.joints[i].end_site.is_some(),
                    (_, i) => i.is_some(),
                };
                if !ok && !out.contains(&n) {
                    out.push(n);
                }
            }
        }
        out
    }

    /// Picks the mapping (by `family`, or the first that fits) for `bvh`; `what` names the
    /// file. The error lists, for every candidate, the joint names it expects and lacks.
    pub fn detect(bvh: &Bvh, family: Option<&str>, what: &str) -> Result<JointMapping, String> {
        let all = mappings();
        let candidates: Vec<JointMapping> = match family {
            Some(f) => {
                let m: Vec<JointMapping> = all.into_iter().filter(|m| m.family == f).collect();
                if m.is_empty() {
                    return Err(format!(
                        "{what}: unknown skeleton family {f:?} (known: cmu31, daz43, smpl22)"
                    ));
                }
                m
            }
            None => all,
        };
        let mut why = Vec::new();
        for m in candidates {
            let miss = m.missing(bvh);
            if miss.is_empty() {
                return Ok(m);
            }
            why.push(format!("{} lacks {}", m.family, miss.join(", ")));
        }
        Err(format!(
            "{what}: unknown joint names: no skeleton mapping fits ({})",
            why.join("; ")
        ))
    }

    /// Per source joint: whether the mapping reads it or one of its descendants.
    pub fn used_joints(&self, bvh: &Bvh) -> Vec<bool> {
        let mut used = vec![false; bvh.joints.len()];
        for s in &self.sources {
            let names: Vec<&str> = match *s {
                Joint(a) | EndSite(a) => vec![a],
                Mid(a, b) => vec![a, b],
            };
            for n in names {
                let mut at = bvh.joint_index(n);
                while let Some(i) = at {
                    used[i] = true;
                    at = bvh.joints[i].parent;
                }
            }
        }
        used
    }

    /// The 22 SMPL joints of one FK frame (file units).
    pub fn apply(&self, bvh: &Bvh, fk: &FkFrame) -> Pose {
        let at = |n: &str| bvh.joint_index(n).map_or(Vec3::ZERO, |i| fk.positions[i]);
        let mut pose = [Vec3::ZERO; J];
        for (j, s) in self.sources.iter().enumerate() {
            pose[j] = match *s {
                Joint(a) => at(a),
                EndSite(a) => bvh
                    .joint_index(a)
                    .and_then(|i| fk.end_sites[i])
                    .unwrap_or(Vec3::ZERO),
                Mid(a, b) => (at(a) + at(b)) * 0.5,
            };
        }
        pose
    }
}

/// Units of a BVH source.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Units {
    /// Derive metres per unit from the rest skeleton ([`REST_PELVIS_HEIGHT_M`]).
    Auto,
    /// A fixed number of metres per file unit.
    MetresPerUnit(f32),
}

/// How a dataset's BVH files become 22-joint motions (part of a dataset description).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BvhConversion {
    /// Skeleton family (`cmu31`, `daz43`, `smpl22`), or `None` to detect by joint names.
    pub family: Option<String>,
    /// True source frame rate when the header's Frame Time is wrong.
    pub fps_override: Option<f32>,
    /// Drop frame 0 (an added T-pose).
    pub drop_first_frame: bool,
    /// Trim leading frames with rotation channels stuck at exactly 0.
    pub trim_stuck_channels: bool,
    /// Unit rule.
    pub units: Units,
    /// Output frame rate.
    pub target_fps: f32,
}

impl Default for BvhConversion {
    fn default() -> Self {
        BvhConversion {
            family: None,
            fps_override: None,
            drop_first_frame: true,
            trim_stuck_channels: true,
            units: Units::Auto,
            target_fps: 30.0,
        }
    }
}

impl BvhConversion {
    /// The conversion a lone file of `family` gets when no dataset description covers it:
    /// the defaults, except hint's own `smpl22` files, which are in metres with no T-pose.
    pub fn for_family(family: &str) -> BvhConversion {
        if family == "smpl22" {
            BvhConversion {
                family: Some(family.into()),
                drop_first_frame: false,
                trim_stuck_channels: false,
                units: Units::MetresPerUnit(1.0),
                ..BvhConversion::default()
            }
        } else {
            BvhConversion {
                family: Some(family.into()),
                ..BvhConversion::default()
            }
        }
    }
}

/// Number of leading frames (from `start`) in which some rotation channel is still stuck
/// at exactly 0 before its capture starts: a leading run of exact zeros that ends in a
/// jump to more than 0.001°. Channels that are zero throughout (fingers without data)
/// or that drift off zero by rounding noise (the salsa fingers move by 1e-6° after
/// hundreds of zero frames) do not count.
pub fn stuck_leading_frames(bvh: &Bvh, start: usize) -> usize {
    let frames = bvh.frames();
    let mut trim = 0;
    for j in &bvh.joints {
        for (k, c) in j.channels.iter().enumerate() {
            if !c.is_rotation() {
                continue;
            }
            let col = j.channel_start + k;
            let run = (start..frames)
                .take_while(|&t| bvh.motion[t * bvh.channels + col] == 0.0)
                .count();
            if run > 0 && start + run < frames {
                let next = bvh.motion[(start + run) * bvh.channels + col];
                if next.abs() > 1e-3 {
                    trim = trim.max(run);
                }
            }
        }
    }
    trim
}

/// Metres per file unit for `bvh` under `units` with `mapping`.
pub fn metres_per_unit(
    bvh: &Bvh,
    mapping: &JointMapping,
    units: Units,
    what: &str,
) -> Result<f32, String> {
    match units {
        Units::MetresPerUnit(s) if s.is_finite() && s > 0.0 => Ok(s),
        Units::MetresPerUnit(s) => Err(format!("{what}: metres per unit {s} is not positive")),
        Units::Auto => {
            let rest = mapping.apply(bvh, &bvh.fk_rest());
            let low = rest.iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
            let h = rest[0].y - low;
            if !(h.is_finite() && h > 1e-6) {
                return Err(format!(
                    "{what}: cannot derive units: the rest pose's pelvis is not above its feet (height {h})"
                ));
            }
            Ok(REST_PELVIS_HEIGHT_M / h)
        }
    }
}

/// Frames (after dropping/trimming) that a conversion keeps from `bvh`: `(start, count)`.
/// `what` names the file in errors.
pub fn kept_range(bvh: &Bvh, conv: &BvhConversion, what: &str) -> Result<(usize, usize), String> {
    JointMapping::detect(bvh, conv.family.as_deref(), what)?;
    let start = usize::from(conv.drop_first_frame && bvh.frames() > 1);
    let trim = if conv.trim_stuck_channels {
        stuck_leading_frames(bvh, start)
    } else {
        0
    };
    let s = (start + trim).min(bvh.frames());
    Ok((s, bvh.frames() - s))
}

/// Converts a BVH to a 22-joint motion in metres at `conv.target_fps`, starting at source
/// frame `start` (use [`kept_range`]; persons of a scene share one start so they stay in
/// sync). `what` names the file in errors.
pub fn convert_bvh(
    bvh: &Bvh,
    conv: &BvhConversion,
    start: usize,
    what: &str,
) -> Result<PersonMotion, String> {
    let mapping = JointMapping::detect(bvh, conv.family.as_deref(), what)?;
    let scale = metres_per_unit(bvh, &mapping, conv.units, what)?;
    let src_fps = match conv.fps_override {
        Some(f) if f.is_finite() && f > 0.0 => f,
        Some(f) => return Err(format!("{what}: fps override {f} is not positive")),
        None => 1.0 / bvh.frame_time,
    };
    if !(conv.target_fps.is_finite() && conv.target_fps > 0.0) {
        return Err(format!(
            "{what}: target fps {} is not positive",
            conv.target_fps
        ));
    }
    let frames = bvh.frames();
    if start + 1 >= frames {
        return Err(format!(
            "{what}: no motion left after dropping the T-pose and trimming stuck channels ({frames} frames, start {start})"
        ));
    }
    let duration = (frames - 1 - start) as f64 / src_fps as f64;
    let out_f = (duration * conv.target_fps as f64 + 1e-6).floor();
    // A frame time far from the header's (e.g. 1e30 s) would ask for absurd lengths.
    if !(out_f.is_finite() && out_f < 1e7) {
        return Err(format!(
            "{what}: resampling {frames} frames from {src_fps} fps to {} fps would give {out_f} frames",
            conv.target_fps
        ));
    }
    let out_n = out_f as usize + 1;
    let step = src_fps as f64 / conv.target_fps as f64;
    let mut positions = Vec::with_capacity(out_n.min(1 << 20));
    for k in 0..out_n {
        let f = start as f64 + k as f64 * step;
        let fk = bvh.fk_at(f);
        let mut pose = mapping.apply(bvh, &fk);
        for p in pose.iter_mut() {
            *p *= scale;
        }
        if pose.iter().any(|v| !v.is_finite()) {
            return Err(format!(
                "{what}: source frame {f:.1} gives non-finite joint positions (offsets or angles too large)"
            ));
        }
        positions.push(pose);
    }
    Ok(PersonMotion::from_positions(positions))
}

/// Shifts a motion so its lowest joint over all frames sits on y = 0 (InterGen floors
/// each person separately).
pub fn floor_person(m: &mut PersonMotion) {
    let low = m
        .positions
        .iter()
        .flat_map(|p| p.iter().map(|v| v.y))
        .fold(f32::INFINITY, f32::min);
    if low.is_finite() {
        for p in m.positions.iter_mut() {
            for v in p.iter_mut() {
                v.y -= low;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bvh_with_rows(rows: &[[f32; 9]]) -> Bvh {
        let mut s = String::from(
            "HIERARCHY\nROOT r\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n JOINT a\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\n",
        );
        s.push_str(&format!("Frames: {}\nFrame Time: 0.01\n", rows.len()));
        for r in rows {
            let v: Vec<String> = r.iter().map(|x| x.to_string()).collect();
            s.push_str(&v.join(" "));
            s.push('\n');
        }
        Bvh::parse(&s, "t").unwrap()
    }

    #[test]
    fn stuck_channels_are_trimmed_but_noise_and_dead_channels_are_not() {
        // Frame 0 is the T-pose; joint a's Z channel is stuck at 0 for frames 1..=3 and
        // then jumps; its X channel drifts off 0 by 1e-6 (noise); Y is dead (always 0).
        let mut rows = vec![[0.0f32; 9]; 8];
        for (t, r) in rows.iter_mut().enumerate().skip(1) {
            r[3] = t as f32; // root rotation moves from frame 1
            if t >= 4 {
                r[6] = 30.0 + t as f32;
            }
            if t >= 2 {
                r[7] = 1e-6;
            }
        }
        let b = bvh_with_rows(&rows);
        assert_eq!(stuck_leading_frames(&b, 1), 3);
        rows[4][6] = 0.0;
        rows[5][6] = 1e-6;
        assert_eq!(stuck_leading_frames(&bvh_with_rows(&rows), 1), 0);
    }
}
