//! `hint bench`: the one benchmark entry point of issue 8. In one run it measures GEMM
//! on the eight PERF-BASELINES shapes, the post-norm encoder layer at d=512 and d=128,
//! one VAE and one denoiser training step (batch 64) and seconds per 2-person window
//! for both presets ([`crate::hint::bench_items`]), each item in a child process of this
//! binary so that the child's peak resident set (VmHWM) is that item's peak memory.
//! With `--torch` it also runs `benches/torch/bench.py` (same items, same thread count,
//! each in its own Python process) and prints hint/PyTorch ratios from the same run.

use crate::hint::bench_items::{peak_rss_mib, run_item, Metric, ITEMS};
use clap::Args;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The prefix of the one result line a child prints.
const RESULT_TAG: &str = "HINT_BENCH_RESULT ";

/// Arguments of `hint bench`.
#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Items to run, comma-separated (default: all): gemm, encoder_d512, encoder_d128,
    /// vae_train_small, vae_train_paper, denoiser_train_small, denoiser_train_paper,
    /// generate_small, generate_paper.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Fewer repetitions: a smoke run, not a measurement.
    #[arg(long)]
    pub quick: bool,
    /// Also write every figure (and PyTorch's, with --torch) to this JSON file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Also run the PyTorch counterpart and print hint/PyTorch ratios.
    #[arg(long)]
    pub torch: bool,
    /// The Python interpreter for --torch.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// The PyTorch script for --torch.
    #[arg(long, default_value = "benches/torch/bench.py")]
    pub torch_script: PathBuf,
    /// Run every item this many times, hint and PyTorch interleaved item by item, and
    /// report the median of each figure (peak memory: the largest). Two-thread timings on
    /// a small shared machine vary by up to ±30 % from one process to the next, so a
    /// ratio wants several runs.
    #[arg(long, default_value_t = 1)]
    pub runs: usize,
    /// Internal: run one item in this process and print its result line.
    #[arg(long, hide = true)]
    pub item: Option<String>,
}

/// One item's outcome, as a child reports it (and as the PyTorch script reports its own).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ItemResult {
    /// The item's name.
    pub item: String,
    /// Its figures.
    pub metrics: Vec<Metric>,
    /// Peak resident set of the process that ran it, MiB.
    pub peak_rss_mib: Option<f64>,
    /// Why it failed, if it did.
    pub error: Option<String>,
}

/// Runs `hint bench` (inside the rayon pool `main` entered).
pub fn run(args: BenchArgs) -> Result<(), String> {
    if let Some(item) = &args.item {
        let metrics = run_item(item, args.quick)?;
        let r = ItemResult {
            item: item.clone(),
            metrics,
            peak_rss_mib: peak_rss_mib(),
            error: None,
        };
        let line = serde_json::to_string(&r).map_err(|e| format!("bench result: {e}"))?;
        println!("{RESULT_TAG}{line}");
        return Ok(());
    }
    let items: Vec<String> = if args.only.is_empty() {
        ITEMS.iter().map(|s| s.to_string()).collect()
    } else {
        args.only.clone()
    };
    if let Some(bad) = items.iter().find(|i| !ITEMS.contains(&i.as_str())) {
        return Err(format!(
            "--only: unknown item {bad:?}; expected some of {}",
            ITEMS.join(", ")
        ));
    }
    if args.runs == 0 {
        return Err("--runs 0: at least one run is needed".into());
    }
    let threads = rayon::current_num_threads();
    let exe = std::env::current_exe().map_err(|e| format!("cannot find this binary: {e}"))?;
    println!(
        "hint bench: {threads} rayon threads, each item in its own process{}",
        if args.quick {
            " (quick: few repetitions)"
        } else {
            ""
        }
    );
    if args.runs > 1 {
        println!(
            "{} runs, hint and PyTorch interleaved item by item; medians reported",
            args.runs
        );
    }
    let mut ours: Vec<Vec<ItemResult>> = vec![Vec::new(); items.len()];
    let mut theirs: Vec<Vec<ItemResult>> = vec![Vec::new(); items.len()];
    let mut torch_ok = args.torch;
    for run in 0..args.runs {
        for (i, item) in items.iter().enumerate() {
            eprintln!("  run {}/{}: {item} ...", run + 1, args.runs);
            ours[i].push(run_child(&exe, threads, item, args.quick));
            if torch_ok {
                match run_torch(&args, threads, std::slice::from_ref(item)) {
                    Ok(t) => theirs[i].extend(t),
                    Err(e) => {
                        println!("PyTorch counterpart not run: {e}");
                        torch_ok = false;
                    }
                }
            }
        }
    }
    let ours: Vec<ItemResult> = ours.iter().map(|r| median_result(r)).collect();
    let torch: Option<Vec<ItemResult>> =
        torch_ok.then(|| theirs.iter().map(|r| median_result(r)).collect());
    print_table(&ours, torch.as_deref());
    if let Some(path) = &args.json {
        let doc = serde_json::json!({ "threads": threads, "hint": ours, "torch": torch });
        let text = serde_json::to_string_pretty(&doc).map_err(|e| format!("bench JSON: {e}"))?;
        write_atomic(path, &text)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// One result from several runs of an item: per figure the median wall and CPU
/// readings, the largest peak, the first error if every run failed.
fn median_result(runs: &[ItemResult]) -> ItemResult {
    let ok: Vec<&ItemResult> = runs.iter().filter(|r| r.error.is_none()).collect();
    let Some(first) = ok.first() else {
        return runs[0].clone();
    };
    let median = |mut v: Vec<f64>| -> Option<f64> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        Some(if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        })
    };
    let metrics = first
        .metrics
        .iter()
        .map(|m| {
            let same = |r: &&ItemResult| r.metrics.iter().find(|x| x.key == m.key).cloned();
            let all: Vec<Metric> = ok.iter().filter_map(same).collect();
            Metric {
                key: m.key.clone(),
                unit: m.unit.clone(),
                wall: median(all.iter().map(|x| x.wall).collect()).unwrap_or(m.wall),
                cpu: median(all.iter().filter_map(|x| x.cpu).collect()),
            }
        })
        .collect();
    ItemResult {
        item: first.item.clone(),
        metrics,
        peak_rss_mib: ok
            .iter()
            .filter_map(|r| r.peak_rss_mib)
            .fold(None, |a: Option<f64>, b| Some(a.map_or(b, |a| a.max(b)))),
        error: None,
    }
}

/// Runs one item in a child process and reads its result line.
fn run_child(exe: &Path, threads: usize, item: &str, quick: bool) -> ItemResult {
    let mut cmd = Command::new(exe);
    cmd.args(["--threads", &threads.to_string(), "bench", "--item", item]);
    if quick {
        cmd.arg("--quick");
    }
    let failed = |error: String| ItemResult {
        item: item.to_string(),
        metrics: Vec::new(),
        peak_rss_mib: None,
        error: Some(error),
    };
    let out = match cmd.output() {
        Ok(o) => o,
        Err(e) => return failed(format!("cannot start {}: {e}", exe.display())),
    };
    let stdout = String::from_utf8_lossy(&out.stdout);
    match stdout.lines().find_map(|l| l.strip_prefix(RESULT_TAG)) {
        Some(json) if out.status.success() => serde_json::from_str(json)
            .unwrap_or_else(|e| failed(format!("unreadable result line: {e}"))),
        _ => {
            let stderr = String::from_utf8_lossy(&out.stderr);
            let tail: Vec<&str> = stderr.lines().rev().take(3).collect();
            failed(format!(
                "child exited with {}: {}",
                out.status,
                tail.into_iter().rev().collect::<Vec<_>>().join(" / ")
            ))
        }
    }
}

/// Runs the PyTorch script; its stdout is one JSON document `{"items": [ItemResult...]}`.
fn run_torch(
    args: &BenchArgs,
    threads: usize,
    items: &[String],
) -> Result<Vec<ItemResult>, String> {
    if !args.torch_script.is_file() {
        return Err(format!(
            "--torch-script {}: no such file (run from the repository root or pass the path)",
            args.torch_script.display()
        ));
    }
    let mut cmd = Command::new(&args.python);
    cmd.arg(&args.torch_script).args([
        "--threads",
        &threads.to_string(),
        "--only",
        &items.join(","),
    ]);
    if args.quick {
        cmd.arg("--quick");
    }
    let out = cmd
        .output()
        .map_err(|e| format!("--python {}: cannot start it: {e}", args.python))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let last = stderr.lines().last().unwrap_or("");
        return Err(format!(
            "{} {} exited with {}: {last}",
            args.python,
            args.torch_script.display(),
            out.status
        ));
    }
    #[derive(Deserialize)]
    struct Doc {
        items: Vec<ItemResult>,
    }
    let doc: Doc = serde_json::from_slice(&out.stdout).map_err(|e| {
        format!(
            "{}: unreadable JSON output: {e}",
            args.torch_script.display()
        )
    })?;
    Ok(doc.items)
}

/// hint's time over PyTorch's for one reading (rates are turned into times first), so
/// below 1 means hint is faster.
fn time_ratio(ours: &Metric, theirs: &Metric, pick: fn(&Metric) -> Option<f64>) -> Option<f64> {
    let (a, b) = (pick(ours)?, pick(theirs)?);
    if a <= 0.0 || b <= 0.0 {
        return None;
    }
    Some(if ours.unit == "GFLOP/s" { b / a } else { a / b })
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".to_string(), |x| format!("{x:.digits$}"))
}

fn print_table(ours: &[ItemResult], torch: Option<&[ItemResult]>) {
    let theirs: HashMap<&str, &Metric> = torch
        .unwrap_or(&[])
        .iter()
        .flat_map(|r| r.metrics.iter().map(|m| (m.key.as_str(), m)))
        .collect();
    let their_peak: HashMap<&str, f64> = torch
        .unwrap_or(&[])
        .iter()
        .filter_map(|r| Some((r.item.as_str(), r.peak_rss_mib?)))
        .collect();
    println!();
    println!("\"wall\": median by the wall clock. \"cpu\": CPU time of all threads per repetition / threads");
    println!(
        "(what an idle machine would show). ratio = hint time / PyTorch time (< 1: hint faster)."
    );
    println!();
    println!("| figure | unit | hint wall | hint cpu | PyTorch wall | PyTorch cpu | ratio wall | ratio cpu | peak MiB hint | peak MiB PyTorch |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let wall = |m: &Metric| Some(m.wall);
    let cpu = |m: &Metric| m.cpu;
    let mut gemm_ratios = (Vec::new(), Vec::new());
    for r in ours {
        if let Some(e) = &r.error {
            println!("| {} | failed: {e} | | | | | | | | |", r.item);
            continue;
        }
        for (i, m) in r.metrics.iter().enumerate() {
            let t = theirs.get(m.key.as_str()).copied();
            let rw = t.and_then(|t| time_ratio(m, t, wall));
            let rc = t.and_then(|t| time_ratio(m, t, cpu));
            if m.key.starts_with("gemm.") {
                gemm_ratios.0.extend(rw);
                gemm_ratios.1.extend(rc);
            }
            let digits = if m.unit == "s" { 3 } else { 1 };
            let (peak, tpeak) = if i + 1 == r.metrics.len() {
                (
                    fmt(r.peak_rss_mib, 0),
                    fmt(their_peak.get(r.item.as_str()).copied(), 0),
                )
            } else {
                (String::new(), String::new())
            };
            println!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {peak} | {tpeak} |",
                m.key,
                m.unit,
                fmt(Some(m.wall), digits),
                fmt(m.cpu, digits),
                fmt(t.map(|t| t.wall), digits),
                fmt(t.and_then(|t| t.cpu), digits),
                fmt(rw, 2),
                fmt(rc, 2),
            );
        }
    }
    let geo =
        |v: &[f64]| (v.len() == 8).then(|| (v.iter().map(|x| x.ln()).sum::<f64>() / 8.0).exp());
    if torch.is_some() {
        println!(
            "GEMM geomean of time ratios over the 8 shapes: wall {}, cpu {}",
            fmt(geo(&gemm_ratios.0), 2),
            fmt(geo(&gemm_ratios.1), 2)
        );
    }
}

/// Writes `text` to `path` through a temporary file and a rename.
fn write_atomic(path: &Path, text: &str) -> Result<(), String> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text).map_err(|e| format!("--json {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("--json {}: {e}", path.display()))
}

#[cfg(test)]
mod median_tests {
    use super::*;

    fn result(wall: f64, cpu: Option<f64>, peak: f64, error: bool) -> ItemResult {
        ItemResult {
            item: "encoder_d128".into(),
            metrics: vec![Metric {
                key: "encoder.d128".into(),
                unit: "ms".into(),
                wall,
                cpu,
            }],
            peak_rss_mib: Some(peak),
            error: error.then(|| "crashed".to_string()),
        }
    }

    #[test]
    fn runs_combine_into_medians_and_the_largest_peak() {
        let runs = [
            result(30.0, Some(29.0), 20.0, false),
            result(10.0, None, 25.0, false),
            result(99.0, Some(99.0), 90.0, true),
            result(20.0, Some(19.0), 22.0, false),
        ];
        let m = median_result(&runs);
        assert!(m.error.is_none());
        assert_eq!(
            m.metrics[0].wall, 20.0,
            "median of 30, 10, 20 (the failed run is ignored)"
        );
        assert_eq!(m.metrics[0].cpu, Some(24.0), "median of 29 and 19");
        assert_eq!(m.peak_rss_mib, Some(25.0));
        let failed = median_result(&runs[2..3]);
        assert_eq!(failed.error.as_deref(), Some("crashed"));
    }
}
