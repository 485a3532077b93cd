//! The non-linearity of a net's hidden layers: named in run specs, so it is here without
//! libtorch (the `torch` feature adds only what applies it).

use serde::{Deserialize, Serialize};

/// The non-linearity between hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `tanh`: the thesis's (and Stable-Baselines3's) default for policy and value nets.
    Tanh,
    /// `relu`: imitation's default for reward nets.
    Relu,
}

#[cfg(feature = "torch")]
impl Activation {
    pub fn apply(self, xs: &tch::Tensor) -> tch::Tensor {
        match self {
            Activation::Tanh => xs.tanh(),
            Activation::Relu => xs.relu(),
        }
    }
}
