//! Shared test helpers: a seeded generator, plain-Rust reference maths (f64 accumulation, written
//! independently of the kernels) and the comparison used everywhere.
#![allow(dead_code)]

use std::sync::Arc;

use robouniview::internals::gpu::{GpuContext, GpuOptions};

/// Deterministic generator (SplitMix64) so failures reproduce.
pub struct Rng(u64);
impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    pub fn f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    pub fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.f32() * scale).collect()
    }
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }
}

/// The test binary's device for the default options, shared by every test (and every policy
/// loaded with default options): each kernel compiles once per binary. Tests that count the
/// buffers or bytes a context allocates take [`own_context`], which no other test touches.
pub fn context() -> Arc<GpuContext> {
    GpuContext::shared(&GpuOptions::default()).expect("a wgpu adapter (install mesa-vulkan-drivers for the software one)")
}

/// A device of its own (for counts that other tests running alongside would disturb).
pub fn own_context() -> GpuContext {
    GpuContext::new(&GpuOptions::default()).expect("a wgpu adapter (install mesa-vulkan-drivers for the software one)")
}

pub fn context_kind(kind: robouniview::internals::gpu::AdapterKind) -> Arc<GpuContext> {
    GpuContext::shared(&GpuOptions { kernel_kind: Some(kind), ..Default::default() }).expect("a wgpu adapter")
}

pub fn context_tier(tier: robouniview::internals::gpu::KernelTier) -> Arc<GpuContext> {
    GpuContext::shared(&GpuOptions { kernel_tier: Some(tier), ..Default::default() }).expect("a wgpu adapter")
}

/// max |a - b| / max |b|, and max |a - b| (the measure `verify` reports).
pub fn rel_err(got: &[f32], want: &[f32]) -> (f64, f64) {
    assert_eq!(got.len(), want.len(), "length mismatch");
    let mut max_abs = 0f64;
    let mut max_ref = 0f64;
    for (g, w) in got.iter().zip(want) {
        let d = (*g as f64 - *w as f64).abs();
        if !d.is_finite() {
            return (f64::INFINITY, f64::INFINITY);
        }
        max_abs = max_abs.max(d);
        max_ref = max_ref.max((*w as f64).abs());
    }
    (max_abs / max_ref.max(1e-30), max_abs)
}

pub fn act_ref(x: f64, act: u32) -> f64 {
    match act {
        1 => x / (1.0 + (-1.702 * x).exp()),
        2 => 0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2)),
        3 => x.max(0.0),
        4 => x.tanh(),
        5 => 1.0 / (1.0 + (-x).exp()),
        _ => x,
    }
}

/// erf by its Maclaurin series (|x| < 3) or the continued fraction for erfc: f64-accurate,
/// independent of the kernel's approximation.
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    let r = if a < 3.0 {
        let mut term = a;
        let mut sum = a;
        let mut n = 0.0;
        loop {
            n += 1.0;
            term *= -a * a / n;
            let add = term / (2.0 * n + 1.0);
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc(a) = exp(-a^2)/sqrt(pi) * 1/(a + 1/2/(a + 1/(a + 3/2/(a + ...))))
        let mut f = 0.0;
        for k in (1..60).rev() {
            f = (k as f64 / 2.0) / (a + f);
        }
        1.0 - (-a * a).exp() / std::f64::consts::PI.sqrt() / (a + f)
    };
    r.copysign(x)
}

/// y = act(x @ w_t + b) (+ y0). x [m, k], w_t [k, n].
pub fn matmul_ref(x: &[f32], w_t: &[f32], b: Option<&[f32]>, m: usize, k: usize, n: usize, act: u32, y0: Option<&[f32]>) -> Vec<f32> {
    let mut y = vec![0f32; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut s = 0f64;
            for i in 0..k {
                s += x[r * k + i] as f64 * w_t[i * n + c] as f64;
            }
            if let Some(b) = b {
                s += b[c] as f64;
            }
            let mut v = act_ref(s, act);
            if let Some(y0) = y0 {
                v += y0[r * n + c] as f64;
            }
            y[r * n + c] = v as f32;
        }
    }
    y
}

pub fn layernorm_ref(x: &[f32], dim: usize, g: &[f32], b: Option<&[f32]>, eps: f64) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    for (row, o) in x.chunks(dim).zip(out.chunks_mut(dim)) {
        let mean = row.iter().map(|v| *v as f64).sum::<f64>() / dim as f64;
        let var = row.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
        let inv = 1.0 / (var + eps).sqrt();
        for i in 0..dim {
            let mut v = (row[i] as f64 - mean) * inv * g[i] as f64;
            if let Some(b) = b {
                v += b[i] as f64;
            }
            o[i] = v as f32;
        }
    }
    out
}

/// Attention with separate dense q [b, sq, h*d], k, v [b, sk, h*d]; returns [b, sq, h*d].
#[allow(clippy::too_many_arguments)]
pub fn attention_ref(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    batch: usize,
    heads: usize,
    d: usize,
    sq: usize,
    sk: usize,
    scale: f64,
    causal: bool,
    alibi_max: f64,
    mask: Option<&[f32]>,
) -> Vec<f32> {
    let w = heads * d;
    let mut out = vec![0f32; batch * sq * w];
    for b in 0..batch {
        for h in 0..heads {
            let slope = if alibi_max != 0.0 { 2f64.powf(-alibi_max * (h + 1) as f64 / heads as f64) } else { 0.0 };
            for i in 0..sq {
                let mut scores = vec![f64::NEG_INFINITY; sk];
                for j in 0..sk {
                    if causal && j as i64 > i as i64 + sk as i64 - sq as i64 {
                        continue;
                    }
                    if let Some(m) = mask {
                        if m[b * sk + j] == 0.0 {
                            continue;
                        }
                    }
                    let mut s = 0f64;
                    for t in 0..d {
                        s += q[(b * sq + i) * w + h * d + t] as f64 * k[(b * sk + j) * w + h * d + t] as f64;
                    }
                    scores[j] = s * scale + slope * (j as f64 - (sk as f64 - 1.0));
                }
                let mx = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                if mx == f64::NEG_INFINITY {
                    continue;
                }
                let e: Vec<f64> = scores.iter().map(|s| (s - mx).exp()).collect();
                let z: f64 = e.iter().sum();
                for t in 0..d {
                    let mut acc = 0f64;
                    for j in 0..sk {
                        acc += e[j] * v[(b * sk + j) * w + h * d + t] as f64;
                    }
                    out[(b * sq + i) * w + h * d + t] = (acc / z) as f32;
                }
            }
        }
    }
    out
}
