//! Running input normalization, the same as imitation's `networks.RunningNorm`: while training,
//! each batch updates a running mean and (population) variance with Chan et al.'s parallel
//! formula; the output is `(x - mean) / sqrt(var + eps)`.

use tch::{nn, Tensor};

/// imitation's `RunningNorm.eps`.
pub const RUNNING_NORM_EPS: f64 = 1e-5;

/// Running statistics held as non-trainable variables (`running_mean`, `running_var`, `count`),
/// so that they are saved and restored with the net.
#[derive(Debug)]
pub struct RunningNorm {
    /// shape: `[dim]`
    pub running_mean: Tensor,
    /// shape: `[dim]`
    pub running_var: Tensor,
    /// shape: `[]`: number of rows seen so far.
    pub count: Tensor,
}

impl RunningNorm {
    pub fn new(path: &nn::Path, dim: i64) -> Self {
        let running_mean = path.zeros_no_train("running_mean", &[dim]);
        let running_var = path.ones_no_train("running_var", &[dim]);
        let count = path.zeros_no_train("count", &[]);
        Self { running_mean, running_var, count }
    }

    /// Folds one batch into the running statistics. shape: `xs [batch, dim]`.
    pub fn update(&mut self, xs: &Tensor) {
        tch::no_grad(|| {
            let batch_mean = xs.mean_dim(0, false, tch::Kind::Float);
            let batch_var = xs.var_dim(0, false, false);
            let batch_count = xs.size()[0] as f64;
            let delta = &batch_mean - &self.running_mean;
            let tot_count = &self.count + batch_count;
            let new_mean = &self.running_mean + &delta * batch_count / &tot_count;
            let m_a = &self.running_var * &self.count;
            let m_b = batch_var * batch_count;
            let m2 = m_a + m_b + delta.square() * &self.count * batch_count / &tot_count;
            let new_var = m2 / &tot_count;
            self.running_mean.copy_(&new_mean);
            self.running_var.copy_(&new_var);
            self.count.copy_(&tot_count);
        });
    }

    /// `(x - mean) / sqrt(var + eps)`, updating the statistics first when `train` is set (as
    /// imitation does in `training` mode). shape: `[batch, dim] -> [batch, dim]`.
    pub fn forward_t(&mut self, xs: &Tensor, train: bool) -> Tensor {
        if train {
            self.update(xs);
        }
        self.normalize(xs)
    }

    /// Normalizes without touching the statistics.
    pub fn normalize(&self, xs: &Tensor) -> Tensor {
        (xs - &self.running_mean) / (&self.running_var + RUNNING_NORM_EPS).sqrt()
    }
}
