//! The actor and the critic: a diagonal Gaussian policy with a state-independent log-std, and a
//! state-value net. Layout and initialization follow Stable-Baselines3's `ActorCriticPolicy`
//! (separate `pi` and `vf` MLPs, orthogonal init with gain sqrt(2) in the hidden layers, 0.01 for
//! the action mean and 1 for the value head, `log_std` starting at 0).

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use tch::nn::{self, Module};
use tch::Tensor;

use super::mlp::{linear, shallow_clone_linear, Activation, InitRng, Mlp, MlpArch, WeightInit};

/// The thesis's policy and value sizes (Stable-Baselines3 `net_arch=[256, 256]`, tanh).
pub const THESIS_HIDDEN: [i64; 2] = [256, 256];

/// What a Gaussian policy or a value net looks like; recorded in checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorCriticArch {
    pub obs_dim: i64,
    pub act_dim: i64,
    /// Hidden widths of the policy MLP. Default `[256, 256]`.
    pub pi_hidden: Vec<i64>,
    /// Hidden widths of the value MLP. Default `[256, 256]`.
    pub vf_hidden: Vec<i64>,
    pub activation: Activation,
    /// Initial value of every `log_std` entry (Stable-Baselines3's `log_std_init`, default 0).
    pub log_std_init: f64,
    /// Orthogonal initialization (Stable-Baselines3's `ortho_init`, default on).
    pub ortho_init: bool,
}

impl ActorCriticArch {
    /// The thesis's sizes for the given spaces.
    pub fn thesis(obs_dim: i64, act_dim: i64) -> Self {
        Self {
            obs_dim,
            act_dim,
            pi_hidden: THESIS_HIDDEN.to_vec(),
            vf_hidden: THESIS_HIDDEN.to_vec(),
            activation: Activation::Tanh,
            log_std_init: 0.0,
            ortho_init: true,
        }
    }

    fn init(&self, gain: f64) -> WeightInit {
        if self.ortho_init { WeightInit::Orthogonal { gain } } else { WeightInit::TorchDefault }
    }
}

/// `log N(x; mean, std)` summed over the last dimension (a diagonal Gaussian).
/// shape: `actions [batch, act_dim], mean [batch, act_dim], log_std [act_dim] -> [batch]`.
pub fn diag_gaussian_log_prob(actions: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let var = (log_std * 2.0).exp();
    let per_dim = -(actions - mean).square() / (var * 2.0) - log_std - (2.0 * PI).sqrt().ln();
    per_dim.sum_dim_intlist(-1, false, tch::Kind::Float)
}

/// Entropy of a diagonal Gaussian, summed over dimensions: `sum(0.5 + 0.5 ln(2 pi) + log_std)`.
/// shape: `log_std [act_dim] -> []`.
pub fn diag_gaussian_entropy(log_std: &Tensor) -> Tensor {
    (log_std + 0.5 + 0.5 * (2.0 * PI).ln()).sum(tch::Kind::Float)
}

/// pi(a | s) = N(mu(s), diag(exp(log_std))^2), `log_std` a free parameter (not a function of s).
#[derive(Debug)]
pub struct GaussianPolicy {
    pub latent: Mlp,
    pub action_net: nn::Linear,
    /// shape: `[act_dim]`
    pub log_std: Tensor,
}

impl GaussianPolicy {
    /// Registers `latent/*`, `action_net` and `log_std` under `path`.
    pub fn new(path: &nn::Path, arch: &ActorCriticArch, rng: &mut InitRng) -> Self {
        let latent_arch = MlpArch {
            in_dim: arch.obs_dim,
            hidden: arch.pi_hidden.clone(),
            out_dim: None,
            activation: arch.activation,
        };
        let latent = Mlp::new(&(path / "latent"), latent_arch, arch.init(2f64.sqrt()), arch.init(1.0), rng);
        let latent_dim = latent.arch.output_dim();
        let action_net = linear(path / "action_net", latent_dim, arch.act_dim, arch.init(0.01), rng);
        let log_std = path.var("log_std", &[arch.act_dim], nn::Init::Const(arch.log_std_init));
        Self { latent, action_net, log_std }
    }

    /// The mean action mu(s). shape: `[batch, obs_dim] -> [batch, act_dim]`.
    pub fn mean(&self, obs: &Tensor) -> Tensor {
        self.action_net.forward(&self.latent.forward(obs))
    }

    /// `(log pi(a|s) [batch], entropy [batch])`, Stable-Baselines3's `evaluate_actions`.
    pub fn evaluate_actions(&self, obs: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let mean = self.mean(obs);
        let log_prob = diag_gaussian_log_prob(actions, &mean, &self.log_std);
        let entropy = diag_gaussian_entropy(&self.log_std).expand([obs.size()[0]], false);
        (log_prob, entropy)
    }

    /// A sample `mu(s) + std * noise` for given standard-normal `noise [batch, act_dim]`, with its
    /// log-probability: `(actions [batch, act_dim], log_prob [batch])`. The caller owns the
    /// random numbers, so that runs are reproducible and resumable.
    pub fn sample_with_noise(&self, obs: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
        let mean = self.mean(obs);
        let actions = &mean + self.log_std.exp() * noise;
        let log_prob = diag_gaussian_log_prob(&actions, &mean, &self.log_std);
        (actions, log_prob)
    }
}

/// V(s). shape: `[batch, obs_dim] -> [batch]`.
#[derive(Debug)]
pub struct ValueNet {
    pub latent: Mlp,
    pub value_net: nn::Linear,
}

impl ValueNet {
    /// Registers `latent/*` and `value_net` under `path`.
    pub fn new(path: &nn::Path, arch: &ActorCriticArch, rng: &mut InitRng) -> Self {
        let latent_arch = MlpArch {
            in_dim: arch.obs_dim,
            hidden: arch.vf_hidden.clone(),
            out_dim: None,
            activation: arch.activation,
        };
        let latent = Mlp::new(&(path / "latent"), latent_arch, arch.init(2f64.sqrt()), arch.init(1.0), rng);
        let value_net = linear(path / "value_net", latent.arch.output_dim(), 1, arch.init(1.0), rng);
        Self { latent, value_net }
    }

    /// shape: `[batch, obs_dim] -> [batch]`.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        self.value_net.forward(&self.latent.forward(obs)).squeeze_dim(-1)
    }

    /// The same net on the same parameter tensors, for another thread.
    pub fn shallow_clone(&self) -> Self {
        Self { latent: self.latent.shallow_clone(), value_net: shallow_clone_linear(&self.value_net) }
    }
}
