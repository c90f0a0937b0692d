//! The printed form of [`StatsReport`]s: one row per figure, one column per report
//! (`hint stats`), and the short summary `hint generate` prints.

use crate::hint::motion_stats::StatsReport;

fn opt(v: Option<f32>, scale: f32, digits: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{:.*}", digits, x * scale))
}

/// The rows of the readable table: `(label, value per report)`.
pub fn table_rows(reports: &[&StatsReport]) -> Vec<(String, Vec<String>)> {
    type Cell = fn(&StatsReport) -> String;
    let rows: Vec<(&str, Cell)> = vec![
        ("person sequences / frames", |r| {
            format!("{} / {}", r.sequences, r.frames)
        }),
        ("root height mean (m)", |r| opt(r.root_height_mean, 1.0, 3)),
        ("root height min..max (m)", |r| {
            format!(
                "{}..{}",
                opt(r.root_height_min, 1.0, 3),
                opt(r.root_height_max, 1.0, 3)
            )
        }),
        ("root speed mean (m/s)", |r| opt(r.root_speed_mean, 1.0, 3)),
        ("bone std mean / max (cm)", |r| {
            format!(
                "{:.2} / {:.2}",
                r.bone_std_m.mean * 100.0,
                r.bone_std_m.max * 100.0
            )
        }),
        ("bone std rel mean / max (%)", |r| {
            format!(
                "{:.2} / {:.2}",
                r.bone_std_rel.mean * 100.0,
                r.bone_std_rel.max * 100.0
            )
        }),
        ("bone |len-len0| mean / max (cm)", |r| {
            format!(
                "{:.2} / {:.2}",
                r.bone_dev0_m.mean * 100.0,
                r.bone_dev0_m.max * 100.0
            )
        }),
        ("bone |len-len0| rel mean / max (%)", |r| {
            format!(
                "{:.2} / {:.2}",
                r.bone_dev0_rel.mean * 100.0,
                r.bone_dev0_rel.max * 100.0
            )
        }),
        ("foot contact share (%)", |r| {
            opt(r.foot_contact_share, 100.0, 1)
        }),
        ("foot sliding in contact (m/s)", |r| {
            opt(r.foot_contact_speed, 1.0, 3)
        }),
        ("floor penetration mean / max (cm)", |r| {
            format!(
                "{} / {}",
                opt(r.floor_penetration_mean, 100.0, 2),
                opt(r.floor_penetration_max, 100.0, 2)
            )
        }),
        ("lowest joint above floor mean (cm)", |r| {
            opt(r.floor_clearance_mean, 100.0, 2)
        }),
        ("jerk mean (m/s^3)", |r| opt(r.jerk_mean, 1.0, 1)),
        ("jerk across / inside window seams", |r| {
            format!(
                "{} / {}",
                opt(r.jerk_seam_mean, 1.0, 0),
                opt(r.jerk_within_mean, 1.0, 0)
            )
        }),
        ("person pairs / pair frames", |r| {
            format!("{} / {}", r.pairs, r.pair_frames)
        }),
        ("closest joints min / mean (m)", |r| {
            format!(
                "{} / {}",
                opt(r.closest_min, 1.0, 3),
                opt(r.closest_mean, 1.0, 3)
            )
        }),
        ("pelvis distance mean (m)", |r| {
            opt(r.pelvis_distance_mean, 1.0, 3)
        }),
        ("sphere overlap mean / max (cm)", |r| {
            format!(
                "{} / {}",
                opt(r.overlap_mean, 100.0, 2),
                opt(r.overlap_max, 100.0, 2)
            )
        }),
        ("frames with overlap > 2 cm (%)", |r| {
            opt(r.overlap_deep_share, 100.0, 1)
        }),
    ];
    rows.into_iter()
        .map(|(label, f)| (label.to_string(), reports.iter().map(|r| f(r)).collect()))
        .collect()
}

/// A table with one column per named report, aligned for a terminal.
pub fn format_table(columns: &[(String, StatsReport)]) -> String {
    let reports: Vec<&StatsReport> = columns.iter().map(|c| &c.1).collect();
    let rows = table_rows(&reports);
    let label_w = rows.iter().map(|r| r.0.chars().count()).max().unwrap_or(0);
    let widths: Vec<usize> = (0..columns.len())
        .map(|c| {
            rows.iter()
                .map(|r| r.1[c].chars().count())
                .chain([columns[c].0.chars().count()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = format!("{:label_w$}", "");
    for (c, w) in widths.iter().enumerate() {
        out.push_str(&format!("  {:>w$}", columns[c].0));
    }
    out.push('\n');
    for (label, cells) in &rows {
        out.push_str(&format!("{label:label_w$}"));
        for (cell, w) in cells.iter().zip(&widths) {
            out.push_str(&format!("  {cell:>w$}"));
        }
        out.push('\n');
    }
    out
}

/// A short summary block of one report (what `hint generate` prints at the end).
pub fn summary(r: &StatsReport) -> String {
    format!(
        "root height {} m (min {}, max {}); bone std rel mean {:.2} % max {:.2} %\n\
         foot sliding {} m/s over {} % contact steps; floor penetration mean {} cm\n\
         inter-person: closest {} m, sphere overlap mean {} cm max {} cm, {} % frames > 2 cm",
        opt(r.root_height_mean, 1.0, 3),
        opt(r.root_height_min, 1.0, 3),
        opt(r.root_height_max, 1.0, 3),
        r.bone_std_rel.mean * 100.0,
        r.bone_std_rel.max * 100.0,
        opt(r.foot_contact_speed, 1.0, 3),
        opt(r.foot_contact_share, 100.0, 1),
        opt(r.floor_penetration_mean, 100.0, 2),
        opt(r.closest_min, 1.0, 3),
        opt(r.overlap_mean, 100.0, 2),
        opt(r.overlap_max, 100.0, 2),
        opt(r.overlap_deep_share, 100.0, 1),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::motion_stats::scene_stats;

    #[test]
    fn table_has_one_column_per_report() {
        let r = scene_stats(&[vec![crate::hint::generate::rest_pose(); 5]], 30.0);
        let t = format_table(&[("a".into(), r.clone()), ("bee".into(), r)]);
        let lines: Vec<&str> = t.lines().collect();
        assert!(lines[0].trim_end().ends_with("bee"));
        assert!(lines.iter().any(|l| l.starts_with("foot sliding")));
        assert_eq!(lines.len(), 1 + table_rows(&[]).len());
    }
}
