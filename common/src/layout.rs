//! Observation layouts: a named, ordered list of scalar features, and the hash that every
//! dataset, reward net and policy checkpoint records so that a mismatch is refused (thesis 4.1.2,
//! "observation/model consistency").

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// An observation layout. Each feature is one `f32` in the observation vector, in this order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsLayout {
    /// The preset's name (`thesis`, `thesis+target`, `contact`) or a user's own.
    pub name: String,
    /// Feature names in order, for example `ee_x`, `stage`, `e_pick`.
    pub features: Vec<String>,
}

/// Raised when data made for one layout meets another.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "observation layout mismatch in {context}: expected `{expected_name}` (hash {expected_hash}, {expected_dim} features), found `{found_name}` (hash {found_hash}, {found_dim} features)"
)]
pub struct LayoutMismatch {
    pub context: String,
    pub expected_name: String,
    pub expected_hash: String,
    pub expected_dim: usize,
    pub found_name: String,
    pub found_hash: String,
    pub found_dim: usize,
}

impl ObsLayout {
    pub fn new(name: impl Into<String>, features: &[&str]) -> Self {
        Self { name: name.into(), features: features.iter().map(|f| f.to_string()).collect() }
    }

    /// Number of `f32` values in one observation.
    pub fn dim(&self) -> usize {
        self.features.len()
    }

    /// A stable hash of the ordered feature names (not of the preset's name, so two presets with
    /// the same features are interchangeable): the first 16 hex digits of SHA-256 over the names
    /// joined by newlines.
    pub fn hash(&self) -> String {
        let mut h = Sha256::new();
        for (i, f) in self.features.iter().enumerate() {
            if i > 0 {
                h.update(b"\n");
            }
            h.update(f.as_bytes());
        }
        hex::encode(&h.finalize()[..8])
    }

    /// Index of a feature by name.
    pub fn index_of(&self, feature: &str) -> Option<usize> {
        self.features.iter().position(|f| f == feature)
    }

    /// Ok when `found` (name and hash as recorded in a file) matches this layout.
    pub fn check(&self, context: &str, found_name: &str, found_hash: &str, found_dim: usize) -> Result<(), LayoutMismatch> {
        if found_hash == self.hash() && found_dim == self.dim() {
            return Ok(());
        }
        Err(LayoutMismatch {
            context: context.to_string(),
            expected_name: self.name.clone(),
            expected_hash: self.hash(),
            expected_dim: self.dim(),
            found_name: found_name.to_string(),
            found_hash: found_hash.to_string(),
            found_dim,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_depends_on_order_and_names_only() {
        let a = ObsLayout::new("a", &["x", "y"]);
        let b = ObsLayout::new("b", &["x", "y"]);
        let c = ObsLayout::new("a", &["y", "x"]);
        assert_eq!(a.hash(), b.hash());
        assert_ne!(a.hash(), c.hash());
        assert_eq!(a.hash().len(), 16);
    }

    #[test]
    fn check_names_both_layouts() {
        let a = ObsLayout::new("thesis", &["x", "y"]);
        let c = ObsLayout::new("other", &["x", "y", "z"]);
        let err = a.check("reward net", &c.name, &c.hash(), c.dim()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("thesis") && msg.contains("other") && msg.contains("reward net"), "{msg}");
    }
}
