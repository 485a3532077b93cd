//! Adam with inspectable, saveable state (tch's optimizer hides its state, and exact resume
//! needs it), computing exactly what `torch.optim.Adam` computes (no weight decay, no amsgrad),
//! and PyTorch's `clip_grad_norm_`.

use std::collections::BTreeMap;

use tch::{nn, Tensor};

/// `torch.optim.Adam` over the trainable variables of one var store, in name order.
#[derive(Debug)]
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Number of steps taken (torch's per-parameter `step`; shared here).
    pub step: i64,
    names: Vec<String>,
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
}

impl Adam {
    pub fn new(vs: &nn::VarStore, beta1: f64, beta2: f64, eps: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let exp_avg = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let exp_avg_sq = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let (names, params) = vars.into_iter().unzip();
        Self { beta1, beta2, eps, step: 0, names, params, exp_avg, exp_avg_sq }
    }

    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// One Adam step with step size `lr`:
    /// m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2;
    /// p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let t = self.step as i32;
        let bias_correction1 = 1.0 - self.beta1.powi(t);
        let bias_correction2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = lr / bias_correction1;
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.exp_avg).zip(&mut self.exp_avg_sq) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.addcmul_(&(&g * (1.0 - self.beta2)), &g);
                let denom = v.sqrt() / bias_correction2_sqrt + self.eps;
                let _ = p.addcdiv_(&(&*m * -step_size), &denom);
            }
        });
    }

    /// The moment estimates by parameter name (`<name>.exp_avg`, `<name>.exp_avg_sq`) and the
    /// step count, for checkpoints.
    pub fn state_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (i, n) in self.names.iter().enumerate() {
            out.insert(format!("{n}.exp_avg"), self.exp_avg[i].shallow_clone());
            out.insert(format!("{n}.exp_avg_sq"), self.exp_avg_sq[i].shallow_clone());
        }
        out.insert("step".into(), Tensor::from_slice(&[self.step]));
        out
    }

    /// Restores what [`Adam::state_tensors`] returned; names the first missing or misshapen entry.
    pub fn load_state_tensors(&mut self, state: &BTreeMap<String, Tensor>) -> Result<(), String> {
        let get = |k: &str| state.get(k).ok_or_else(|| format!("optimizer state lacks `{k}`"));
        for i in 0..self.names.len() {
            let n = &self.names[i];
            for (suffix, dst) in [("exp_avg", &mut self.exp_avg[i]), ("exp_avg_sq", &mut self.exp_avg_sq[i])] {
                let src = get(&format!("{n}.{suffix}"))?;
                if src.size() != dst.size() {
                    return Err(format!("optimizer state `{n}.{suffix}` has shape {:?}, parameter has {:?}", src.size(), dst.size()));
                }
                tch::no_grad(|| dst.copy_(src));
            }
        }
        self.step = get("step")?.int64_value(&[0]);
        Ok(())
    }
}

/// PyTorch's `clip_grad_norm_`: scales all gradients by `min(1, max_norm / (total_norm + 1e-6))`
/// where `total_norm` is the 2-norm over all of them. Returns `total_norm` before clipping.
pub fn clip_grad_norm(params: &[Tensor], max_norm: f64) -> f64 {
    tch::no_grad(|| {
        let grads: Vec<Tensor> = params.iter().map(|p| p.grad()).filter(|g| g.defined()).collect();
        if grads.is_empty() {
            return 0.0;
        }
        let norms: Vec<Tensor> = grads.iter().map(|g| g.norm()).collect();
        let total_norm = Tensor::stack(&norms, 0).norm();
        let clip_coef = (&total_norm + 1e-6).reciprocal() * max_norm;
        let clip_coef_clamped = clip_coef.clamp_max(1.0);
        for mut g in grads {
            let _ = g.g_mul_(&clip_coef_clamped);
        }
        total_norm.double_value(&[])
    })
}
