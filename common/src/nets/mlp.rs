//! A multi-layer perceptron built from an [`MlpArch`] description, with the initialization that
//! Stable-Baselines3 uses for actor-critic nets (orthogonal weights, zero biases).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

/// The non-linearity between hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `tanh`: the thesis's (and Stable-Baselines3's) default for policy and value nets.
    Tanh,
    /// `relu`: imitation's default for reward nets.
    Relu,
}

impl Activation {
    pub fn apply(self, xs: &Tensor) -> Tensor {
        match self {
            Activation::Tanh => xs.tanh(),
            Activation::Relu => xs.relu(),
        }
    }
}

/// How the weights of a new net are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightInit {
    /// Orthogonal weights with this gain and zero biases (Stable-Baselines3's `ortho_init`).
    Orthogonal { gain: f64 },
    /// PyTorch's default for `nn.Linear` (Kaiming-uniform weights, uniform biases), as imitation's
    /// reward nets get.
    TorchDefault,
}

/// The shape of an MLP: `in_dim -> hidden[0] -> ... -> hidden[n-1] [-> out_dim]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MlpArch {
    pub in_dim: i64,
    pub hidden: Vec<i64>,
    /// A final linear layer without activation, or `None` to end on the last hidden activation
    /// (a "latent" extractor, as in Stable-Baselines3's `mlp_extractor`).
    pub out_dim: Option<i64>,
    pub activation: Activation,
}

impl MlpArch {
    /// Width of the output: `out_dim`, or the last hidden width, or `in_dim` for an empty net.
    pub fn output_dim(&self) -> i64 {
        self.out_dim.or(self.hidden.last().copied()).unwrap_or(self.in_dim)
    }
}

/// A built MLP. Layers are registered as `path/0`, `path/1`, ... in the var store.
#[derive(Debug)]
pub struct Mlp {
    pub arch: MlpArch,
    layers: Vec<nn::Linear>,
}

fn linear_config(init: WeightInit) -> nn::LinearConfig {
    match init {
        WeightInit::Orthogonal { gain } => nn::LinearConfig {
            ws_init: nn::Init::Orthogonal { gain },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
        WeightInit::TorchDefault => nn::LinearConfig {
            // torch.nn.Linear: kaiming_uniform_(a = sqrt(5)), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
            ws_init: nn::Init::Kaiming {
                dist: nn::init::NormalOrUniform::Uniform,
                fan: nn::init::FanInOut::FanIn,
                non_linearity: nn::init::NonLinearity::ExplicitGain(1.0 / 3f64.sqrt()),
            },
            bs_init: None,
            bias: true,
        },
    }
}

/// One linear layer `in_dim -> out_dim` with the given initialization.
pub fn linear(path: nn::Path, in_dim: i64, out_dim: i64, init: WeightInit) -> nn::Linear {
    nn::linear(path, in_dim, out_dim, linear_config(init))
}

impl Mlp {
    /// Builds the hidden layers with `hidden_init` and the output layer (if any) with `out_init`.
    pub fn new(path: &nn::Path, arch: MlpArch, hidden_init: WeightInit, out_init: WeightInit) -> Self {
        let mut layers = Vec::new();
        let mut width = arch.in_dim;
        for (i, &h) in arch.hidden.iter().enumerate() {
            layers.push(linear(path / i, width, h, hidden_init));
            width = h;
        }
        if let Some(out) = arch.out_dim {
            layers.push(linear(path / arch.hidden.len(), width, out, out_init));
        }
        Self { arch, layers }
    }

    /// shape: `[batch, in_dim] -> [batch, output_dim]`.
    pub fn forward(&self, xs: &Tensor) -> Tensor {
        let n_hidden = self.arch.hidden.len();
        let mut x = xs.shallow_clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x);
            if i < n_hidden {
                x = self.arch.activation.apply(&x);
            }
        }
        x
    }
}
