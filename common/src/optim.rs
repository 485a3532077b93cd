//! Adam with inspectable, saveable state (tch's optimizer hides its state, and exact resume
//! needs it), computing exactly what `torch.optim.Adam` computes (no weight decay, no amsgrad),
//! and PyTorch's `clip_grad_norm_`.
//!
//! With [`Adam::fused_cpu`] the step and [`Adam::clip_grad_norm`] run as one pass of Rust over
//! each parameter's memory (CPU, float32, contiguous tensors) instead of about nine libtorch ops
//! per parameter, each allocating its result: the same arithmetic element by element, within
//! an ulp of libtorch's kernels (which may contract a multiply and an add into one rounding).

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
    /// Run [`Adam::step`] and [`Adam::clip_grad_norm`] as single passes of Rust over the
    /// parameters' memory where every tensor is on the CPU, float32 and contiguous (libtorch's
    /// ops otherwise). Off by [`Adam::new`]; `Ppo` turns it on.
    pub fused_cpu: bool,
}

impl Adam {
    pub fn new(vs: &nn::VarStore, beta1: f64, beta2: f64, eps: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let exp_avg = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let exp_avg_sq = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let (names, params) = vars.into_iter().unzip();
        Self { beta1, beta2, eps, step: 0, names, params, exp_avg, exp_avg_sq, fused_cpu: false }
    }

    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            if self.fused_cpu {
                let g = p.grad();
                if let Some((ptr, n)) = cpu_f32(&g) {
                    // SAFETY: a contiguous float32 CPU gradient of `n` elements, kept alive by
                    // `g`; no other thread touches it here. (A gradient has no graph of its own
                    // outside `create_graph` backward passes, which this crate never runs, so
                    // `detach_` has nothing to do.)
                    unsafe { std::slice::from_raw_parts_mut(ptr, n) }.fill(0.0);
                    continue;
                }
            }
            p.zero_grad();
        }
    }

    /// One Adam step with step size `lr`:
    /// m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2;
    /// p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    /// Parameters without a gradient are left alone, their moments too.
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let t = self.step as i32;
        let bias_correction1 = 1.0 - self.beta1.powi(t);
        let bias_correction2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = lr / bias_correction1;
        // The scalars as libtorch's float32 kernels see them.
        let c = AdamScalars {
            w1: (1.0 - self.beta1) as f32,
            b2: self.beta2 as f32,
            one_minus_b2: (1.0 - self.beta2) as f32,
            bc2_sqrt: bias_correction2_sqrt as f32,
            eps: self.eps as f32,
            neg_step: (-step_size) as f32,
        };
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.exp_avg).zip(&mut self.exp_avg_sq) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                if self.fused_cpu
                    && let (Some(ps), Some(gs), Some(ms), Some(vs)) = (cpu_f32(p), cpu_f32(&g), cpu_f32(m), cpu_f32(v))
                    && ps.1 == gs.1
                    && ps.1 == ms.1
                    && ps.1 == vs.1
                {
                    // SAFETY: four distinct contiguous float32 CPU tensors of `ps.1` elements (a
                    // parameter, its gradient and its two moment buffers, allocated apart), each
                    // alive for the call; no other thread touches them during the step.
                    unsafe {
                        let n = ps.1;
                        adam_fused(
                            std::slice::from_raw_parts_mut(ps.0, n),
                            std::slice::from_raw_parts(gs.0, n),
                            std::slice::from_raw_parts_mut(ms.0, n),
                            std::slice::from_raw_parts_mut(vs.0, n),
                            &c,
                        );
                    }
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

    /// [`clip_grad_norm`] over this optimizer's parameters; with [`Adam::fused_cpu`] (and every
    /// gradient a contiguous float32 CPU tensor) as two passes of Rust over the gradients, the
    /// norm accumulated in f64.
    pub fn clip_grad_norm(&self, max_norm: f64) -> f64 {
        if !self.fused_cpu {
            return clip_grad_norm(&self.params, max_norm);
        }
        let grads: Vec<Tensor> = self.params.iter().map(|p| p.grad()).filter(|g| g.defined()).collect();
        let slices: Option<Vec<(*mut f32, usize)>> = grads.iter().map(cpu_f32).collect();
        let Some(slices) = slices else {
            return clip_grad_norm(&self.params, max_norm);
        };
        // SAFETY: each gradient is a contiguous float32 CPU tensor of that many elements, kept
        // alive by `grads`, distinct from the others; no other thread touches them here.
        let sumsq: f64 = slices.iter().map(|&(p, n)| sum_squares(unsafe { std::slice::from_raw_parts(p, n) })).sum();
        // torch: a float32 total_norm; clip_coef = max_norm / (total_norm + 1e-6), which Python
        // computes as reciprocal times max_norm; clamped to 1.
        let total_norm = sumsq.sqrt() as f32;
        let clip_coef = (total_norm + 1e-6).recip() * max_norm as f32;
        if clip_coef < 1.0 {
            for &(p, n) in &slices {
                // SAFETY: as above.
                for x in unsafe { std::slice::from_raw_parts_mut(p, n) } {
                    *x *= clip_coef;
                }
            }
        }
        total_norm as f64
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

/// The scalars of one Adam step, in float32 as libtorch's kernels use them.
struct AdamScalars {
    /// The lerp weight 1 - beta1.
    w1: f32,
    b2: f32,
    one_minus_b2: f32,
    bc2_sqrt: f32,
    eps: f32,
    /// -lr / (1 - beta1^t)
    neg_step: f32,
}

/// The sum of squares in f64, in eight lanes (so that it vectorizes).
fn sum_squares(x: &[f32]) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest: f64 = chunks.remainder().iter().map(|&a| a as f64 * a as f64).sum();
    for c in chunks {
        for (a, &b) in acc.iter_mut().zip(c) {
            *a += b as f64 * b as f64;
        }
    }
    acc.iter().sum::<f64>() + rest
}

/// `(data pointer, elements)` of a defined, contiguous float32 CPU tensor.
fn cpu_f32(t: &Tensor) -> Option<(*mut f32, usize)> {
    (t.defined() && t.device() == tch::Device::Cpu && t.kind() == tch::Kind::Float && t.is_contiguous()).then(|| (t.data_ptr() as *mut f32, t.numel()))
}

/// [`Adam::step`]'s libtorch ops for one parameter, element by element in one pass:
/// `m.lerp_(g, 1 - b1)` (libtorch: `fma(w, g - m, m)` for a weight below 0.5), `v.mul_(b2)`,
/// `v.addcmul_(g * (1 - b2), g)`, `p.addcdiv_(m * -step, sqrt(v) / bc2 + eps)`.
#[inline(always)]
fn adam_kernel(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamScalars) {
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let mi = c.w1.mul_add(g - *m, *m);
        let vi = *v * c.b2 + g * c.one_minus_b2 * g;
        *m = mi;
        *v = vi;
        *p += mi * c.neg_step / (vi.sqrt() / c.bc2_sqrt + c.eps);
    }
}

/// [`adam_kernel`] compiled for AVX2 and FMA where the CPU has them (the same results: Rust
/// fuses no multiply-add it was not asked to, and `mul_add` is one rounding either way).
fn adam_fused(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamScalars) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamScalars) {
            adam_kernel(p, g, m, v, c)
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            unsafe { avx2(p, g, m, v, c) };
            return;
        }
    }
    adam_kernel(p, g, m, v, c)
}
