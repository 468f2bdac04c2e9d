//! The model, one stage per file. Shared here: turning weight-source tensors into GPU tensors.
pub mod config;
pub mod decoder;
pub mod media;
pub mod occupancy;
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
pub use crate::ops::WeightStorage;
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
    /// How matmul weights (Linear layers' weights only: not biases, norms, embeddings or other
    /// tensors) are stored on the GPU. Default f32.
    pub weight_storage: WeightStorage,
    progress: Option<Progress>,
}

/// A one-line progress report on stderr while a large file loads (terminals only).
struct Progress {
    total: u64,
    done: std::cell::Cell<u64>,
    shown: std::cell::Cell<u64>,
}

impl Progress {
    fn add(&self, bytes: u64) {
        let done = self.done.get() + bytes;
        self.done.set(done);
        let pct = done * 100 / self.total.max(1);
        if pct != self.shown.get() {
            self.shown.set(pct);
            eprint!("\rloading weights: {pct:>3}% ({:.2} / {:.2} GB)", done as f64 / 1e9, self.total as f64 / 1e9);
            if pct >= 100 {
                eprintln!();
            }
        }
    }
}

impl<'a> Loader<'a> {
    pub fn new(ctx: &'a GpuContext, src: &'a dyn WeightSource) -> Self {
        Self { ctx, src, weight_storage: WeightStorage::F32, progress: None }
    }

    /// Report progress on stderr when it is a terminal and the model is large (over 256 MB).
    pub fn with_progress(ctx: &'a GpuContext, src: &'a dyn WeightSource, specs: &[TensorSpec]) -> Self {
        use std::io::IsTerminal;
        let total = src.bytes(specs);
        let progress = (std::io::stderr().is_terminal() && total > 256 << 20).then(|| Progress {
            total,
            done: std::cell::Cell::new(0),
            shown: std::cell::Cell::new(u64::MAX),
        });
        Self { ctx, src, weight_storage: WeightStorage::F32, progress }
    }

    /// Store every Linear weight loaded from now on in `storage`.
    pub fn with_weight_storage(mut self, storage: WeightStorage) -> Self {
        self.weight_storage = storage;
        self
    }

    fn uploaded(&self, spec: &TensorSpec) {
        if let Some(p) = &self.progress {
            p.add(self.src.bytes(std::slice::from_ref(spec)));
        }
        self.src.release(spec);
    }
}

impl Loader<'_> {
    pub fn tensor(&self, spec: &TensorSpec) -> Result<GpuTensor> {
        let v = self.src.load(spec)?;
        let t = self.ctx.upload(&spec.name, &spec.shape, &v)?;
        self.uploaded(spec);
        Ok(t)
    }

    /// An nn.Linear (weight [N, K], or any [N, ...] flattened to K), stored transposed [K, N] in
    /// the loader's [`WeightStorage`] (the bias stays f32).
    pub fn linear(&self, w: &TensorSpec, b: Option<&TensorSpec>) -> Result<Linear> {
        self.linear_scaled(w, b, 1.0)
    }

    /// A linear layer whose weight (not bias) is multiplied by `scale` (folded constant gates;
    /// with f16 storage the scaled weight is what gets rounded).
    pub fn linear_scaled(&self, w: &TensorSpec, b: Option<&TensorSpec>, scale: f32) -> Result<Linear> {
        let n = w.shape[0];
        let k: usize = w.shape[1..].iter().product();
        let mut v = self.src.load(w)?;
        if scale != 1.0 {
            v.iter_mut().for_each(|x| *x *= scale);
        }
        let mut lin = Linear::upload(self.ctx, &w.name, k, n, &transpose(&v, n, k), None, self.weight_storage)?;
        drop(v);
        self.uploaded(w);
        lin.bias = match b {
            Some(b) => Some(self.tensor(b)?),
            None => None,
        };
        Ok(lin)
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
