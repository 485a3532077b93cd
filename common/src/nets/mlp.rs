//! A multi-layer perceptron built from an [`MlpArch`] description, with the initialization that
//! Stable-Baselines3 uses for actor-critic nets (orthogonal weights, zero biases).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

pub use super::activation::Activation;

/// The random numbers that initialize a net: a ChaCha8 stream of its own, so that the same seed
/// gives the same weights whatever else runs in the process (libtorch's global generator is
/// shared by every thread).
#[derive(Debug, Clone)]
pub struct InitRng(pub ChaCha8Rng);

impl InitRng {
    pub fn seed_from_u64(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }

    fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.0.sample::<f32, _>(StandardNormal)).collect()
    }

    fn uniforms(&mut self, n: usize, bound: f32) -> Vec<f32> {
        (0..n).map(|_| self.0.random_range(-bound..=bound)).collect()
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

/// A linear layer sharing `l`'s parameter tensors.
pub fn shallow_clone_linear(l: &nn::Linear) -> nn::Linear {
    nn::Linear { ws: l.ws.shallow_clone(), bs: l.bs.as_ref().map(Tensor::shallow_clone) }
}

/// One linear layer `in_dim -> out_dim`, initialized from `rng`:
/// - `Orthogonal { gain }`: the Q of a QR decomposition of a standard-normal matrix, signs fixed
///   by R's diagonal, times `gain` (what `torch.nn.init.orthogonal_` does); zero bias.
/// - `TorchDefault`: weights and bias uniform in +-1/sqrt(in_dim), as `torch.nn.Linear`
///   (`kaiming_uniform_(a = sqrt(5))`).
pub fn linear(path: nn::Path, in_dim: i64, out_dim: i64, init: WeightInit, rng: &mut InitRng) -> nn::Linear {
    let zeros = nn::LinearConfig { ws_init: nn::Init::Const(0.0), bs_init: Some(nn::Init::Const(0.0)), bias: true };
    let mut layer = nn::linear(path, in_dim, out_dim, zeros);
    let (rows, cols) = (out_dim, in_dim);
    let (w, b) = match init {
        WeightInit::Orthogonal { gain } => {
            let a = Tensor::from_slice(&rng.normals((rows * cols) as usize)).view([rows, cols]);
            let a = if rows < cols { a.tr() } else { a };
            let (q, r) = Tensor::linalg_qr(&a, "reduced");
            let q = q * r.diag(0).sign();
            let q = if rows < cols { q.tr() } else { q };
            (q * gain, Tensor::zeros([rows], (tch::Kind::Float, tch::Device::Cpu)))
        }
        WeightInit::TorchDefault => {
            let bound = 1.0 / (in_dim as f32).sqrt();
            let w = Tensor::from_slice(&rng.uniforms((rows * cols) as usize, bound)).view([rows, cols]);
            (w, Tensor::from_slice(&rng.uniforms(rows as usize, bound)))
        }
    };
    tch::no_grad(|| {
        layer.ws.copy_(&w.to_kind(tch::Kind::Float));
        if let Some(bs) = &mut layer.bs {
            bs.copy_(&b);
        }
    });
    layer
}

impl Mlp {
    /// Builds the hidden layers with `hidden_init` and the output layer (if any) with `out_init`.
    pub fn new(path: &nn::Path, arch: MlpArch, hidden_init: WeightInit, out_init: WeightInit, rng: &mut InitRng) -> Self {
        let mut layers = Vec::new();
        let mut width = arch.in_dim;
        for (i, &h) in arch.hidden.iter().enumerate() {
            layers.push(linear(path / i, width, h, hidden_init, rng));
            width = h;
        }
        if let Some(out) = arch.out_dim {
            layers.push(linear(path / arch.hidden.len(), width, out, out_init, rng));
        }
        Self { arch, layers }
    }

    /// The same net sharing the same parameter tensors (and their gradients): for running it
    /// on another thread (`Tensor` is `Send` but not `Sync`).
    pub fn shallow_clone(&self) -> Self {
        Self { arch: self.arch.clone(), layers: self.layers.iter().map(shallow_clone_linear).collect() }
    }

    /// The linear layers in order (the activation follows each hidden one), for export.
    pub fn layers(&self) -> &[nn::Linear] {
        &self.layers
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
