//! The model, one stage per file. Shared here: turning weight-source tensors into GPU tensors.
pub mod config;
pub mod decoder;
pub mod media;
pub mod perceiver;
pub mod petr;
pub mod policy_head;
pub mod reference_points;
pub mod uvformer;
pub mod vit;

use crate::error::Result;
use crate::gpu::{GpuContext, GpuTensor};
use crate::ops::layernorm::LayerNormW;
use crate::ops::Linear;
use crate::weights::{TensorSpec, WeightSource};

/// Transpose a row-major [rows, cols] matrix.
pub fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = v[r * cols + c];
        }
    }
    out
}

/// Uploads tensors from a source by spec; one instance per model load.
pub struct Loader<'a> {
    pub ctx: &'a GpuContext,
    pub src: &'a dyn WeightSource,
}

impl Loader<'_> {
    pub fn tensor(&self, spec: &TensorSpec) -> Result<GpuTensor> {
        let v = self.src.load(spec)?;
        self.ctx.upload(&spec.name, &spec.shape, &v)
    }

    /// An nn.Linear (weight [N, K], or any [N, ...] flattened to K), stored transposed [K, N].
    pub fn linear(&self, w: &TensorSpec, b: Option<&TensorSpec>) -> Result<Linear> {
        self.linear_scaled(w, b, 1.0)
    }

    /// A linear layer whose weight (not bias) is multiplied by `scale` (folded constant gates).
    pub fn linear_scaled(&self, w: &TensorSpec, b: Option<&TensorSpec>, scale: f32) -> Result<Linear> {
        let n = w.shape[0];
        let k: usize = w.shape[1..].iter().product();
        let mut v = self.src.load(w)?;
        if scale != 1.0 {
            v.iter_mut().for_each(|x| *x *= scale);
        }
        let w_t = self.ctx.upload(&w.name, &[k, n], &transpose(&v, n, k))?;
        let bias = match b {
            Some(b) => Some(self.tensor(b)?),
            None => None,
        };
        Ok(Linear { w_t, bias })
    }

    pub fn layernorm(&self, g: &TensorSpec, b: Option<&TensorSpec>, eps: f64) -> Result<LayerNormW> {
        Ok(LayerNormW {
            gamma: self.tensor(g)?,
            beta: match b {
                Some(b) => Some(self.tensor(b)?),
                None => None,
            },
            eps: eps as f32,
        })
    }
}
