//! Parity with PyTorch: every case of the fixture (forward outputs and every
//! gradient, AdamW steps, gradient clipping) must agree with PyTorch's values
//! to a max absolute error of 1e-4, and the comparison must notice a 1e-3
//! change of any single reference value.
//!
//! The fixture is `tests/fixtures/torch-parity.json` (a copy of
//! `../shared/fixtures/torch-parity.json`, computed by PyTorch in float64 from
//! float32-representable inputs), or the file named by `HINT_TORCH_PARITY`.
//! Run with `--nocapture` to see the worst error of each case.

mod nn_parity;

use nn_parity::cases;
use nn_parity::harness::{self, Case, Report, PERTURBATION, TOLERANCE};

/// Runs every case; returns the reports and the names no case function knows.
fn run_all() -> (Vec<(String, Report)>, Vec<String>) {
    let mut reports = Vec::new();
    let mut unknown = Vec::new();
    for (name, value) in harness::load_cases() {
        match cases::case_fn(&name) {
            Some(f) => reports.push((name.clone(), harness::run(&name, &value, f).1)),
            None => unknown.push(name),
        }
    }
    (reports, unknown)
}

#[test]
fn every_case_matches_pytorch() {
    let (reports, unknown) = run_all();
    println!("parity fixture: {}", harness::fixture_path().display());
    println!(
        "{:<42} {:>7} {:>12}  worst at",
        "case", "values", "max |err|"
    );
    let mut failed = Vec::new();
    for (name, r) in &reports {
        let mark = if r.passed() { "" } else { "  FAIL" };
        println!(
            "{name:<42} {:>7} {:>12.3e}  {}{mark}",
            r.values(),
            r.worst,
            r.worst_at
        );
        for p in &r.problems {
            println!("    {p}");
        }
        if !r.passed() {
            failed.push(format!("{name} (worst {:.3e} at {})", r.worst, r.worst_at));
        }
    }
    assert!(
        unknown.is_empty(),
        "fixture cases this test does not know how to run: {unknown:?}"
    );
    assert!(!reports.is_empty(), "the fixture has no cases");
    assert!(
        failed.is_empty(),
        "cases beyond the tolerance {TOLERANCE:e} or with problems: {failed:?}"
    );
}

#[test]
fn perturbing_any_reference_value_breaks_the_comparison() {
    let mut nudged = 0usize;
    for (name, value) in harness::load_cases() {
        let Some(f) = cases::case_fn(&name) else {
            continue; // reported by every_case_matches_pytorch
        };
        let (case, report) = harness::run(&name, &value, f);
        for check in &report.checks {
            for i in 0..check.reference.len() {
                for delta in [PERTURBATION, -PERTURBATION] {
                    let bent = case.perturbed(&check.place, i, delta);
                    let (_, r) = harness::run(&name, &bent, f);
                    assert!(
                        !r.passed(),
                        "case {name}: moving {}[{i}] by {delta:e} went unnoticed",
                        check.label()
                    );
                    nudged += 1;
                }
            }
        }
    }
    assert!(nudged > 0, "no reference value was perturbed");
    println!("{nudged} perturbed fixtures all failed the comparison");
}

/// The checker itself: a case that reports nothing, reads too little, or
/// returns the wrong number of values fails even with zero numeric error.
#[test]
fn the_checker_rejects_incomplete_cases() {
    let value = serde_json::json!({"x": [1.0, 2.0], "y": [1.0, 2.0], "extra": 3});
    fn compares_nothing(c: &Case) {
        let _ = c.f32s("x");
        let _ = c.f32s("y");
        let _ = c.f64("extra");
    }
    fn ignores_a_key(c: &Case) {
        c.compare("y", &c.f32s("x"));
    }
    fn wrong_length(c: &Case) {
        let _ = c.f64("extra");
        c.compare("y", &c.f32s("x")[..1]);
    }
    fn complete(c: &Case) {
        let _ = c.f64("extra");
        c.compare("y", &c.f32s("x"));
    }
    for f in [compares_nothing, ignores_a_key, wrong_length] {
        assert!(!harness::run("t", &value, f).1.passed());
    }
    assert!(harness::run("t", &value, complete).1.passed());
}
