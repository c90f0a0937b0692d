//! BVH (Biovision hierarchy) reading and forward kinematics (writing: [`super::bvh_write`]).
//!
//! Reading accepts any channel order and Euler order per joint, `End Site` blocks, CRLF
//! line endings and any frame time. A joint's local rotation is the product of its
//! rotation channels in the order they are listed (intrinsic rotations: for
//! `Zrotation Xrotation Yrotation` the local rotation is `Rz · Rx · Ry`), angles in
//! degrees. Position channels are added to the joint's OFFSET. Forward kinematics:
//! `G_j = G_parent · R_j`, `p_j = p_parent + G_parent · (offset_j + position channels)`.
//!
//! The parser keeps an explicit stack (no recursion), never pre-allocates from a count
//! read in the file, and reports the file, the line and the problem on malformed input.

use glam::{Quat, Vec3};
use std::path::Path;

/// One channel of a BVH joint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    /// Translation along X.
    Xposition,
    /// Translation along Y.
    Yposition,
    /// Translation along Z.
    Zposition,
    /// Rotation about X, degrees.
    Xrotation,
    /// Rotation about Y, degrees.
    Yrotation,
    /// Rotation about Z, degrees.
    Zrotation,
}

impl Channel {
    fn parse(s: &str) -> Option<Channel> {
        Some(match s.to_ascii_lowercase().as_str() {
            "xposition" => Channel::Xposition,
            "yposition" => Channel::Yposition,
            "zposition" => Channel::Zposition,
            "xrotation" => Channel::Xrotation,
            "yrotation" => Channel::Yrotation,
            "zrotation" => Channel::Zrotation,
            _ => return None,
        })
    }

    /// Whether this channel is a rotation.
    pub fn is_rotation(self) -> bool {
        matches!(
            self,
            Channel::Xrotation | Channel::Yrotation | Channel::Zrotation
        )
    }
}

/// A joint of the hierarchy.
#[derive(Clone, Debug, PartialEq)]
pub struct BvhJoint {
    /// Name as written after ROOT/JOINT.
    pub name: String,
    /// Index of the parent joint (`None` for the root).
    pub parent: Option<usize>,
    /// Rest offset from the parent, file units.
    pub offset: Vec3,
    /// Channels in file order.
    pub channels: Vec<Channel>,
    /// Column of the first channel in a motion row.
    pub channel_start: usize,
    /// Offset of the End Site, when the joint has one.
    pub end_site: Option<Vec3>,
}

/// A parsed BVH file: hierarchy plus motion rows.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    /// Joints in file order (parents precede children).
    pub joints: Vec<BvhJoint>,
    /// Seconds per frame as written in the header.
    pub frame_time: f32,
    /// `[frames × channels]` motion values, row-major.
    pub motion: Vec<f32>,
    /// Total number of channels per frame.
    pub channels: usize,
}

/// World-space result of forward kinematics for one frame.
#[derive(Clone, Debug)]
pub struct FkFrame {
    /// Joint positions, file order.
    pub positions: Vec<Vec3>,
    /// Global joint rotations, file order.
    pub rotations: Vec<Quat>,
    /// End Site positions (`None` where the joint has none).
    pub end_sites: Vec<Option<Vec3>>,
}

struct Tokens<'a> {
    toks: Vec<(usize, &'a str)>,
    pos: usize,
    what: &'a str,
}

impl<'a> Tokens<'a> {
    fn next(&mut self, expect: &str) -> Result<(usize, &'a str), String> {
        let t = self.toks.get(self.pos).copied().ok_or_else(|| {
            format!(
                "{}: file ends inside the hierarchy (expected {expect})",
                self.what
            )
        })?;
        self.pos += 1;
        Ok(t)
    }
    fn number(&mut self, expect: &str) -> Result<f32, String> {
        let (line, s) = self.next(expect)?;
        let v: f32 = s
            .parse()
            .map_err(|_| format!("{}: line {line}: expected {expect}, found {s:?}", self.what))?;
        if !v.is_finite() {
            return Err(format!(
                "{}: line {line}: {expect} is not finite ({s})",
                self.what
            ));
        }
        Ok(v)
    }
    fn vec3(&mut self, expect: &str) -> Result<Vec3, String> {
        Ok(Vec3::new(
            self.number(expect)?,
            self.number(expect)?,
            self.number(expect)?,
        ))
    }
}

impl Bvh {
    /// Reads and parses a BVH file.
    pub fn read(path: &Path) -> Result<Bvh, String> {
        let bytes =
            std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let text = String::from_utf8_lossy(&bytes);
        Bvh::parse(&text, &path.display().to_string())
    }

    /// Parses BVH text; `what` names the source in error messages.
    pub fn parse(text: &str, what: &str) -> Result<Bvh, String> {
        let motion_at = find_motion(text).ok_or_else(|| {
            format!("{what}: no MOTION section (the file is truncated or not a BVH)")
        })?;
        let (head, body) = text.split_at(motion_at);
        let mut toks = Tokens {
            toks: head
                .lines()
                .enumerate()
                .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)))
                .collect(),
            pos: 0,
            what,
        };
        let (line, first) = toks.next("HIERARCHY")?;
        if !first.eq_ignore_ascii_case("HIERARCHY") {
            return Err(format!(
                "{what}: line {line}: expected HIERARCHY, found {first:?}"
            ));
        }
        let mut joints: Vec<BvhJoint> = Vec::new();
        // Stack of open blocks: Some(joint index) for a joint, None for an End Site.
        let mut stack: Vec<Option<usize>> = Vec::new();
        let mut channels = 0usize;
        let mut seen_root = false;
        while toks.pos < toks.toks.len() {
            let (line, t) = toks.next("a keyword")?;
            match t.to_ascii_uppercase().as_str() {
                "ROOT" | "JOINT" => {
                    let is_root = t.eq_ignore_ascii_case("ROOT");
                    if is_root && (seen_root || !stack.is_empty()) {
                        return Err(format!(
                            "{what}: line {line}: only one ROOT is supported, at the top"
                        ));
                    }
                    if !is_root && stack.is_empty() {
                        return Err(format!("{what}: line {line}: JOINT outside the ROOT"));
                    }
                    let parent = match stack.last() {
                        Some(Some(p)) => Some(*p),
                        Some(None) => {
                            return Err(format!("{what}: line {line}: JOINT inside an End Site"))
                        }
                        None => None,
                    };
                    seen_root = true;
                    let (_, name) = toks.next("a joint name")?;
                    let (l2, brace) = toks.next("{")?;
                    if brace != "{" {
                        return Err(format!(
                            "{what}: line {l2}: expected '{{' after joint {name}, found {brace:?}"
                        ));
                    }
                    let (l3, kw) = toks.next("OFFSET")?;
                    if !kw.eq_ignore_ascii_case("OFFSET") {
                        return Err(format!(
                            "{what}: line {l3}: expected OFFSET in joint {name}, found {kw:?}"
                        ));
                    }
                    let offset = toks.vec3("an OFFSET value")?;
                    let (l4, kw) = toks.next("CHANNELS")?;
                    if !kw.eq_ignore_ascii_case("CHANNELS") {
                        return Err(format!(
                            "{what}: line {l4}: expected CHANNELS in joint {name}, found {kw:?}"
                        ));
                    }
                    let (l5, n) = toks.next("a channel count")?;
                    let n: usize = n.parse().map_err(|_| {
                        format!("{what}: line {l5}: channel count {n:?} is not a whole number")
                    })?;
                    if n > 6 {
                        return Err(format!(
                            "{what}: line {l5}: joint {name} declares {n} channels (at most 6)"
                        ));
                    }
                    let mut ch = Vec::with_capacity(n);
                    for _ in 0..n {
                        let (l6, c) = toks.next("a channel name")?;
                        ch.push(Channel::parse(c).ok_or_else(|| {
                            format!("{what}: line {l6}: unknown channel {c:?} in joint {name}")
                        })?);
                    }
                    if joints.iter().any(|j| j.name == name) {
                        return Err(format!(
                            "{what}: line {line}: joint name {name:?} appears twice"
                        ));
                    }
                    joints.push(BvhJoint {
                        name: name.to_string(),
                        parent,
                        offset,
                        channel_start: channels,
                        channels: ch,
                        end_site: None,
                    });
                    channels += n;
                    stack.push(Some(joints.len() - 1));
                }
                "END" => {
                    let (l2, site) = toks.next("Site")?;
                    if !site.eq_ignore_ascii_case("SITE") {
                        return Err(format!("{what}: line {l2}: expected 'End Site'"));
                    }
                    let owner = match stack.last() {
                        Some(Some(p)) => *p,
                        _ => return Err(format!("{what}: line {line}: End Site outside a joint")),
                    };
                    let (l3, brace) = toks.next("{")?;
                    let (l4, kw) = toks.next("OFFSET")?;
                    if brace != "{" || !kw.eq_ignore_ascii_case("OFFSET") {
                        return Err(format!(
                            "{what}: lines {l3}-{l4}: expected '{{ OFFSET' in an End Site"
                        ));
                    }
                    let off = toks.vec3("an End Site OFFSET value")?;
                    let (l5, close) = toks.next("}")?;
                    if close != "}" {
                        return Err(format!(
                            "{what}: line {l5}: expected '}}' closing the End Site"
                        ));
                    }
                    if joints[owner].end_site.is_some() {
                        return Err(format!(
                            "{what}: line {line}: joint {} has two End Sites",
                            joints[owner].name
                        ));
                    }
                    joints[owner].end_site = Some(off);
                }
                "}" => {
                    if stack.pop().is_none() {
                        return Err(format!("{what}: line {line}: unmatched '}}'"));
                    }
                }
                other => {
                    return Err(format!(
                        "{what}: line {line}: unexpected {other:?} in the hierarchy"
                    ))
                }
            }
        }
        if !stack.is_empty() {
            return Err(format!(
                "{what}: the hierarchy has {} unclosed block(s)",
                stack.len()
            ));
        }
        if joints.is_empty() {
            return Err(format!("{what}: the hierarchy has no ROOT joint"));
        }
        let (frame_time, motion) = parse_motion(body, what, channels, head.lines().count())?;
        Ok(Bvh {
            joints,
            frame_time,
            motion,
            channels,
        })
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.motion.len().checked_div(self.channels).unwrap_or(0)
    }

    /// The motion row of frame `t`.
    pub fn frame(&self, t: usize) -> &[f32] {
        &self.motion[t * self.channels..(t + 1) * self.channels]
    }

    /// Index of the joint called `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Local (translation, rotation) of every joint for one motion row.
    pub fn local_transforms(&self, row: &[f32]) -> Vec<(Vec3, Quat)> {
        self.joints
            .iter()
            .map(|j| {
                let mut tr = j.offset;
                let mut q = Quat::IDENTITY;
                for (k, c) in j.channels.iter().enumerate() {
                    let v = row[j.channel_start + k];
                    match c {
                        Channel::Xposition => tr.x += v,
                        Channel::Yposition => tr.y += v,
                        Channel::Zposition => tr.z += v,
                        Channel::Xrotation => q *= Quat::from_rotation_x(v.to_radians()),
                        Channel::Yrotation => q *= Quat::from_rotation_y(v.to_radians()),
                        Channel::Zrotation => q *= Quat::from_rotation_z(v.to_radians()),
                    }
                }
                (tr, q)
            })
            .collect()
    }

    /// Forward kinematics of local transforms (as from [`Bvh::local_transforms`]).
    pub fn fk(&self, locals: &[(Vec3, Quat)]) -> FkFrame {
        let n = self.joints.len();
        let mut positions = vec![Vec3::ZERO; n];
        let mut rotations = vec![Quat::IDENTITY; n];
        for (i, j) in self.joints.iter().enumerate() {
            let (tr, q) = locals[i];
            match j.parent {
                None => {
                    positions[i] = tr;
                    rotations[i] = q;
                }
                Some(p) => {
                    positions[i] = positions[p] + rotations[p] * tr;
                    rotations[i] = (rotations[p] * q).normalize();
                }
            }
        }
        let end_sites = self
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| j.end_site.map(|e| positions[i] + rotations[i] * e))
            .collect();
        FkFrame {
            positions,
            rotations,
            end_sites,
        }
    }

    /// Forward kinematics of frame `t`.
    pub fn fk_frame(&self, t: usize) -> FkFrame {
        self.fk(&self.local_transforms(self.frame(t)))
    }

    /// Forward kinematics at fractional frame index `f` (0 ≤ f ≤ frames − 1): local
    /// rotations are slerped and translations interpolated linearly between the two
    /// neighbouring frames, so resampling never differences raw Euler angles.
    pub fn fk_at(&self, f: f64) -> FkFrame {
        let last = self.frames().saturating_sub(1);
        let f = f.clamp(0.0, last as f64);
        let i = (f.floor() as usize).min(last);
        let a = (f - i as f64) as f32;
        let la = self.local_transforms(self.frame(i));
        if a <= 0.0 || i == last {
            return self.fk(&la);
        }
        let lb = self.local_transforms(self.frame(i + 1));
        let mixed: Vec<(Vec3, Quat)> = la
            .iter()
            .zip(&lb)
            .map(|(&(ta, qa), &(tb, qb))| (ta.lerp(tb, a), qa.slerp(qb, a)))
            .collect();
        self.fk(&mixed)
    }

    /// Forward kinematics of the rest pose (all channels zero).
    pub fn fk_rest(&self) -> FkFrame {
        self.fk(&self.local_transforms(&vec![0.0; self.channels]))
    }
}

fn find_motion(text: &str) -> Option<usize> {
    let mut at = 0;
    for line in text.split_inclusive('\n') {
        if line.trim().eq_ignore_ascii_case("MOTION") {
            return Some(at);
        }
        at += line.len();
    }
    None
}

fn parse_motion(
    body: &str,
    what: &str,
    channels: usize,
    line0: usize,
) -> Result<(f32, Vec<f32>), String> {
    let mut lines = body
        .lines()
        .enumerate()
        .map(|(i, l)| (i + line0 + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    lines.next(); // MOTION
    let (lf, fl) = lines
        .next()
        .ok_or_else(|| format!("{what}: file ends before the 'Frames:' line"))?;
    let frames: usize = fl
        .strip_prefix("Frames:")
        .map(str::trim)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| format!("{what}: line {lf}: expected 'Frames: <count>', found {fl:?}"))?;
    let (lt, tl) = lines
        .next()
        .ok_or_else(|| format!("{what}: file ends before the 'Frame Time:' line"))?;
    let frame_time: f32 = tl
        .strip_prefix("Frame Time:")
        .map(str::trim)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| {
            format!("{what}: line {lt}: expected 'Frame Time: <seconds>', found {tl:?}")
        })?;
    if !(frame_time.is_finite() && frame_time > 0.0) {
        return Err(format!(
            "{what}: line {lt}: frame time {frame_time} is not a positive number"
        ));
    }
    let mut motion = Vec::new();
    let mut count = 0usize;
    for (ln, l) in lines {
        if count == frames {
            return Err(format!(
                "{what}: line {ln}: more motion rows than the {frames} frames the header declares"
            ));
        }
        let before = motion.len();
        for s in l.split_whitespace() {
            let v: f32 = s
                .parse()
                .map_err(|_| format!("{what}: line {ln}: {s:?} is not a number"))?;
            if !v.is_finite() {
                return Err(format!(
                    "{what}: line {ln}: frame {count} holds a non-finite value ({s})"
                ));
            }
            motion.push(v);
        }
        let got = motion.len() - before;
        if got != channels {
            return Err(format!(
                "{what}: line {ln}: frame {count} has {got} values but the hierarchy declares {channels} channels"
            ));
        }
        count += 1;
    }
    if count != frames {
        return Err(format!(
            "{what}: truncated: the header declares {frames} frames but {count} were found"
        ));
    }
    Ok((frame_time, motion))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = "HIERARCHY\r\nROOT a\r\n{\r\n OFFSET 0 0 0\r\n CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation\r\n JOINT b\r\n {\r\n  OFFSET 0 1 0\r\n  CHANNELS 3 Xrotation Zrotation Yrotation\r\n  End Site\r\n  {\r\n   OFFSET 0 0 2\r\n  }\r\n }\r\n}\r\nMOTION\r\nFrames: 2\r\nFrame Time: 0.04\r\n1 2 3 0 0 0 0 0 0\r\n0 0 0 90 0 0 0 0 90\r\n";

    #[test]
    fn parses_crlf_any_order_and_end_sites() {
        let b = Bvh::parse(TINY, "tiny").unwrap();
        assert_eq!(b.joints.len(), 2);
        assert_eq!(b.frames(), 2);
        assert_eq!(b.channels, 9);
        let f0 = b.fk_frame(0);
        assert!((f0.positions[1] - Vec3::new(1.0, 3.0, 3.0)).length() < 1e-6);
        assert!((f0.end_sites[1].unwrap() - Vec3::new(1.0, 3.0, 5.0)).length() < 1e-6);
        // Frame 1: root yaw 90° about Y, joint b rotated 90° about Y: the end site offset
        // (0,0,2) turns by 180° in total, to (0,0,-2); b's offset (0,1,0) is unchanged.
        let f1 = b.fk_frame(1);
        assert!((f1.end_sites[1].unwrap() - Vec3::new(0.0, 1.0, -2.0)).length() < 1e-5);
    }

    #[test]
    fn reports_channel_mismatch_with_line() {
        let bad = TINY.replace("1 2 3 0 0 0 0 0 0", "1 2 3 0 0 0 0 0");
        let e = Bvh::parse(&bad, "tiny.bvh").unwrap_err();
        assert!(
            e.contains("tiny.bvh") && e.contains("8 values") && e.contains("9 channels"),
            "{e}"
        );
        let nan = TINY.replace("1 2 3 0", "1 nan 3 0");
        assert!(Bvh::parse(&nan, "t").unwrap_err().contains("non-finite"));
    }
}
