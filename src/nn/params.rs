//! Parameter names and the ordered name → tensor map that checkpoints, the
//! optimiser state and the EMA copy are stored in.
//!
//! Every parameter has a hierarchical name that mirrors the PyTorch module path
//! it would have in the reference code, for example
//! `vae.encoder.layers.2.self_attn.in_proj_weight`. A layer owns its parameters
//! and knows only the last part of each name (`in_proj_weight`); its parent adds
//! its own segment (`self_attn`), and so on up to the model root. A PyTorch user
//! can therefore load a hint checkpoint with `safetensors.torch.load_file` and
//! feed it to `load_state_dict` of a module with the same structure.

use crate::tensor::Tensor;
use std::collections::HashMap;

/// Joins a module path and a child name with a dot, as PyTorch's
/// `named_parameters` does. An empty prefix means "the root".
///
/// ```
/// use hint::nn::params::join_name;
/// assert_eq!(join_name("", "weight"), "weight");
/// assert_eq!(join_name("encoder.layers.2", "norm1"), "encoder.layers.2.norm1");
/// ```
pub fn join_name(prefix: &str, child: &str) -> String {
    if prefix.is_empty() {
        child.to_string()
    } else if child.is_empty() {
        prefix.to_string()
    } else {
        format!("{prefix}.{child}")
    }
}

/// Checks that `name` is a well-formed parameter path: non-empty dot-separated
/// segments made of ASCII letters, digits and underscores. Returns the first
/// problem found, in words.
pub fn validate_name(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("the name is empty".to_string());
    }
    for seg in name.split('.') {
        if seg.is_empty() {
            return Err(format!("`{name}` has an empty segment"));
        }
        if let Some(c) = seg
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '_'))
        {
            return Err(format!("`{name}` contains the character {c:?}"));
        }
    }
    Ok(())
}

/// An ordered map from parameter name to tensor.
///
/// Insertion order is kept (it is the module order, which is the order a
/// PyTorch `state_dict` lists), and lookups by name are constant time. Names are
/// unique: inserting a name twice is a programming error and panics. Two maps
/// are equal when they hold the same names with equal tensors, in any order
/// (a safetensors file does not keep the order).
#[derive(Clone, Debug, Default)]
pub struct NamedTensors {
    entries: Vec<(String, Tensor)>,
    index: HashMap<String, usize>,
}

impl NamedTensors {
    /// An empty map.
    pub fn new() -> NamedTensors {
        NamedTensors::default()
    }

    /// Adds `tensor` under `name`. Panics if the name is malformed or already present.
    pub fn insert(&mut self, name: impl Into<String>, tensor: Tensor) {
        let name = name.into();
        if let Err(why) = validate_name(&name) {
            panic!("NamedTensors::insert: bad parameter name: {why}");
        }
        assert!(
            !self.index.contains_key(&name),
            "NamedTensors::insert: `{name}` is already present"
        );
        self.index.insert(name.clone(), self.entries.len());
        self.entries.push((name, tensor));
    }

    /// The tensor called `name`, if any.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }

    /// The tensor called `name`, mutably, if any.
    pub fn get_mut(&mut self, name: &str) -> Option<&mut Tensor> {
        match self.index.get(name) {
            Some(&i) => Some(&mut self.entries[i].1),
            None => None,
        }
    }

    /// Whether `name` is present.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Removes and returns the tensor called `name`, keeping the order of the rest.
    pub fn remove(&mut self, name: &str) -> Option<Tensor> {
        let i = self.index.remove(name)?;
        let (_, t) = self.entries.remove(i);
        for (n, _) in &self.entries[i..] {
            *self.index.get_mut(n).expect("index covers every entry") -= 1;
        }
        Some(t)
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the map holds no tensor.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// `(name, tensor)` pairs in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.entries.iter().map(|(n, t)| (n.as_str(), t))
    }

    /// `(name, tensor)` pairs in insertion order, tensors mutable.
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (&str, &mut Tensor)> {
        self.entries.iter_mut().map(|(n, t)| (n.as_str(), t))
    }

    /// The names in insertion order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(n, _)| n.as_str())
    }

    /// Total number of scalar values over all tensors (PyTorch's
    /// `sum(p.numel() for p in model.parameters())`).
    pub fn num_values(&self) -> usize {
        self.entries.iter().map(|(_, t)| t.numel()).sum()
    }

    /// `(name, shape)` pairs in insertion order: what a loader checks a file against.
    pub fn shapes(&self) -> Vec<(String, Vec<usize>)> {
        self.entries
            .iter()
            .map(|(n, t)| (n.clone(), t.shape().to_vec()))
            .collect()
    }

    /// A copy in which every name gets `prefix` in front (`prefix.name`).
    pub fn with_prefix(&self, prefix: &str) -> NamedTensors {
        let mut out = NamedTensors::new();
        for (n, t) in self.iter() {
            out.insert(join_name(prefix, n), t.clone());
        }
        out
    }

    /// The entries whose name starts with `prefix.`, with that prefix removed.
    pub fn strip_prefix(&self, prefix: &str) -> NamedTensors {
        let dotted = format!("{prefix}.");
        let mut out = NamedTensors::new();
        for (n, t) in self.iter() {
            if let Some(rest) = n.strip_prefix(&dotted) {
                out.insert(rest, t.clone());
            }
        }
        out
    }
}

impl PartialEq for NamedTensors {
    fn eq(&self, other: &NamedTensors) -> bool {
        self.len() == other.len() && self.iter().all(|(n, t)| other.get(n) == Some(t))
    }
}

impl IntoIterator for NamedTensors {
    type Item = (String, Tensor);
    type IntoIter = std::vec::IntoIter<(String, Tensor)>;
    /// The `(name, tensor)` pairs in insertion order, by value.
    fn into_iter(self) -> Self::IntoIter {
        self.entries.into_iter()
    }
}

impl FromIterator<(String, Tensor)> for NamedTensors {
    fn from_iter<I: IntoIterator<Item = (String, Tensor)>>(iter: I) -> NamedTensors {
        let mut out = NamedTensors::new();
        for (n, t) in iter {
            out.insert(n, t);
        }
        out
    }
}

/// A table of parameter counts per top-level module path, for `hint info`-style
/// summaries: the names are cut after `depth` segments and the counts summed.
///
/// With `depth = 2`, `vae.encoder.layers.0.linear1.weight` counts towards
/// `vae.encoder`. The table keeps the order in which each group first appears.
pub fn count_by_prefix(params: &NamedTensors, depth: usize) -> Vec<(String, usize)> {
    let mut out: Vec<(String, usize)> = Vec::new();
    let mut at: HashMap<String, usize> = HashMap::new();
    for (name, t) in params.iter() {
        let group: Vec<&str> = name.split('.').take(depth.max(1)).collect();
        let group = group.join(".");
        match at.get(&group) {
            Some(&i) => out[i].1 += t.numel(),
            None => {
                at.insert(group.clone(), out.len());
                out.push((group, t.numel()));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_join_like_pytorch_module_paths() {
        let layer = join_name(&join_name("vae.encoder", "layers"), "2");
        let attn = join_name(&layer, "self_attn");
        assert_eq!(
            join_name(&attn, "in_proj_weight"),
            "vae.encoder.layers.2.self_attn.in_proj_weight"
        );
        assert!(validate_name("vae.encoder.layers.2.self_attn.in_proj_weight").is_ok());
        assert!(validate_name("").is_err());
        assert!(validate_name("a..b").is_err());
        assert!(validate_name("a.b c").is_err());
        assert!(validate_name(".a").is_err());
    }

    #[test]
    fn map_keeps_order_counts_values_and_removes() {
        let mut m = NamedTensors::new();
        m.insert("b.weight", Tensor::zeros(&[3, 2]));
        m.insert("a.bias", Tensor::zeros(&[3]));
        m.insert("c", Tensor::zeros(&[]));
        assert_eq!(m.names().collect::<Vec<_>>(), ["b.weight", "a.bias", "c"]);
        assert_eq!(m.num_values(), 10);
        assert_eq!(m.remove("b.weight").map(|t| t.numel()), Some(6));
        assert_eq!(m.names().collect::<Vec<_>>(), ["a.bias", "c"]);
        assert_eq!(m.get("c").map(|t| t.numel()), Some(1));
        assert!(m.get("b.weight").is_none());
        let p = m.with_prefix("ema");
        assert_eq!(p.names().collect::<Vec<_>>(), ["ema.a.bias", "ema.c"]);
        assert_eq!(p.strip_prefix("ema"), m);
        let mut reordered = NamedTensors::new();
        reordered.insert("c", Tensor::zeros(&[]));
        reordered.insert("a.bias", Tensor::zeros(&[3]));
        assert_eq!(reordered, m);
        reordered.get_mut("c").expect("c").data_mut()[0] = 1.0;
        assert_ne!(reordered, m);
    }

    #[test]
    #[should_panic(expected = "already present")]
    fn duplicate_names_are_a_programming_error() {
        let mut m = NamedTensors::new();
        m.insert("w", Tensor::zeros(&[1]));
        m.insert("w", Tensor::zeros(&[1]));
    }

    #[test]
    fn counts_group_by_leading_segments() {
        let mut m = NamedTensors::new();
        m.insert("vae.encoder.w", Tensor::zeros(&[4]));
        m.insert("vae.decoder.w", Tensor::zeros(&[2]));
        m.insert("vae.encoder.b", Tensor::zeros(&[1]));
        m.insert("text.w", Tensor::zeros(&[3]));
        assert_eq!(
            count_by_prefix(&m, 2),
            vec![
                ("vae.encoder".to_string(), 5),
                ("vae.decoder".to_string(), 2),
                ("text.w".to_string(), 3)
            ]
        );
        assert_eq!(
            count_by_prefix(&m, 1),
            vec![("vae".to_string(), 7), ("text".to_string(), 3)]
        );
    }
}
