// The fused activations, included by every kernel that has them (`#include
// "common/activation.wgsl"`). The codes are ops::Activation's, substituted at build time:
// {{ACT_NONE}} none, {{ACT_QUICK_GELU}} QuickGELU x*sigmoid(1.702x), {{ACT_GELU}} exact (erf) GELU, {{ACT_RELU}} ReLU, {{ACT_TANH}} tanh, {{ACT_SIGMOID}} sigmoid.

// erf via erfc's Chebyshev fit (Numerical Recipes erfcc): fractional error < 1.2e-7, far below
// the 1e-4 stage tolerance. WGSL has no erf builtin.
fn erf_approx(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277)))))))));
    return select(r - 1.0, 1.0 - r, x >= 0.0);
}

fn sigmoid_(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// Anything else, ACT_NONE included, is the identity.
fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case {{ACT_QUICK_GELU}}u: { return x * sigmoid_(1.702 * x); }
        case {{ACT_GELU}}u: { return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752)); }
        case {{ACT_RELU}}u: { return max(x, 0.0); }
        case {{ACT_TANH}}u: { return tanh(x); }
        case {{ACT_SIGMOID}}u: { return sigmoid_(x); }
        default: { return x; }
    }
}

fn activate4(v: vec4<f32>, act: u32) -> vec4<f32> {
    return vec4<f32>(activate(v.x, act), activate(v.y, act), activate(v.z, act), activate(v.w, act));
}
