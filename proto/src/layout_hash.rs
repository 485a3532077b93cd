//! The observation-layout hash as it travels: 16 hex digits in gRPC messages and files, a `u64`
//! in binary headers (the same number).

use std::fmt;

/// An observation layout's hash (`pnp_common::ObsLayout::hash`, 16 lowercase hex digits) as a
/// number. `LayoutHash::from_hex(&layout.hash())` gives the value the binary formats carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct LayoutHash(pub u64);

/// A layout hash that is not 16 hex digits.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("layout hash must be 16 hex digits, got `{0}`")]
pub struct BadLayoutHash(pub String);

impl LayoutHash {
    pub fn from_hex(hex: &str) -> Result<Self, BadLayoutHash> {
        if hex.len() != 16 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(BadLayoutHash(hex.to_string()));
        }
        u64::from_str_radix(hex, 16).map(LayoutHash).map_err(|_| BadLayoutHash(hex.to_string()))
    }
}

impl fmt::Display for LayoutHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

impl std::str::FromStr for LayoutHash {
    type Err = BadLayoutHash;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::from_hex(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_round_trip() {
        let h = LayoutHash::from_hex("00ab34ef56cd7890").unwrap();
        assert_eq!(h.to_string(), "00ab34ef56cd7890");
        assert!(LayoutHash::from_hex("00ab").is_err());
        assert!(LayoutHash::from_hex("+0ab34ef56cd7890").is_err());
    }
}
