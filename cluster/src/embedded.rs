//! `pnp train`.
