//! A self-contained HTML viewer for a generated scene: one file, no external assets, a
//! `<canvas>` drawn by inline JavaScript. Play/pause, a frame scrubber, one colour per
//! person, a ground grid, the caption of the segment under the current frame, and
//! drag-to-orbit. The joint data is embedded as JSON (millimetre integers, to keep the
//! file small).

use crate::hint::export::GeneratedScene;
use crate::hint::skeleton::bones;

/// Colours of persons 1, 2, 3, … (cycled).
pub const PERSON_COLOURS: [&str; 6] = [
    "#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4",
];

fn escape_json_in_script(s: &str) -> String {
    // A caption must not be able to close the script element.
    s.replace("</", "<\\/")
}

/// The viewer page of `scene`.
pub fn viewer_html(scene: &GeneratedScene) -> String {
    let persons: Vec<Vec<Vec<i32>>> = scene
        .persons
        .iter()
        .map(|frames| {
            frames
                .iter()
                .map(|pose| {
                    pose.iter()
                        .flat_map(|v| [v.x, v.y, v.z])
                        .map(|x| (x * 1000.0).round() as i32)
                        .collect()
                })
                .collect()
        })
        .collect();
    let data = serde_json::json!({
        "fps": scene.fps,
        "bones": bones(),
        "persons": persons,
        "segments": scene.segments,
        "colours": PERSON_COLOURS,
    });
    let json = escape_json_in_script(&data.to_string());
    TEMPLATE.replace("__DATA__", &json)
}

const TEMPLATE: &str = r#"<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>hint: generated motion</title>
<style>
body{margin:0;background:#111;color:#eee;font:14px sans-serif;overflow:hidden}
canvas{display:block}
#bar{position:fixed;left:0;right:0;bottom:0;padding:8px;background:#222c;display:flex;gap:8px;align-items:center}
#cap{position:fixed;top:8px;left:8px;right:8px;font-size:18px}
#scrub{flex:1}
</style></head><body>
<canvas id="c"></canvas>
<div id="cap"></div>
<div id="bar"><button id="play">pause</button><input id="scrub" type="range" min="0" value="0"><span id="fr"></span></div>
<script id="data" type="application/json">__DATA__</script>
<script>
const D = JSON.parse(document.getElementById('data').textContent);
const cv = document.getElementById('c'), g = cv.getContext('2d');
const scrub = document.getElementById('scrub'), fr = document.getElementById('fr');
const cap = document.getElementById('cap'), play = document.getElementById('play');
const T = D.persons.length ? D.persons[0].length : 0;
scrub.max = Math.max(0, T - 1);
let frame = 0, playing = true, yaw = 0.6, pitch = 0.35, last = null;
let cx = 0, cz = 0;
for (const p of D.persons) { cx += p[0][0]; cz += p[0][2]; }
cx /= Math.max(1, D.persons.length) * 1000; cz /= Math.max(1, D.persons.length) * 1000;
function resize() { cv.width = innerWidth; cv.height = innerHeight; }
addEventListener('resize', () => { resize(); draw(); }); resize();
function project(x, y, z) {
  x -= cx; z -= cz;
  const c = Math.cos(yaw), s = Math.sin(yaw);
  let X = c * x - s * z, Z = s * x + c * z;
  const cp = Math.cos(pitch), sp = Math.sin(pitch);
  let Y = cp * (y - 0.9) - sp * Z; Z = sp * (y - 0.9) + cp * Z;
  const dist = 6, f = Math.min(cv.width, cv.height) * 1.1;
  const w = f / (dist + Z);
  return [cv.width / 2 + X * w, cv.height / 2 - Y * w];
}
function line(a, b) { g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke(); }
function draw() {
  g.fillStyle = '#111'; g.fillRect(0, 0, cv.width, cv.height);
  g.strokeStyle = '#444'; g.lineWidth = 1;
  for (let i = -5; i <= 5; i++) {
    line(project(cx + i * 0.5, 0, cz - 2.5), project(cx + i * 0.5, 0, cz + 2.5));
    line(project(cx - 2.5, 0, cz + i * 0.5), project(cx + 2.5, 0, cz + i * 0.5));
  }
  D.persons.forEach((p, k) => {
    const f = p[Math.min(frame, p.length - 1)];
    const pt = j => project(f[3 * j] / 1000, f[3 * j + 1] / 1000, f[3 * j + 2] / 1000);
    g.strokeStyle = D.colours[k % D.colours.length]; g.fillStyle = g.strokeStyle; g.lineWidth = 4;
    for (const [a, b] of D.bones) line(pt(a), pt(b));
    const h = pt(15); g.beginPath(); g.arc(h[0], h[1], 7, 0, 7); g.fill();
  });
  const seg = D.segments.find(s => frame >= s.start && frame < s.end) || D.segments[D.segments.length - 1];
  cap.textContent = seg ? seg.caption : '';
  scrub.value = frame; fr.textContent = frame + ' / ' + Math.max(0, T - 1);
}
play.onclick = () => { playing = !playing; play.textContent = playing ? 'pause' : 'play'; };
scrub.oninput = () => { frame = +scrub.value; draw(); };
let drag = null;
cv.onmousedown = e => drag = [e.clientX, e.clientY, yaw, pitch];
onmouseup = () => drag = null;
onmousemove = e => { if (drag) { yaw = drag[2] + (e.clientX - drag[0]) * 0.01; pitch = Math.max(-1.4, Math.min(1.4, drag[3] + (e.clientY - drag[1]) * 0.01)); draw(); } };
function tick(ts) {
  if (playing && T > 0) {
    if (last === null || ts - last >= 1000 / D.fps) { frame = (frame + 1) % T; last = ts; draw(); }
  }
  requestAnimationFrame(tick);
}
// `viewer.html#frame=N` opens paused at frame N (for screenshots and links to a moment).
const at = /^#frame=(\d+)$/.exec(location.hash);
if (at) { frame = Math.min(+at[1], Math.max(T - 1, 0)); playing = false; play.textContent = 'play'; scrub.value = frame; }
draw(); requestAnimationFrame(tick);
</script></body></html>
"#;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::export::Segment;
    use crate::hint::generate::rest_histories;

    #[test]
    fn page_embeds_every_person_and_escapes_captions() {
        let scene = GeneratedScene {
            persons: rest_histories(2, 0.6),
            fps: 30.0,
            segments: vec![Segment {
                caption: "evil </script><b>".into(),
                start: 0,
                end: 5,
            }],
        };
        let html = viewer_html(&scene);
        assert!(!html.contains("</script><b>"));
        let start = html.find("application/json\">").unwrap() + 18;
        let end = html[start..].find("</script>").unwrap() + start;
        let v: serde_json::Value =
            serde_json::from_str(&html[start..end].replace("<\\/", "</")).unwrap();
        assert_eq!(v["persons"].as_array().unwrap().len(), 2);
        assert_eq!(v["persons"][0].as_array().unwrap().len(), 5);
        assert_eq!(v["bones"].as_array().unwrap().len(), 21);
        assert!(!html.contains("http://") && !html.contains("https://"));
    }
}
