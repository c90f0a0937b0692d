//! The machinery of the PyTorch parity test: read a fixture case, hand its
//! inputs to the code under test, compare what comes back with the reference
//! values, and prove the comparison has teeth by perturbing every reference
//! value in turn.
//!
//! A case function reads inputs with [`Case::f32s`], [`Case::tensor`] and
//! friends and reports each output with [`Case::compare`]; the key it names
//! holds the reference. Every key of a case must be read by the case function
//! (a fixture field nobody looks at fails the test), and documentation fields
//! that state a convention are checked word for word with [`Case::convention`].

use hint::tensor::Tensor;
use serde_json::{Map, Value};
use std::cell::RefCell;
use std::collections::BTreeSet;
use std::path::PathBuf;

/// Largest absolute error tolerated between our value and PyTorch's.
pub const TOLERANCE: f64 = 1e-4;
/// The size of the nudge each reference value gets in the companion check.
pub const PERTURBATION: f64 = 1e-3;

/// Where a reference value lives in the case's JSON.
#[derive(Clone, Debug)]
pub struct Place {
    /// The key.
    pub key: String,
    /// For a list of lists, which inner list.
    pub row: Option<usize>,
    /// For an object of named arrays, which entry.
    pub entry: Option<String>,
}

/// One output compared against its reference.
pub struct Check {
    /// Where the reference came from.
    pub place: Place,
    /// Our numbers.
    pub ours: Vec<f32>,
    /// PyTorch's numbers.
    pub reference: Vec<f64>,
}

impl Check {
    /// A label such as `dweight` or `w_after_each_step[2]`.
    pub fn label(&self) -> String {
        match (&self.place.row, &self.place.entry) {
            (Some(r), _) => format!("{}[{r}]", self.place.key),
            (None, Some(e)) => format!("{}.{e}", self.place.key),
            (None, None) => self.place.key.clone(),
        }
    }
}

/// One fixture case being run: its JSON, the keys read so far and the checks made.
pub struct Case {
    /// The case's name in the fixture.
    pub name: String,
    map: Map<String, Value>,
    read: RefCell<BTreeSet<String>>,
    checks: RefCell<Vec<Check>>,
}

fn as_f64s(v: &Value, what: &str) -> Vec<f64> {
    match v {
        Value::Number(n) => vec![n.as_f64().unwrap_or(f64::NAN)],
        Value::Array(a) => a
            .iter()
            .map(|x| {
                x.as_f64()
                    .unwrap_or_else(|| panic!("{what}: {x} is not a number"))
            })
            .collect(),
        other => panic!("{what}: expected numbers, found {other}"),
    }
}

impl Case {
    /// Wraps one case's JSON object.
    pub fn new(name: &str, value: &Value) -> Case {
        let map = value
            .as_object()
            .unwrap_or_else(|| panic!("case {name} is not a JSON object"))
            .clone();
        Case {
            name: name.to_string(),
            map,
            read: RefCell::new(BTreeSet::new()),
            checks: RefCell::new(Vec::new()),
        }
    }

    /// The raw value of `key`, marking it read. Panics if absent.
    pub fn value(&self, key: &str) -> &Value {
        self.read.borrow_mut().insert(key.to_string());
        self.map
            .get(key)
            .unwrap_or_else(|| panic!("case {} lacks the key `{key}`", self.name))
    }

    fn what(&self, key: &str) -> String {
        format!("case {} key `{key}`", self.name)
    }

    /// The numbers of `key` as f32 (the fixture's inputs are f32-representable).
    pub fn f32s(&self, key: &str) -> Vec<f32> {
        as_f64s(self.value(key), &self.what(key))
            .into_iter()
            .map(|x| x as f32)
            .collect()
    }

    /// Row `row` of a list of lists under `key`, as f32.
    pub fn f32s_row(&self, key: &str, row: usize) -> Vec<f32> {
        let rows = self.value(key).as_array().expect("a list of lists");
        as_f64s(&rows[row], &self.what(key))
            .into_iter()
            .map(|x| x as f32)
            .collect()
    }

    /// The number of inner lists under `key`.
    pub fn rows(&self, key: &str) -> usize {
        self.value(key)
            .as_array()
            .unwrap_or_else(|| panic!("{} is not a list", self.what(key)))
            .len()
    }

    /// The names of the object under `key` (named arrays such as `params`).
    pub fn entries(&self, key: &str) -> Vec<String> {
        let what = self.what(key);
        self.value(key)
            .as_object()
            .unwrap_or_else(|| panic!("{what} is not an object"))
            .keys()
            .cloned()
            .collect()
    }

    /// Entry `entry` of the object under `key`, marking it read.
    pub fn entry(&self, key: &str, entry: &str) -> &Value {
        self.read.borrow_mut().insert(format!("{key}/{entry}"));
        self.value(key)
            .get(entry)
            .unwrap_or_else(|| panic!("case {}: `{key}` lacks `{entry}`", self.name))
    }

    /// The numbers of entry `entry` of the object under `key`, as f32.
    pub fn f32s_in(&self, key: &str, entry: &str) -> Vec<f32> {
        as_f64s(
            self.entry(key, entry),
            &format!("{}.{entry}", self.what(key)),
        )
        .into_iter()
        .map(|x| x as f32)
        .collect()
    }

    /// The sizes of entry `entry` of the object under `key` (a shape).
    pub fn shape_in(&self, key: &str, entry: &str) -> Vec<usize> {
        as_f64s(
            self.entry(key, entry),
            &format!("{}.{entry}", self.what(key)),
        )
        .into_iter()
        .map(|x| x as usize)
        .collect()
    }

    /// Compares `ours` with entry `entry` of the object under `key`.
    pub fn compare_in(&self, key: &str, entry: &str, ours: &[f32]) {
        let reference = as_f64s(
            self.entry(key, entry),
            &format!("{}.{entry}", self.what(key)),
        );
        self.checks.borrow_mut().push(Check {
            place: Place {
                key: key.to_string(),
                row: None,
                entry: Some(entry.to_string()),
            },
            ours: ours.to_vec(),
            reference,
        });
    }

    /// The numbers of `key` as a tensor of `shape`.
    pub fn tensor(&self, key: &str, shape: &[usize]) -> Tensor {
        Tensor::from_vec(self.f32s(key), shape)
    }

    /// A shape (a list of sizes).
    pub fn shape(&self, key: &str) -> Vec<usize> {
        self.usizes(key)
    }

    /// A list of non-negative integers (shapes, masks).
    pub fn usizes(&self, key: &str) -> Vec<usize> {
        let what = self.what(key);
        self.value(key)
            .as_array()
            .unwrap_or_else(|| panic!("{what} is not a list"))
            .iter()
            .map(|x| {
                x.as_u64()
                    .unwrap_or_else(|| panic!("{what}: {x} is not a size")) as usize
            })
            .collect()
    }

    /// A single non-negative integer.
    pub fn usize(&self, key: &str) -> usize {
        let what = self.what(key);
        self.value(key)
            .as_u64()
            .unwrap_or_else(|| panic!("{what} is not a size")) as usize
    }

    /// A single number.
    pub fn f64(&self, key: &str) -> f64 {
        let what = self.what(key);
        self.value(key)
            .as_f64()
            .unwrap_or_else(|| panic!("{what} is not a number"))
    }

    /// A documentation string whose exact wording states a convention the
    /// case function relies on; a fixture that says otherwise fails here.
    pub fn convention(&self, key: &str, expected: &str) {
        let got = self.value(key).as_str().unwrap_or("<not a string>");
        assert_eq!(
            got, expected,
            "case {}: `{key}` states a convention this test does not implement",
            self.name
        );
    }

    /// A free-text note that carries no number (read so it counts as used).
    pub fn note(&self, key: &str) {
        let what = self.what(key);
        assert!(self.value(key).is_string(), "{what} is not a string");
    }

    /// Compares `ours` with the reference numbers under `key`.
    pub fn compare(&self, key: &str, ours: &[f32]) {
        let reference = as_f64s(self.value(key), &self.what(key));
        self.checks.borrow_mut().push(Check {
            place: Place {
                key: key.to_string(),
                row: None,
                entry: None,
            },
            ours: ours.to_vec(),
            reference,
        });
    }

    /// Compares `ours` with row `row` of the list of lists under `key`.
    pub fn compare_row(&self, key: &str, row: usize, ours: &[f32]) {
        let rows = self.value(key).as_array().expect("a list of lists");
        let reference = as_f64s(&rows[row], &self.what(key));
        self.checks.borrow_mut().push(Check {
            place: Place {
                key: key.to_string(),
                row: Some(row),
                entry: None,
            },
            ours: ours.to_vec(),
            reference,
        });
    }

    /// The keys nobody read; for an object of named arrays, the entries
    /// nobody read (as `key/entry`).
    fn unread(&self) -> Vec<String> {
        let read = self.read.borrow();
        let mut out = Vec::new();
        for (k, v) in &self.map {
            if !read.contains(k) {
                out.push(k.clone());
            } else if let Value::Object(entries) = v {
                for e in entries.keys() {
                    let name = format!("{k}/{e}");
                    if !read.contains(&name) {
                        out.push(name);
                    }
                }
            }
        }
        out
    }

    /// A copy with the reference value at `place`, index `i`, moved by `delta`.
    pub fn perturbed(&self, place: &Place, i: usize, delta: f64) -> Value {
        let mut map = self.map.clone();
        let mut slot = map.get_mut(&place.key).expect("key present");
        if let Some(r) = place.row {
            slot = &mut slot.as_array_mut().expect("rows")[r];
        }
        if let Some(e) = &place.entry {
            slot = slot.get_mut(e.as_str()).expect("entry present");
        }
        let target = match slot {
            Value::Array(a) => &mut a[i],
            scalar => scalar,
        };
        let v = target.as_f64().expect("a number");
        *target = serde_json::json!(v + delta);
        Value::Object(map)
    }
}

/// The outcome of one case.
pub struct Report {
    /// The checks made, in order.
    pub checks: Vec<Check>,
    /// Problems that are not numeric errors (length mismatch, non-finite values,
    /// fixture keys nobody read).
    pub problems: Vec<String>,
    /// The largest absolute error over all checks.
    pub worst: f64,
    /// Where the largest error is: `label[index]`.
    pub worst_at: String,
}

impl Report {
    /// Whether the case agrees with PyTorch within [`TOLERANCE`].
    pub fn passed(&self) -> bool {
        self.problems.is_empty() && self.worst <= TOLERANCE
    }

    /// Number of reference values compared.
    pub fn values(&self) -> usize {
        self.checks.iter().map(|c| c.reference.len()).sum()
    }
}

/// Runs `f` on the case and measures every comparison it made.
pub fn run(name: &str, value: &Value, f: fn(&Case)) -> (Case, Report) {
    let case = Case::new(name, value);
    f(&case);
    let mut problems = Vec::new();
    let unread = case.unread();
    if !unread.is_empty() {
        problems.push(format!("fixture keys not used by the test: {unread:?}"));
    }
    let checks = std::mem::take(&mut *case.checks.borrow_mut());
    if checks.is_empty() {
        problems.push("no output was compared".to_string());
    }
    let (mut worst, mut worst_at) = (0.0f64, String::from("-"));
    for c in &checks {
        if c.ours.len() != c.reference.len() {
            problems.push(format!(
                "{}: {} values, PyTorch has {}",
                c.label(),
                c.ours.len(),
                c.reference.len()
            ));
            continue;
        }
        for (i, (&a, &b)) in c.ours.iter().zip(&c.reference).enumerate() {
            let err = (a as f64 - b).abs();
            if !err.is_finite() {
                problems.push(format!("{}[{i}]: ours {a}, PyTorch {b}", c.label()));
            } else if err > worst {
                worst = err;
                worst_at = format!("{}[{i}]", c.label());
            }
        }
    }
    (
        case,
        Report {
            checks,
            problems,
            worst,
            worst_at,
        },
    )
}

/// The fixture file: `HINT_TORCH_PARITY` when set, else the copy in tests/fixtures.
pub fn fixture_path() -> PathBuf {
    match std::env::var_os("HINT_TORCH_PARITY") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch-parity.json"),
    }
}

/// The fixture's cases, by name.
pub fn load_cases() -> Vec<(String, Value)> {
    let path = fixture_path();
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read the parity fixture {}: {e}", path.display()));
    let json: Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("parity fixture {} is not JSON: {e}", path.display()));
    let cases = json
        .get("cases")
        .and_then(Value::as_object)
        .unwrap_or_else(|| panic!("parity fixture {} has no `cases` object", path.display()));
    cases.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
}
