//! Adam (Kingma and Ba, as in PyTorch: bias-corrected moments, `eps` outside the square root)
//! and global gradient-norm clipping.

use serde::{Deserialize, Serialize};

use crate::scalar::Scalar;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// CleanRL's PPO uses 1e-5 (PyTorch's default is 1e-8).
    pub eps: f64,
}

impl AdamConfig {
    /// Largest accepted `lr`. Adam moves each parameter by about `lr` a step whatever the
    /// gradient's scale, so a step size past 1 throws the weights of a tanh network past any
    /// useful range in one update; 1e308 was accepted and trained a whole budget of NaNs.
    pub const MAX_LR: f64 = 1.0;

    /// Refuses a step size or moment rate that cannot work; the error names the field.
    pub fn validate(&self) -> crate::error::Result<()> {
        let bad = |field: &'static str, reason: &str| {
            Err(crate::error::LearnerError::Config { field, reason: reason.into() })
        };
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return bad("adam.lr", "must be finite and non-negative");
        }
        if self.lr > Self::MAX_LR {
            return Err(crate::error::LearnerError::Config {
                field: "adam.lr",
                reason: format!("{} is too large (at most {})", self.lr, Self::MAX_LR),
            });
        }
        for (field, b) in [("adam.beta1", self.beta1), ("adam.beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return bad(field, "must be in [0, 1)");
            }
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return bad("adam.eps", "must be finite and positive");
        }
        Ok(())
    }
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { lr: 5e-4, beta1: 0.9, beta2: 0.999, eps: 1e-5 }
    }
}

/// Adam's state for one flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam<T> {
    pub step: u64,
    pub m: Vec<T>,
    pub v: Vec<T>,
}

impl<T: Scalar> Adam<T> {
    pub fn new(n: usize) -> Self {
        Adam { step: 0, m: vec![T::ZERO; n], v: vec![T::ZERO; n] }
    }

    /// One descent step `params -= lr * m_hat / (sqrt(v_hat) + eps)` on gradient `grad`.
    pub fn update(&mut self, cfg: &AdamConfig, params: &mut [T], grad: &[T]) {
        self.step += 1;
        let (b1, b2) = (T::from_f64(cfg.beta1), T::from_f64(cfg.beta2));
        let bc1 = 1.0 - cfg.beta1.powi(self.step as i32);
        let bc2 = 1.0 - cfg.beta2.powi(self.step as i32);
        let step_size = T::from_f64(cfg.lr / bc1);
        let inv_sqrt_bc2 = T::from_f64(1.0 / bc2.sqrt());
        let eps = T::from_f64(cfg.eps);
        let (m, v) = (&mut self.m[..], &mut self.v[..]);
        crate::nn::simd_dispatch!(
            fn adam_simd<T>(
                params: &mut [T],
                grad: &[T],
                m: &mut [T],
                v: &mut [T],
                b1: T,
                b2: T,
                step_size: T,
                inv_sqrt_bc2: T,
                eps: T,
            ) -> () {
                for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = b1 * *m + (T::ONE - b1) * g;
                    *v = b2 * *v + (T::ONE - b2) * g * g;
                    *p -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
                }
            }
        )
    }
}

/// Scales the gradients (taken together) so their joint norm is at most `max_norm`; returns the
/// norm before clipping.
pub fn clip_grad_norm<T: Scalar>(grads: &mut [&mut [T]], max_norm: f64) -> f64 {
    let total = grads.iter().map(|g| sum_squares(g)).sum::<f64>().sqrt();
    if total > max_norm {
        let scale = T::from_f64(max_norm / (total + 1e-6));
        grads.iter_mut().flat_map(|g| g.iter_mut()).for_each(|x| *x *= scale);
    }
    total
}

/// `sum x^2` in f64, in 8 interleaved partial sums (a fixed order, so deterministic): one
/// running sum would make every addition wait for the previous one.
fn sum_squares<T: Scalar>(v: &[T]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x.to_f64() * x.to_f64();
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]));
    for &x in tail {
        s += x.to_f64() * x.to_f64();
    }
    s
}
