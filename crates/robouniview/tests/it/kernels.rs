//! Every kernel against the plain-Rust references in `common`, on random shapes including
//! ragged ones (not multiples of any tile). Runs on whatever adapter `auto` picks (the software
//! adapter in CI); both matmul families are tested on it.
//!
//! Tolerance: relative error (max |got - want| / max |want|) <= 1e-5. The references accumulate
//! in f64; the kernels in f32, whose rounding over K <= 1100 random terms of unit size stays
//! near 1e-6 of the output's scale, so 1e-5 passes a correct kernel and fails any indexing bug
//! (which gives errors of order 1).
//!
//! f16 weight storage (`Stored::F16`, the `matmul_*_f16` kernels) is held to the same 1e-5:
//! the reference then uses the same f16-rounded weights (`w16` below), so the only difference
//! left is f32 summation order; rounding the weights is tested on its own, exactly. The 16x16x16
//! f16 cooperative-matrix kernel rounds x and every weight to f16 (its reference too) and is
//! held to [`COOP16_TOL`].
use crate::common;

use common::*;
use robouniview::internals::gpu::{AdapterKind, GpuContext, GpuOptions, KernelTier, PlanBuilder};
use robouniview::internals::ops::layernorm::{layernorm_groups_with, layernorm_with, LayerNormVariant, LayerNormW};
use robouniview::internals::ops::{
    self, matmul::matmul_with, matmul::MatView, matmul::WeightLayout, Activation, AttentionShape, Linear, MatmulVariant, Placement,
    WeightStorage,
};

const TOL: f64 = 1e-5;

/// `matmul_gpu_coop16*` (16x16x16 cooperative matrices, f16 operands, f32 sums) against the f64
/// product of the same f16-rounded x and w. The products of halves are exact, so only the sums
/// differ, but tensor cores add a block of products to the f32 accumulator with truncation rather
/// than rounding (measured on NVIDIA's, Fasi et al. 2021): one error of up to 2^-23 of the partial
/// sum per block, a few blocks per 16-deep step, same-signed, about 2e-5 of the output's scale at
/// K = 1100 at worst. 1e-4 passes that and still fails an indexing bug (errors of order 1), or a
/// wrong operand rounding beyond a few values. Against the unrounded f32 operands the kernel is
/// f16-accurate (about 2^-11 relative per operand), which `verify` judges with the f16 tolerance.
const COOP16_TOL: f64 = 1e-4;

/// Every matmul kernel that can be forced (`GpuTilesF16` and `GpuCoop` need a context of their
/// tier with the adapter's feature: see `matmul_gpu_tier_kernels_match_reference`).
const ALL_VARIANTS: [MatmulVariant; 8] = [
    MatmulVariant::Naive,
    MatmulVariant::Cpu,
    MatmulVariant::CpuTiles,
    MatmulVariant::CpuGemv,
    MatmulVariant::Gpu,
    MatmulVariant::GpuTiles64,
    MatmulVariant::GpuTiles,
    MatmulVariant::GpuGemv,
];

fn acts() -> [(Activation, u32); 6] {
    [
        (Activation::None, 0),
        (Activation::QuickGelu, 1),
        (Activation::Gelu, 2),
        (Activation::Relu, 3),
        (Activation::Tanh, 4),
        (Activation::Sigmoid, 5),
    ]
}

/// The weights an f16-stored Linear holds: `w` rounded to f16 (nearest even) and widened. Plain
/// `half` here; `f16_storage_rounds_to_nearest_even` checks the uploaded bits by hand.
fn w16(w: &[f32]) -> Vec<f32> {
    w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
}

/// The weights the reference multiplies by for a Linear in `storage`.
fn stored(w: &[f32], storage: Stored) -> Vec<f32> {
    if storage.is_f16() {
        w16(w)
    } else {
        w.to_vec()
    }
}

/// The weight forms the tests cover: f32 `[K, N]` rows (weights other kernels write), and uploads
/// (64-column panels) in each precision and placement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stored {
    F32,
    F32Panels,
    F16,
    F32Texture,
    F32TextureOnly,
    F16Texture,
    F16TextureOnly,
}

impl Stored {
    /// The upload's precision and placement; `None` for rows.
    fn upload(self) -> Option<(WeightStorage, Placement)> {
        Some(match self {
            Self::F32 => return None,
            Self::F32Panels => (WeightStorage::F32, Placement::Buffer),
            Self::F16 => (WeightStorage::F16, Placement::Buffer),
            Self::F32Texture => (WeightStorage::F32, Placement::BufferAndTexture),
            Self::F32TextureOnly => (WeightStorage::F32, Placement::TextureOnly),
            Self::F16Texture => (WeightStorage::F16, Placement::BufferAndTexture),
            Self::F16TextureOnly => (WeightStorage::F16, Placement::TextureOnly),
        })
    }

    fn is_f16(self) -> bool {
        self.upload().is_some_and(|(s, _)| s == WeightStorage::F16)
    }
}

/// Every weight layout: `[K, N]` f32 rows (weights other kernels write), f32 panels and f16
/// panels (uploaded weights).
fn storages() -> [Stored; 3] {
    [Stored::F32, Stored::F32Panels, Stored::F16]
}

/// A Linear in `storage`: uploaded (panels), or for `F32` the `[K, N]` rows as they are.
fn linear(ctx: &GpuContext, k: usize, n: usize, w: &[f32], bias: Option<&[f32]>, storage: Stored) -> Linear {
    let b = bias.map(|b| ctx.upload("b", &[n], b).unwrap());
    let Some((precision, placement)) = storage.upload() else {
        return Linear::rows(ctx.upload("w", &[k, n], w).unwrap(), b).unwrap();
    };
    let lin = Linear::upload(ctx, "w", k, n, w, b, precision, placement).unwrap();
    assert_eq!((lin.storage(), lin.placement()), (precision, placement));
    lin
}

#[allow(clippy::too_many_arguments)]
fn check_matmul(
    ctx: &GpuContext,
    variant: MatmulVariant,
    storage: Stored,
    m: usize,
    k: usize,
    n: usize,
    act: (Activation, u32),
    bias: bool,
    acc: bool,
    rng: &mut Rng,
) {
    let x = rng.vec(m * k, 1.0);
    let coop16 = runs_coop16(ctx, variant, storage, m);
    let x_ref = if coop16 || rounds_x_to_f16(ctx, variant, storage, m) { w16(&x) } else { x.clone() };
    let w = rng.vec(k * n, 1.0 / (k as f32).sqrt());
    let b = rng.vec(n, 0.5);
    let y0 = rng.vec(m * n, 1.0);
    let xt = ctx.upload("x", &[m, k], &x).unwrap();
    let lin = linear(ctx, k, n, &w, bias.then_some(&b[..]), storage);
    let yt = ctx.upload("y", &[m, n], &y0).unwrap();
    let mut plan = PlanBuilder::new(ctx);
    matmul_with(&mut plan, variant, xt.mat(), m, &lin, yt.mat(), act.0, acc).unwrap();
    plan.finish().unwrap().run(ctx).unwrap();
    let got = ctx.read(&yt).unwrap();
    let w_ref = if coop16 { w16(&w) } else { stored(&w, storage) };
    let want = matmul_ref(&x_ref, &w_ref, bias.then_some(&b[..]), m, k, n, act.1, acc.then_some(&y0[..]));
    let (rel, abs) = rel_err(&got, &want);
    let tol = if coop16 { COOP16_TOL } else { TOL };
    assert!(rel <= tol, "{variant:?} {storage:?} {m}x{k}x{n} act {:?} bias {bias} acc {acc}: rel {rel:e} abs {abs:e}", act.0);
}

/// Whether this product runs `matmul_gpu_coop16*` (as `ops::matmul` resolves it): forced
/// `GpuCoop16` or `GpuCoop`, or the `gpu-coop` tier's choice for more than 32 rows, for panel
/// weights on an adapter listing 16x16x16 f16 cooperative matrices (only a `gpu-coop` context
/// asks for them).
fn runs_coop16(ctx: &GpuContext, variant: MatmulVariant, storage: Stored, m: usize) -> bool {
    let picked = match variant {
        MatmulVariant::GpuCoop16 | MatmulVariant::GpuCoop => true,
        MatmulVariant::Gpu => {
            ctx.tier == KernelTier::GpuCoop && (m > ops::matmul::GEMV_MAX_ROWS || !ctx.features.contains(wgpu::Features::SUBGROUP))
        }
        _ => false,
    };
    picked && storage != Stored::F32 && ctx.has_cooperative_f16_16x16()
}

/// Whether this product runs `matmul_gpu_tiles_shader_f16`, which rounds x to f16 as well (f16
/// weights with f16 operands, on an adapter with SHADER_F16, when forced, as the cooperative
/// kernels' fallback, or as the `gpu-f16` tier's choice for more than 32 rows): the reference
/// then uses the same rounded x, and the products are exact in f32, so the tolerance stays 1e-5.
fn rounds_x_to_f16(ctx: &GpuContext, variant: MatmulVariant, storage: Stored, m: usize) -> bool {
    let tier_f16 = matches!(ctx.tier, KernelTier::GpuF16 | KernelTier::GpuCoop);
    // Where the context has either shape, panel weights run a cooperative kernel instead.
    let coop = ctx.has_cooperative_f16_16x16() || ctx.has_cooperative_f32_8x8();
    let tiles = match variant {
        MatmulVariant::GpuTilesF16 => true,
        MatmulVariant::GpuCoop | MatmulVariant::GpuCoop16 => !coop,
        MatmulVariant::Gpu => tier_f16 && !coop && (m > ops::matmul::GEMV_MAX_ROWS || !ctx.features.contains(wgpu::Features::SUBGROUP)),
        _ => false,
    };
    tiles && storage.is_f16() && ctx.features.contains(wgpu::Features::SHADER_F16)
}

fn matmul_family(variant: MatmulVariant) {
    matmul_family_in(variant, Stored::F32);
    matmul_family_in(variant, Stored::F32Panels);
}

fn matmul_family_in(variant: MatmulVariant, storage: Stored) {
    let ctx = context();
    let mut rng = Rng::new(1);
    // Ragged and tile-multiple shapes, tiny to moderately large.
    let shapes = [(1, 1, 1), (3, 5, 7), (17, 33, 65), (64, 64, 64), (257, 64, 96), (31, 100, 129), (130, 1024, 20), (5, 1100, 3)];
    for (i, &(m, k, n)) in shapes.iter().enumerate() {
        let act = acts()[i % 6];
        check_matmul(&ctx, variant, storage, m, k, n, act, i % 2 == 0, i % 3 == 0, &mut rng);
    }
    // Two random shapes on top (each new row count is a pipeline of its own, compiled for about a
    // second on lavapipe: the fixed shapes above already reach every row-block path).
    for _ in 0..2 {
        let (m, k, n) = (rng.range(1, 140), rng.range(1, 300), rng.range(1, 140));
        let act = acts()[rng.range(0, 5)];
        check_matmul(&ctx, variant, storage, m, k, n, act, rng.range(0, 1) == 1, rng.range(0, 1) == 1, &mut rng);
    }
}

#[test]
fn matmul_naive_matches_reference() {
    matmul_family(MatmulVariant::Naive);
}

#[test]
fn matmul_cpu_family_matches_reference() {
    matmul_family(MatmulVariant::Cpu);
}

#[test]
fn matmul_cpu_tiles_match_reference() {
    matmul_family(MatmulVariant::CpuTiles);
}

/// Weights in a texture beside their buffer: the CPU tile and row-vector kernels read the texture
/// (`matmul_cpu_texture`, `matmul_cpu_gemv_texture`; f16 as rgba32uint texels,
/// `matmul_cpu_f16_texture`, `matmul_cpu_gemv_f16_texture`); the other kernels read the buffer,
/// as for every other storage.
#[test]
fn matmul_cpu_texture_weights_match_reference() {
    for storage in [Stored::F32Texture, Stored::F16Texture] {
        for variant in [MatmulVariant::CpuTiles, MatmulVariant::CpuGemv] {
            matmul_family_in(variant, storage);
        }
    }
}

/// Weights in a texture alone (every f32 weight on the `cpu` tier): the CPU kernels run every
/// height, the remainder blocks included (514 = 16 x 32 + 2 rows: ROWS 2), against the f64
/// reference, with x of any length (storage buffers end on 32-byte boundaries, so no x view
/// overruns the kernels' 32-byte loads). A kernel that reads a buffer is an error naming the
/// weight's shape.
#[test]
fn matmul_texture_only_weights_run_the_cpu_kernels() {
    let ctx = context();
    if !ops::texture_only_supported(&ctx) {
        eprintln!("skipped: {} cannot hold texture-only weights", ctx.describe_kernels());
        return;
    }
    let mut rng = Rng::new(7);
    let shapes =
        [(514, 64, 96), (257, 1024, 100), (17, 64, 65), (2, 8, 7), (40, 24, 200), (33, 16, 64), (3, 5, 7), (31, 100, 129), (1, 1, 1)];
    for storage in [Stored::F32TextureOnly, Stored::F16TextureOnly] {
        for (i, &(m, k, n)) in shapes.iter().enumerate() {
            for variant in [MatmulVariant::Cpu, MatmulVariant::CpuTiles, MatmulVariant::CpuTilesXTexture, MatmulVariant::CpuGemv] {
                check_matmul(&ctx, variant, storage, m, k, n, acts()[i % 6], i % 2 == 0, i % 3 == 0, &mut rng);
            }
        }
        let lin = linear(&ctx, 64, 96, &rng.vec(64 * 96, 0.1), None, storage);
        assert!(lin.buffer.is_none() && lin.texture.is_some(), "a texture alone, no weight buffer");
        let (x, y) = (ctx.tensor("x", &[40, 64]).unwrap(), ctx.tensor("y", &[40, 96]).unwrap());
        for variant in [MatmulVariant::Naive, MatmulVariant::Gpu, MatmulVariant::GpuTiles64] {
            let mut plan = PlanBuilder::new(&ctx);
            let err = matmul_with(&mut plan, variant, x.mat(), 40, &lin, y.mat(), Activation::None, false).unwrap_err().to_string();
            assert!(err.contains("[64, 96]") && err.contains("texture"), "{storage:?} {variant:?}: {err}");
        }
    }
}

/// x read from the context's x texture (`matmul_cpu*_xtex`, a copy recorded before each
/// product) with f16 weights in buffers and f32 and f16 weights in textures, on the family's
/// shapes (x over many texture rows with a partial last one: 130 x 1024; unaligned x runs the
/// buffer kernel); then one plan of products that share the texture: each copies its own x,
/// the second reads what the first wrote, the third needs a taller texture than the first two,
/// and x views start at row offsets of a wider buffer.
#[test]
fn matmul_cpu_tiles_x_texture_match_reference() {
    for storage in [Stored::F16, Stored::F32Texture, Stored::F16Texture] {
        matmul_family_in(MatmulVariant::CpuTilesXTexture, storage);
    }
    let ctx = context();
    let mut rng = Rng::new(21);
    let storage = if ops::texture_only_supported(&ctx) { Stored::F32TextureOnly } else { Stored::F16 };
    // y1 = x1 w1 (40 x 64 -> 40 x 72); y2 = y1 w2 (72 -> 48); y3 = x3[rows 3..] w3, x3 rows of
    // 4096 floats of which the first 2056 are used (K = 2056, a K tail of 0, 4 x 1024 texels).
    let (w1, w2, w3) = (rng.vec(64 * 72, 0.2), rng.vec(72 * 48, 0.2), rng.vec(2056 * 40, 0.03));
    let (l1, l2, l3) =
        (linear(&ctx, 64, 72, &w1, None, storage), linear(&ctx, 72, 48, &w2, None, storage), linear(&ctx, 2056, 40, &w3, None, storage));
    let x1 = rng.vec(40 * 64, 1.0);
    let x3 = rng.vec(70 * 4096, 1.0);
    let (x1t, x3t) = (ctx.upload("x1", &[40, 64], &x1).unwrap(), ctx.upload("x3", &[70, 4096], &x3).unwrap());
    let (y1, y2, y3) = (ctx.tensor("y1", &[40, 72]).unwrap(), ctx.tensor("y2", &[40, 48]).unwrap(), ctx.tensor("y3", &[67, 40]).unwrap());
    let mut plan = PlanBuilder::new(&ctx);
    let v = MatmulVariant::CpuTilesXTexture;
    matmul_with(&mut plan, v, x1t.mat(), 40, &l1, y1.mat(), Activation::None, false).unwrap();
    matmul_with(&mut plan, v, y1.mat(), 40, &l2, y2.mat(), Activation::Relu, false).unwrap();
    matmul_with(&mut plan, v, MatView { t: &x3t, offset: 3 * 4096, ld: 4096 }, 67, &l3, y3.mat(), Activation::None, false).unwrap();
    plan.finish().unwrap().run(&ctx).unwrap();
    let (w1r, w2r, w3r) = (stored(&w1, storage), stored(&w2, storage), stored(&w3, storage));
    let want1 = matmul_ref(&x1, &w1r, None, 40, 64, 72, 0, None);
    let want2 = matmul_ref(&want1, &w2r, None, 40, 72, 48, 3, None);
    let x3v: Vec<f32> = (3..70).flat_map(|r| x3[r * 4096..r * 4096 + 2056].to_vec()).collect();
    let want3 = matmul_ref(&x3v, &w3r, None, 67, 2056, 40, 0, None);
    for (name, t, want) in [("y1", &y1, want1), ("y2", &y2, want2), ("y3", &y3, want3)] {
        let (rel, abs) = rel_err(&ctx.read(t).unwrap(), &want);
        assert!(rel <= TOL, "{storage:?} {name}: rel {rel:e} abs {abs:e}");
    }
}

#[test]
fn matmul_cpu_gemv_matches_reference() {
    matmul_family(MatmulVariant::CpuGemv);
}

#[test]
fn matmul_gpu_tiles_match_reference() {
    matmul_family(MatmulVariant::Gpu);
}

/// The GPU family's kernels forced one by one, on a `gpu-f16` context (lavapipe offers
/// SHADER_F16 and subgroups), in every weight layout: the shapes of `matmul_family_in` plus
/// products across the row-vector kernel's 32-row blocks and the 128x128 tiles. `GpuCoop` needs
/// cooperative matrices; without them it runs its fallback, `GpuTilesF16`.
#[test]
fn matmul_gpu_tier_kernels_match_reference() {
    let ctx = context_tier(KernelTier::GpuF16);
    let mut rng = Rng::new(12);
    let shapes =
        [(1, 1, 1), (3, 5, 7), (17, 33, 65), (32, 64, 128), (33, 100, 200), (31, 100, 129), (130, 300, 20), (257, 64, 136), (5, 1100, 3)];
    let variants = [
        MatmulVariant::Gpu,
        MatmulVariant::GpuTiles64,
        MatmulVariant::GpuTiles,
        MatmulVariant::GpuTilesF16,
        MatmulVariant::GpuGemv,
        MatmulVariant::GpuCoop,
    ];
    for (storage, variant) in storages().into_iter().flat_map(|s| variants.map(|v| (s, v))) {
        for (i, &(m, k, n)) in shapes.iter().enumerate() {
            check_matmul(&ctx, variant, storage, m, k, n, acts()[i % 6], i % 2 == 0, i % 3 == 0, &mut rng);
        }
    }
}

/// The cooperative-matrix kernels on a `gpu-coop` context (the only one that asks for the
/// feature) against the f64 reference, in every weight layout: `GpuCoop16` (16x16x16 f16
/// operands, [`COOP16_TOL`]) and `GpuCoop` (the adapter's shape) forced, and the tier's own
/// choice (`Gpu`). Skipped, saying so, on an adapter that lists neither shape (lavapipe: the
/// fallbacks are tested above); on a GPU that lists one, the first run of that kernel.
#[test]
fn matmul_gpu_coop_kernels_match_reference() {
    let ctx = context_tier(KernelTier::GpuCoop);
    if !ctx.has_cooperative_f16_16x16() && !ctx.has_cooperative_f32_8x8() {
        eprintln!(
            "skipped: {} lists no 16x16x16 f16 or 8x8x8 f32 cooperative matrices ({}; listed: {:?})",
            ctx.describe(),
            ctx.describe_kernels(),
            ctx.cooperative_matrices
        );
        return;
    }
    eprintln!("{}: {}", ctx.describe(), ctx.describe_kernels());
    let mut rng = Rng::new(16);
    let shapes = [
        (1, 1, 1),
        (3, 5, 7),
        (17, 33, 65),
        (64, 64, 64),
        (33, 100, 200),
        (31, 100, 129),
        (130, 300, 20),
        (257, 64, 136),
        (5, 1100, 3),
        (70, 1100, 130),
    ];
    let variants = [MatmulVariant::GpuCoop16, MatmulVariant::GpuCoop, MatmulVariant::Gpu];
    for (storage, variant) in storages().into_iter().flat_map(|s| variants.map(|v| (s, v))) {
        for (i, &(m, k, n)) in shapes.iter().enumerate() {
            check_matmul(&ctx, variant, storage, m, k, n, acts()[i % 6], i % 2 == 0, i % 3 == 0, &mut rng);
        }
    }
}

/// Which kernel each GPU tier runs: the row-vector kernel for at most 32 rows, then 128x128 tiles
/// (f16 operands for f16 weights on `gpu-f16` where SHADER_F16 is offered), `[K, N]` rows on the
/// 64x64 tiles; `gpu-coop` runs its cooperative-matrix kernel for panel weights, 16x16x16 f16
/// where the adapter lists it, else 8x8 f32, and without either what `gpu-f16` runs. Forcing
/// `GpuCoop16` or `GpuCoop` on an adapter without the shape falls back the same way.
#[test]
fn matmul_gpu_tiers_pick_their_kernels() {
    for tier in [KernelTier::Gpu, KernelTier::GpuF16, KernelTier::GpuCoop] {
        let ctx = context_tier(tier);
        assert_eq!(ctx.tier, tier);
        assert_eq!(ctx.kind, AdapterKind::Gpu);
        // Only the gpu-coop tier asks for the cooperative-matrix feature.
        if tier != KernelTier::GpuCoop {
            assert!(!ctx.has_cooperative_f16_16x16() && !ctx.has_cooperative_f32_8x8(), "{tier:?}");
        }
        if !ctx.features.contains(wgpu::Features::SUBGROUP) {
            continue;
        }
        let shader_f16 = ctx.features.contains(wgpu::Features::SHADER_F16);
        let f16_ops = tier != KernelTier::Gpu && shader_f16;
        let tiles_f16 = if f16_ops { "matmul_gpu_tiles_shader_f16" } else { "matmul_gpu_tiles_f16" };
        // A forced f16 fallback takes the f16 operands wherever the device has SHADER_F16.
        let forced_tiles_f16 = if shader_f16 { "matmul_gpu_tiles_shader_f16" } else { "matmul_gpu_tiles_f16" };
        let coop = match (ctx.has_cooperative_f16_16x16(), ctx.has_cooperative_f32_8x8()) {
            (true, _) => Some(("matmul_gpu_coop16", "matmul_gpu_coop16_f16")),
            (false, true) => Some(("matmul_gpu_coop", "matmul_gpu_coop_f16")),
            (false, false) => None,
        };
        let (panels_tall, f16_tall) = coop.unwrap_or(("matmul_gpu_tiles", tiles_f16));
        assert_eq!(ctx.rounds_f32_weights_to_f16(), panels_tall == "matmul_gpu_coop16", "{tier:?}");
        let (forced_panels, forced_f16) = coop.unwrap_or(("matmul_gpu_tiles", forced_tiles_f16));
        let tiers_choice = MatmulVariant::Gpu;
        let cases = [
            (tiers_choice, Stored::F32Panels, 1, "matmul_gpu_gemv_panels"),
            (tiers_choice, Stored::F32Panels, 32, "matmul_gpu_gemv_panels"),
            (tiers_choice, Stored::F32Panels, 33, panels_tall),
            (tiers_choice, Stored::F16, 12, "matmul_gpu_gemv_f16"),
            (tiers_choice, Stored::F16, 33, f16_tall),
            (tiers_choice, Stored::F32, 12, "matmul_gpu_gemv"),
            (tiers_choice, Stored::F32, 33, "matmul_gpu"),
            // Forced: any row count; `[K, N]` rows never run a cooperative kernel.
            (MatmulVariant::GpuCoop16, Stored::F32Panels, 12, forced_panels),
            (MatmulVariant::GpuCoop16, Stored::F16, 12, forced_f16),
            (MatmulVariant::GpuCoop, Stored::F16, 40, forced_f16),
            (MatmulVariant::GpuCoop16, Stored::F32, 40, "matmul_gpu"),
        ];
        for (variant, storage, m, want) in cases {
            let lin = linear(&ctx, 64, 64, &vec![0.1; 64 * 64], None, storage);
            let (x, y) = (ctx.tensor("x", &[m, 64]).unwrap(), ctx.tensor("y", &[m, 64]).unwrap());
            let mut plan = PlanBuilder::profiling(&ctx);
            matmul_with(&mut plan, variant, x.mat(), m, &lin, y.mat(), Activation::None, false).unwrap();
            let names = plan.finish().unwrap().stage_names().iter().map(|s| s.to_string()).collect::<Vec<_>>();
            assert!(
                names.iter().all(|s| s.ends_with(&format!("/{want}"))),
                "{tier:?} {variant:?} {storage:?} M = {m}: {names:?}, want {want}"
            );
        }
    }
}

// f16 weights: the same shapes (odd and even N, the CPU variant's N % 8 != 0 fallback included).
#[test]
fn matmul_naive_f16_matches_reference() {
    matmul_family_in(MatmulVariant::Naive, Stored::F16);
}

#[test]
fn matmul_cpu_tiles_f16_match_reference() {
    matmul_family_in(MatmulVariant::CpuTiles, Stored::F16);
}

#[test]
fn matmul_cpu_gemv_f16_matches_reference() {
    matmul_family_in(MatmulVariant::CpuGemv, Stored::F16);
}

#[test]
fn matmul_gpu_tiles_f16_match_reference() {
    matmul_family_in(MatmulVariant::Gpu, Stored::F16);
}

/// The uploaded halves are f16 round-to-nearest-even of the weights, checked on values whose
/// rounding is known by hand (ties to even, subnormals, underflow, the largest half, overflow
/// to infinity), through every kernel: with x = 1 and K = 1, y is the stored weight exactly.
#[test]
fn f16_storage_rounds_to_nearest_even() {
    let ctx = context();
    let p = |e: i32| 2f32.powi(e);
    // (weight, its f16 value)
    let cases = [
        (1.0 + p(-11), 1.0),                   // tie between 1 and 1 + 2^-10: to the even 1
        (1.0 + 3.0 * p(-11), 1.0 + p(-9)),     // tie between 1 + 2^-10 and 1 + 2^-9: to the even one
        (1.0 + p(-11) + p(-20), 1.0 + p(-10)), // just above the tie: up
        (-2.5, -2.5),
        (3.0 * p(-25), p(-23)),   // tie between subnormals 2^-24 and 2^-23: to the even 2^-23
        (p(-26), 0.0),            // below half the smallest subnormal: 0
        (65504.0, 65504.0),       // the largest half
        (65520.0, f32::INFINITY), // the tie above it rounds to infinity
    ];
    let w: Vec<f32> = cases.iter().map(|c| c.0).collect();
    let want: Vec<f32> = cases.iter().map(|c| c.1).collect();
    let n = w.len();
    let lin = linear(&ctx, 1, n, &w, None, Stored::F16);
    assert_eq!(lin.buffer.as_ref().unwrap().0.size(), 128, "8 halves padded to one 64-column panel: 128 bytes");
    let x = ctx.upload("x", &[1, 1], &[1.0]).unwrap();
    for variant in ALL_VARIANTS {
        let y = ctx.tensor("y", &[1, n]).unwrap();
        let mut plan = PlanBuilder::new(&ctx);
        matmul_with(&mut plan, variant, x.mat(), 1, &lin, y.mat(), Activation::None, false).unwrap();
        plan.finish().unwrap().run(&ctx).unwrap();
        let got = ctx.read(&y).unwrap();
        for i in 0..n {
            assert_eq!(got[i].to_bits(), want[i].to_bits(), "{variant:?}: weight {:e} stored as {:e}, want {:e}", w[i], got[i], want[i]);
        }
    }
}

/// The panel layouts as documented: element (k, n) at value ((n / 64) * K + k) * 64 + n % 64, the
/// padding columns zero (f16 and f32).
#[test]
fn f16_panel_layout() {
    let (k, n) = (3, 70);
    let w: Vec<f32> = (0..k * n).map(|i| i as f32 + 0.25).collect();
    let p = robouniview::internals::ops::matmul::f16_panels(&w, k, n);
    let p32 = robouniview::internals::ops::matmul::f32_panels(&w, k, n);
    assert_eq!((p.len(), p32.len()), (k * 128, k * 128));
    for r in 0..k {
        for c in 0..128 {
            let want = if c < n { half::f16::from_f32(w[r * n + c]).to_bits() } else { 0 };
            assert_eq!(p[((c / 64) * k + r) * 64 + c % 64], want, "({r}, {c})");
            let want32 = if c < n { w[r * n + c] } else { 0.0 };
            assert_eq!(p32[((c / 64) * k + r) * 64 + c % 64], want32, "f32 ({r}, {c})");
        }
    }
}

/// f16 storage is half the bytes (N padded to 64-column panels), f32 uploads are f32 panels, and
/// the matmul refuses a weight buffer that is too small for its storage.
#[test]
fn f16_storage_halves_weight_memory() {
    let ctx = context();
    for (k, n) in [(1024, 4096), (3, 5), (7, 1)] {
        let w = vec![0.5f32; k * n];
        let l32 = Linear::upload(&ctx, "w", k, n, &w, None, WeightStorage::F32, Placement::Buffer).unwrap();
        let l16 = linear(&ctx, k, n, &w, None, Stored::F16);
        assert_eq!(l32.buffer_layout(), Some(WeightLayout::F32Panels));
        assert_eq!(l32.buffer.unwrap().0.size(), (k * n.next_multiple_of(64) * 4) as u64);
        assert_eq!(l16.buffer.unwrap().0.size(), (k * n.next_multiple_of(64) * 2) as u64);
    }
    // A 64 x 64 f16 weight (8192 bytes) passed off as 64 x 128 in f16 (needs 16384) and as 64 x 64
    // in f32 (needs 16384).
    let buffer = linear(&ctx, 64, 64, &vec![0.0; 64 * 64], None, Stored::F16).buffer.unwrap().0;
    let (x, y) = (ctx.tensor("x", &[1, 64]).unwrap(), ctx.tensor("y", &[1, 128]).unwrap());
    let mut plan = PlanBuilder::new(&ctx);
    for (shape, storage, ok) in
        [([64, 64], WeightLayout::F16Panels, true), ([64, 128], WeightLayout::F16Panels, false), ([64, 64], WeightLayout::F32Rows, false)]
    {
        let lin = Linear { k: shape[0], n: shape[1], buffer: Some((buffer.clone(), storage)), texture: None, bias: None };
        let y = MatView { t: &y, offset: 0, ld: shape[1] };
        let r = matmul_with(&mut plan, MatmulVariant::Naive, x.mat(), 1, &lin, y, Activation::None, false);
        assert_eq!(r.is_ok(), ok, "{shape:?} {storage:?}: {r:?}");
    }
}

#[test]
fn matmul_strided_views() {
    // Input and output as column slices of wider buffers (the fused-QKV layout).
    let ctx = context();
    let mut rng = Rng::new(2);
    for (storage, variant) in storages().into_iter().flat_map(|s| ALL_VARIANTS.map(|v| (s, v))) {
        let (m, k, n, ldx, ldy, xo, yo) = (19, 24, 12, 40, 36, 8, 4);
        let xbuf = rng.vec(xo + m * ldx, 1.0);
        let w = rng.vec(k * n, 0.3);
        let ybuf0 = rng.vec(yo + m * ldy, 1.0);
        let xt = ctx.upload("x", &[xbuf.len()], &xbuf).unwrap();
        let yt = ctx.upload("y", &[ybuf0.len()], &ybuf0).unwrap();
        let lin = linear(&ctx, k, n, &w, None, storage);
        let mut plan = PlanBuilder::new(&ctx);
        matmul_with(
            &mut plan,
            variant,
            MatView { t: &xt, offset: xo, ld: ldx },
            m,
            &lin,
            MatView { t: &yt, offset: yo, ld: ldy },
            Activation::None,
            false,
        )
        .unwrap();
        plan.finish().unwrap().run(&ctx).unwrap();
        let got = ctx.read(&yt).unwrap();
        let xd: Vec<f32> = (0..m).flat_map(|r| xbuf[xo + r * ldx..xo + r * ldx + k].to_vec()).collect();
        let want = matmul_ref(&xd, &stored(&w, storage), None, m, k, n, 0, None);
        let mut expect = ybuf0.clone();
        for r in 0..m {
            expect[yo + r * ldy..yo + r * ldy + n].copy_from_slice(&want[r * n..(r + 1) * n]);
        }
        let (rel, _) = rel_err(&got, &expect);
        assert!(rel <= TOL, "{variant:?} {storage:?} strided: rel {rel:e} (outside the view must be untouched)");
    }
}

/// The tiled kernels (everything but the naive reference).
const TILED: [MatmulVariant; 4] = [MatmulVariant::CpuTiles, MatmulVariant::CpuTilesXTexture, MatmulVariant::CpuGemv, MatmulVariant::Gpu];

/// Shapes the CPU register-tile kernel takes (N % 8 == 0): ragged M across its 32-row blocks and
/// remainders of 1 to 31 rows, ragged K (tails of 1..7), M = 1, every activation, bias, accumulate.
/// The GPU kernel gets the same shapes (ragged against its 64x64 tiles).
#[test]
fn matmul_tiled_ragged_shapes() {
    let ctx = context();
    let mut rng = Rng::new(7);
    let shapes = [
        (1, 1, 8),
        (1, 9, 64),
        (7, 8, 8),
        (8, 17, 16),
        (9, 3, 72),
        (31, 64, 128),
        (32, 65, 64),
        (33, 100, 200),
        (47, 7, 8),
        (57, 33, 136),
        (64, 588, 64),
        (96, 31, 32),
        (257, 40, 64),
        (130, 1024, 24),
    ];
    for (storage, variant) in storages().into_iter().flat_map(|s| TILED.map(|v| (s, v))) {
        for (i, &(m, k, n)) in shapes.iter().enumerate() {
            let act = acts()[i % 6];
            check_matmul(&ctx, variant, storage, m, k, n, act, i % 2 == 1, i % 3 == 1, &mut rng);
        }
    }
}

/// The row-vector kernel on every ROWS it compiles (M = 1..=16 exact, 17..=32 rounded up to 4s)
/// with f16 weights (the decoder's), a subset with f32 panels and rows (every pipeline compiles
/// for seconds on lavapipe); blocks of 32 rows plus a rest (M = 33, 45, 70), K tails of 1..7, N
/// not a multiple of its 16 columns per lane, with an odd number of 64-column panels (the second
/// half of the last workgroup reads no panel of its own) and rows layouts with N % 8 == 0; every
/// activation, bias and accumulate.
#[test]
fn matmul_gemv_ragged_shapes() {
    let ctx = context();
    let mut rng = Rng::new(11);
    let all = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 21, 24, 27, 29, 31, 32, 33, 45, 70];
    for (storage, ms) in [(Stored::F16, &all[..]), (Stored::F32Panels, &[1, 3, 10, 13, 32, 45]), (Stored::F32, &[2, 9, 27, 70])] {
        for (i, &m) in ms.iter().enumerate() {
            let k = [8, 17, 64, 100, 3, 128, 40][i % 7];
            let n = if storage == Stored::F32 { [8, 136, 72, 200, 64][i % 5] } else { [5, 136, 72, 200, 70, 1, 129][i % 7] };
            check_matmul(&ctx, MatmulVariant::CpuGemv, storage, m, k, n, acts()[i % 6], i % 2 == 0, i % 3 == 0, &mut rng);
        }
    }
}

/// The CPU family picks the row-vector kernel for at most 32 rows and the register tiles above;
/// products of more than 2^16 weights in blocks of 32 rows and then the rest, each with the text
/// of its row class (`_r8`, `_r16`, `_r32`), smaller ones on the tiles (x from its buffer) in
/// 8-row blocks with the 8-row text whatever their rows (one pipeline for every row count:
/// `cpu_tiles::SMALL_WEIGHTS`).
#[test]
fn matmul_cpu_family_picks_gemv_for_few_rows() {
    let ctx = context_kind(AdapterKind::Cpu);
    if !ctx.features.contains(wgpu::Features::SUBGROUP | wgpu::Features::SHADER_INT64) || ctx.info.subgroup_min_size < 8 {
        return;
    }
    // Above 32 rows, f16 weights and weights in textures read x from a texture too, copied in
    // first (a stage of its own when profiling).
    let large = (256, 320);
    let small = (64, 64);
    // (K x N, storage, M, the kernels recorded)
    type Case = ((usize, usize), Stored, usize, &'static [&'static str]);
    let cases: [Case; 12] = [
        (large, Stored::F32Panels, 1, &["matmul_cpu_gemv_panels_r8"]),
        (large, Stored::F32Panels, 32, &["matmul_cpu_gemv_panels_r32"]),
        (large, Stored::F32Panels, 33, &["matmul_cpu_panels_r32", "matmul_cpu_panels_r8"]),
        (large, Stored::F16, 12, &["matmul_cpu_gemv_f16_r16"]),
        (large, Stored::F16, 9, &["matmul_cpu_gemv_f16_r16"]),
        (large, Stored::F16, 33, &["matmul_cpu_f16_xtex_r32", "matmul_cpu_f16_xtex_r8"]),
        (large, Stored::F32Texture, 50, &["matmul_cpu_texture_xtex_r32", "matmul_cpu_texture_xtex_r32"]),
        (large, Stored::F16Texture, 40, &["matmul_cpu_f16_texture_xtex_r32", "matmul_cpu_f16_texture_xtex_r8"]),
        (small, Stored::F32Panels, 1, &["matmul_cpu_panels_r8"]),
        (small, Stored::F32Panels, 32, &["matmul_cpu_panels_r8"]),
        (small, Stored::F16, 33, &["matmul_cpu_f16_r8"]),
        (small, Stored::F32Texture, 50, &["matmul_cpu_texture_r8"]),
    ];
    for ((k, n), storage, m, want) in cases {
        let xtex = want[0].contains("_xtex");
        if xtex && !ops::texture_only_supported(&ctx) {
            continue;
        }
        let lin = linear(&ctx, k, n, &vec![0.1; k * n], None, storage);
        let (x, y) = (ctx.tensor("x", &[m, k]).unwrap(), ctx.tensor("y", &[m, n]).unwrap());
        let mut plan = PlanBuilder::profiling(&ctx);
        ops::matmul(&mut plan, x.mat(), m, &lin, y.mat(), Activation::None, false).unwrap();
        let names = plan.finish().unwrap().stage_names().iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let copies = if xtex { 1 } else { 0 };
        let what = format!("{k}x{n} {storage:?} M = {m}: {names:?}");
        assert_eq!(names.iter().filter(|s| s.ends_with("/copy_to_texture")).count(), copies, "{what}");
        let kernels: Vec<&str> = names.iter().filter(|s| !s.ends_with("/copy_to_texture")).map(|s| s.rsplit('/').next().unwrap()).collect();
        assert_eq!(kernels, want, "{what}");
    }
}

/// Small products recorded for every row count 1..=40 (the decoder's prompt lengths and more) by
/// the CPU family, with K a multiple of 8 or not and x rows aligned or not, compile one pipeline,
/// and each matches the f64 reference.
#[test]
fn matmul_cpu_small_products_share_one_pipeline_for_every_row_count() {
    let ctx = GpuContext::new(&GpuOptions { kernel_kind: Some(AdapterKind::Cpu), ..Default::default() }).unwrap();
    if !ctx.features.contains(wgpu::Features::SUBGROUP | wgpu::Features::SHADER_INT64) || ctx.info.subgroup_min_size < 8 {
        return;
    }
    let mut rng = Rng::new(21);
    let before = ctx.pipeline_stats().compiled;
    // K % 8 == 0 and K % 8 != 0; x rows aligned (offset 0, ld = K) and shifted (offset 3, ld K + 1).
    for (k, n) in [(40, 72), (37, 24)] {
        let w = rng.vec(k * n, 0.3);
        let lin = linear(&ctx, k, n, &w, None, Stored::F32TextureOnly);
        for m in 1..=40 {
            for (offset, ld) in [(0, k), (3, k + 1)] {
                let xbuf = rng.vec(offset + m * ld, 1.0);
                let x = ctx.upload("x", &[xbuf.len()], &xbuf).unwrap();
                let y = ctx.tensor("y", &[m, n]).unwrap();
                let mut plan = PlanBuilder::new(&ctx);
                ops::matmul(&mut plan, MatView { t: &x, offset, ld }, m, &lin, y.mat(), Activation::None, false).unwrap();
                plan.finish().unwrap().run(&ctx).unwrap();
                let xd: Vec<f32> = (0..m).flat_map(|r| xbuf[offset + r * ld..offset + r * ld + k].to_vec()).collect();
                let want = matmul_ref(&xd, &w, None, m, k, n, 0, None);
                let (rel, _) = rel_err(&ctx.read(&y).unwrap(), &want);
                assert!(rel <= TOL, "{m}x{k}x{n}, x offset {offset} ld {ld}: rel {rel:e}");
            }
        }
    }
    // The tiles kernel with the text that takes any alignment and any K, for every M.
    assert_eq!(ctx.pipeline_stats().compiled - before, 1, "pipelines compiled for M = 1..=40, two K, two x layouts");
}

/// Views whose rows do not start on 8-float boundaries (the CPU kernel's shifted x loads), an
/// aligned strided view, and outputs inside wider rows, with N % 8 == 0. Both weight storages.
#[test]
fn matmul_strided_views_wide() {
    let ctx = context();
    let mut rng = Rng::new(8);
    // (m, k, n, ldx, ldy, x offset, y offset)
    let cases = [(19, 24, 16, 40, 36, 8, 4), (45, 37, 24, 37, 30, 3, 5), (33, 20, 8, 21, 8, 1, 0), (40, 16, 32, 3072, 33, 1024, 1)];
    for (storage, variant) in storages().into_iter().flat_map(|s| TILED.map(|v| (s, v))) {
        for &(m, k, n, ldx, ldy, xo, yo) in &cases {
            let xbuf = rng.vec(xo + m * ldx, 1.0);
            let w = rng.vec(k * n, 0.3);
            let b = rng.vec(n, 0.5);
            let ybuf0 = rng.vec(yo + m * ldy, 1.0);
            let xt = ctx.upload("x", &[xbuf.len()], &xbuf).unwrap();
            let yt = ctx.upload("y", &[ybuf0.len()], &ybuf0).unwrap();
            let lin = linear(&ctx, k, n, &w, Some(&b), storage);
            let mut plan = PlanBuilder::new(&ctx);
            let (xv, yv) = (MatView { t: &xt, offset: xo, ld: ldx }, MatView { t: &yt, offset: yo, ld: ldy });
            matmul_with(&mut plan, variant, xv, m, &lin, yv, Activation::Gelu, true).unwrap();
            plan.finish().unwrap().run(&ctx).unwrap();
            let got = ctx.read(&yt).unwrap();
            let xd: Vec<f32> = (0..m).flat_map(|r| xbuf[xo + r * ldx..xo + r * ldx + k].to_vec()).collect();
            let y0: Vec<f32> = (0..m).flat_map(|r| ybuf0[yo + r * ldy..yo + r * ldy + n].to_vec()).collect();
            let want = matmul_ref(&xd, &stored(&w, storage), Some(&b), m, k, n, 2, Some(&y0));
            let mut expect = ybuf0.clone();
            for r in 0..m {
                expect[yo + r * ldy..yo + r * ldy + n].copy_from_slice(&want[r * n..(r + 1) * n]);
            }
            let (rel, _) = rel_err(&got, &expect);
            assert!(rel <= TOL, "{variant:?} {storage:?} strided {m}x{k}x{n} ldx {ldx} ldy {ldy} xo {xo} yo {yo}: rel {rel:e}");
        }
    }
}

#[test]
fn layernorm_matches_reference() {
    let ctx = context();
    let mut rng = Rng::new(3);
    // Both kernels; the CPU one takes vec4-aligned layouts (dim 33 and the odd offsets run the
    // generic one through its fallback). Rows sit at `offset + r * ld` in x and y. `groups`
    // LayerNorms of dim side by side in each row (the decoder's q and k in a qkv row: 2 groups,
    // ld 3 dim), each with its own slice of gamma and beta; 1 runs `layernorm_with`.
    let shapes = [
        (1, 1, true, 0, 0, 1),
        (7, 33, false, 0, 0, 1),
        (65, 64, true, 0, 0, 1),
        (130, 1024, true, 0, 0, 1),
        (3, 2048, false, 0, 0, 1),
        (9, 12, true, 8, 20, 1),
        (70, 1028, false, 4, 1036, 1),
        (5, 64, true, 3, 67, 1),
        (10, 64, false, 0, 192, 2),
        (6, 12, true, 4, 40, 3),
        (3, 33, true, 0, 0, 2),
        (33, 256, false, 8, 776, 2),
    ];
    for variant in [LayerNormVariant::Generic, LayerNormVariant::Cpu] {
        for &(rows, dim, with_bias, offset, ld, groups) in &shapes {
            let width = groups * dim;
            let ld = if ld == 0 { width } else { ld };
            let x: Vec<f32> = rng.vec(rows * width, 2.0).iter().map(|v| v + 0.7).collect();
            let g = rng.vec(width, 1.0);
            let b = rng.vec(width, 1.0);
            let mut xs = vec![0f32; offset + rows * ld];
            for r in 0..rows {
                xs[offset + r * ld..offset + r * ld + width].copy_from_slice(&x[r * width..(r + 1) * width]);
            }
            let xt = ctx.upload("x", &[xs.len()], &xs).unwrap();
            let yt = ctx.tensor("y", &[xs.len()]).unwrap();
            let ln = LayerNormW {
                gamma: ctx.upload("g", &[width], &g).unwrap(),
                beta: if with_bias { Some(ctx.upload("b", &[width], &b).unwrap()) } else { None },
                eps: 1e-5,
            };
            let view = |t| MatView { t, offset, ld };
            let mut plan = PlanBuilder::new(&ctx);
            if groups == 1 {
                layernorm_with(&mut plan, variant, view(&xt), rows, &ln, view(&yt)).unwrap();
            } else {
                layernorm_groups_with(&mut plan, variant, view(&xt), rows, groups, &ln, view(&yt)).unwrap();
            }
            plan.finish().unwrap().run(&ctx).unwrap();
            let ys = ctx.read(&yt).unwrap();
            for gi in 0..groups {
                let cols = gi * dim..(gi + 1) * dim;
                let got: Vec<f32> = (0..rows).flat_map(|r| ys[offset + r * ld + cols.start..offset + r * ld + cols.end].to_vec()).collect();
                let xg: Vec<f32> = (0..rows).flat_map(|r| x[r * width + cols.start..r * width + cols.end].to_vec()).collect();
                let want = layernorm_ref(&xg, dim, &g[cols.clone()], with_bias.then_some(&b[cols.clone()]), 1e-5);
                let (rel, _) = rel_err(&got, &want);
                assert!(
                    rel <= TOL,
                    "layernorm {variant:?} {rows}x{groups}x{dim} group {gi} offset {offset} ld {ld} bias {with_bias}: rel {rel:e}"
                );
            }
        }
    }
    // A gamma that does not split into the groups, and groups that overrun the row.
    let xt = ctx.tensor("x", &[4 * 24]).unwrap();
    let ln = LayerNormW { gamma: ctx.tensor("g", &[24]).unwrap(), beta: None, eps: 1e-5 };
    let mut plan = PlanBuilder::new(&ctx);
    let view = MatView { t: &xt, offset: 0, ld: 24 };
    assert!(layernorm_groups_with(&mut plan, LayerNormVariant::Cpu, view, 4, 5, &ln, view).is_err());
    assert!(layernorm_groups_with(&mut plan, LayerNormVariant::Cpu, view, 4, 0, &ln, view).is_err());
    let narrow = MatView { t: &xt, offset: 0, ld: 12 };
    assert!(layernorm_groups_with(&mut plan, LayerNormVariant::Cpu, narrow, 4, 2, &ln, narrow).is_err());
}

fn run_attention(
    ctx: &GpuContext,
    batch: usize,
    heads: usize,
    d: usize,
    sq: usize,
    sk: usize,
    causal: bool,
    alibi: f32,
    masked: bool,
    rng: &mut Rng,
) {
    // Every fifth key hidden; with more than one batch, all keys of the last one (its rows are 0).
    let mask: Vec<f32> = (0..batch * sk).map(|i| if i % 5 == 3 || (batch > 1 && i >= (batch - 1) * sk) { 0.0 } else { 1.0 }).collect();
    let w = heads * d;
    let q = rng.vec(batch * sq * w, 1.0);
    let k = rng.vec(batch * sk * w, 1.0);
    let v = rng.vec(batch * sk * w, 1.0);
    // K and V packed in one buffer [batch*sk, 2w] as the cross-attention's to_kv produces them.
    let mut kvbuf = vec![0f32; batch * sk * 2 * w];
    for r in 0..batch * sk {
        kvbuf[r * 2 * w..r * 2 * w + w].copy_from_slice(&k[r * w..(r + 1) * w]);
        kvbuf[r * 2 * w + w..(r + 1) * 2 * w].copy_from_slice(&v[r * w..(r + 1) * w]);
    }
    let qt = ctx.upload("q", &[batch * sq, w], &q).unwrap();
    let kvt = ctx.upload("kv", &[batch * sk, 2 * w], &kvbuf).unwrap();
    let mt = ctx.upload("mask", &[batch, sk], &mask).unwrap();
    let ot = ctx.tensor("o", &[batch * sq, w]).unwrap();
    let scale = 1.0 / (d as f32).sqrt();
    let shape = AttentionShape {
        batch,
        heads,
        head_dim: d,
        seq_q: sq,
        seq_k: sk,
        q_offset: 0,
        q_stride: w,
        k_offset: 0,
        v_offset: w,
        k_stride: 2 * w,
        v_stride: 2 * w,
        o_stride: w,
        scale,
        causal,
        alibi_max: alibi,
    };
    let mut plan = PlanBuilder::new(ctx);
    ops::attention(&mut plan, &shape, &qt, &kvt, masked.then_some(&mt), &ot).unwrap();
    plan.finish().unwrap().run(ctx).unwrap();
    let got = ctx.read(&ot).unwrap();
    let want = attention_ref(&q, &k, &v, batch, heads, d, sq, sk, scale as f64, causal, alibi as f64, masked.then_some(&mask[..]));
    let (rel, _) = rel_err(&got, &want);
    assert!(rel <= TOL, "attention b{batch} h{heads} d{d} sq{sq} sk{sk} causal {causal} alibi {alibi} mask {masked}: rel {rel:e}");
}

fn attention_cases(ctx: &GpuContext) {
    let mut rng = Rng::new(4);
    run_attention(ctx, 2, 4, 16, 17, 17, false, 0.0, false, &mut rng); // ViT-like
    run_attention(ctx, 1, 3, 64, 1, 1, false, 0.0, false, &mut rng);
    run_attention(ctx, 2, 2, 128, 13, 13, true, 8.0, false, &mut rng); // MPT-like
    run_attention(ctx, 2, 2, 32, 11, 11, true, 8.0, true, &mut rng); // padded batch
    run_attention(ctx, 1, 8, 64, 9, 70, false, 0.0, false, &mut rng); // cross-attention
    run_attention(ctx, 3, 1, 4, 5, 9, false, 0.0, true, &mut rng);
    // Head dims the CPU kernel takes, over its tile edges: full 64-query tiles plus a rest
    // (hd 64: 8 queries per lane; hd 128: 4), key counts not a multiple of 8, masks, causal
    // with fewer queries than keys, ALiBi.
    run_attention(ctx, 2, 3, 64, 77, 77, false, 0.0, false, &mut rng);
    run_attention(ctx, 1, 2, 64, 130, 130, true, 8.0, true, &mut rng);
    run_attention(ctx, 2, 2, 64, 12, 45, true, 0.0, true, &mut rng);
    run_attention(ctx, 1, 2, 128, 40, 40, true, 8.0, true, &mut rng);
    run_attention(ctx, 2, 3, 128, 5, 33, false, 4.0, false, &mut rng);
    run_attention(ctx, 1, 1, 128, 70, 3, false, 0.0, true, &mut rng);
    // Causal with more queries than keys: the first queries see no key at all (rows of 0).
    run_attention(ctx, 1, 2, 64, 20, 9, true, 0.0, false, &mut rng);
    run_attention(ctx, 1, 2, 16, 20, 9, true, 8.0, false, &mut rng);
    // Large scores (q, k of size 6: logits ~ +-100): the running max must keep exp in range.
    let mut big = Rng::new(9);
    run_attention_scaled(ctx, 2, 2, 64, 33, 41, 6.0, &mut big);
}

/// Unmasked, non-causal attention with q and k of magnitude `size`.
fn run_attention_scaled(ctx: &GpuContext, batch: usize, heads: usize, d: usize, sq: usize, sk: usize, size: f32, rng: &mut Rng) {
    let w = heads * d;
    let q = rng.vec(batch * sq * w, size);
    let k = rng.vec(batch * sk * w, size);
    let v = rng.vec(batch * sk * w, 1.0);
    let qt = ctx.upload("q", &[batch * sq, w], &q).unwrap();
    let kt = ctx.upload("k", &[batch * sk, w], &k).unwrap();
    let vt = ctx.upload("v", &[batch * sk, w], &v).unwrap();
    let ot = ctx.tensor("o", &[batch * sq, w]).unwrap();
    let scale = 1.0 / (d as f32).sqrt();
    let shape = AttentionShape {
        batch,
        heads,
        head_dim: d,
        seq_q: sq,
        seq_k: sk,
        q_offset: 0,
        q_stride: w,
        k_offset: 0,
        v_offset: 0,
        k_stride: w,
        v_stride: w,
        o_stride: w,
        scale,
        causal: false,
        alibi_max: 0.0,
    };
    let mut plan = PlanBuilder::new(ctx);
    ops::attention_kv(&mut plan, &shape, &qt, &kt, &vt, None, &ot).unwrap();
    plan.finish().unwrap().run(ctx).unwrap();
    let want = attention_ref(&q, &k, &v, batch, heads, d, sq, sk, scale as f64, false, 0.0, None);
    let (rel, _) = rel_err(&ctx.read(&ot).unwrap(), &want);
    assert!(rel <= 1e-4, "attention with large scores: rel {rel:e}");
}

#[test]
fn attention_matches_reference() {
    attention_cases(&context());
}

/// Both kernel families on whatever adapter runs the tests: the generic kernel (the GPU path)
/// and the CPU one (which falls back to the generic kernel for head dims other than 64 / 128).
#[test]
fn attention_both_families_match_reference() {
    for kind in [AdapterKind::Gpu, AdapterKind::Cpu] {
        attention_cases(&context_kind(kind));
    }
}

#[test]
fn attention_cpu_kernel_is_used_for_its_shapes() {
    let ctx = context_kind(AdapterKind::Cpu);
    if !ctx.features.contains(wgpu::Features::SUBGROUP | wgpu::Features::SHADER_INT64) || ctx.info.subgroup_min_size < 8 {
        return;
    }
    // Up to 4 queries a lane take the 4-query text, more the 12-query one.
    for (seq, want) in [(10, "/attention_cpu_q4"), (32, "/attention_cpu_q4"), (33, "/attention_cpu_q12"), (257, "/attention_cpu_q12")] {
        let x = ctx.tensor("x", &[2 * seq, 3 * 4 * 64]).unwrap();
        let y = ctx.tensor("y", &[2 * seq, 4 * 64]).unwrap();
        let mut plan = PlanBuilder::profiling(&ctx);
        ops::attention(&mut plan, &AttentionShape::fused_qkv(2, seq, 4, 64), &x, &x, None, &y).unwrap();
        let plan = plan.finish().unwrap();
        assert!(plan.stage_names().iter().any(|n| n.ends_with(want)), "{seq} queries: {:?}", plan.stage_names());
    }
}

#[test]
fn fused_qkv_layout_matches_reference() {
    let ctx = context();
    let mut rng = Rng::new(5);
    let (b, s, h, d) = (2, 10, 4, 8);
    let w = h * d;
    let qkv = rng.vec(b * s * 3 * w, 1.0);
    let split =
        |part: usize| -> Vec<f32> { (0..b * s).flat_map(|r| qkv[r * 3 * w + part * w..r * 3 * w + (part + 1) * w].to_vec()).collect() };
    let qt = ctx.upload("qkv", &[b * s, 3 * w], &qkv).unwrap();
    let ot = ctx.tensor("o", &[b * s, w]).unwrap();
    let mut plan = PlanBuilder::new(&ctx);
    ops::attention(&mut plan, &AttentionShape::fused_qkv(b, s, h, d), &qt, &qt, None, &ot).unwrap();
    plan.finish().unwrap().run(&ctx).unwrap();
    let got = ctx.read(&ot).unwrap();
    let want = attention_ref(&split(0), &split(1), &split(2), b, h, d, s, s, 1.0 / (d as f64).sqrt(), false, 0.0, None);
    let (rel, _) = rel_err(&got, &want);
    assert!(rel <= TOL, "fused qkv: rel {rel:e}");
}

#[test]
fn add_patchify_embed_match_reference() {
    let ctx = context();
    let mut rng = Rng::new(6);
    // add, full and row-broadcast
    let a = rng.vec(6 * 5, 1.0);
    let b_full = rng.vec(30, 1.0);
    let b_row = rng.vec(5, 1.0);
    let at = ctx.upload("a", &[6, 5], &a).unwrap();
    let bf = ctx.upload("bf", &[6, 5], &b_full).unwrap();
    let br = ctx.upload("br", &[5], &b_row).unwrap();
    let y1 = ctx.tensor("y1", &[6, 5]).unwrap();
    let y2 = ctx.tensor("y2", &[6, 5]).unwrap();
    // patchify: batch 2, size 6, patch 3 -> grid 2
    let (bt, size, patch) = (2, 6, 3);
    let img = rng.vec(bt * 3 * size * size, 1.0);
    let imgt = ctx.upload("img", &[bt, 3, size, size], &img).unwrap();
    let grid = size / patch;
    let cols = ctx.tensor("cols", &[bt * grid * grid, 3 * patch * patch]).unwrap();
    // vit_embed: batch 2, 4 tokens, width 8
    let (tok, wd) = (4, 8);
    let patches = rng.vec(bt * tok * wd, 1.0);
    let cls = rng.vec(wd, 1.0);
    let pos = rng.vec((tok + 1) * wd, 1.0);
    let pt = ctx.upload("p", &[bt * tok, wd], &patches).unwrap();
    let ct = ctx.upload("c", &[wd], &cls).unwrap();
    let post = ctx.upload("pos", &[tok + 1, wd], &pos).unwrap();
    let et = ctx.tensor("e", &[bt * (tok + 1), wd]).unwrap();
    let mut plan = PlanBuilder::new(&ctx);
    ops::add(&mut plan, &at, &bf, &y1).unwrap();
    ops::add(&mut plan, &at, &br, &y2).unwrap();
    ops::patchify(&mut plan, &imgt, bt, size, patch, &cols).unwrap();
    ops::vit_embed(&mut plan, &pt, &ct, &post, bt, &et).unwrap();
    plan.finish().unwrap().run(&ctx).unwrap();

    let want1: Vec<f32> = a.iter().zip(&b_full).map(|(x, y)| x + y).collect();
    let want2: Vec<f32> = a.iter().enumerate().map(|(i, x)| x + b_row[i % 5]).collect();
    assert_eq!(ctx.read(&y1).unwrap(), want1);
    assert_eq!(ctx.read(&y2).unwrap(), want2);

    let mut want_cols = Vec::new();
    for b in 0..bt {
        for gy in 0..grid {
            for gx in 0..grid {
                for c in 0..3 {
                    for ky in 0..patch {
                        for kx in 0..patch {
                            want_cols.push(img[((b * 3 + c) * size + gy * patch + ky) * size + gx * patch + kx]);
                        }
                    }
                }
            }
        }
    }
    assert_eq!(ctx.read(&cols).unwrap(), want_cols);

    let mut want_e = Vec::new();
    for b in 0..bt {
        for s in 0..=tok {
            for d in 0..wd {
                let base = if s == 0 { cls[d] } else { patches[(b * tok + s - 1) * wd + d] };
                want_e.push(pos[s * wd + d] + base);
            }
        }
    }
    assert_eq!(ctx.read(&et).unwrap(), want_e);
}

#[test]
fn bad_shapes_are_errors_not_panics() {
    let ctx = context();
    let x = ctx.tensor("x", &[4, 8]).unwrap();
    let y = ctx.tensor("y", &[4, 3]).unwrap();
    let lin = Linear::rows(ctx.tensor("w", &[8, 5]).unwrap(), None).unwrap();
    let mut plan = PlanBuilder::new(&ctx);
    assert!(ops::matmul(&mut plan, x.mat(), 4, &lin, y.mat(), Activation::None, false).is_err());
    let shape = AttentionShape::fused_qkv(2, 10, 4, 6); // head_dim 6 is not vec4-aligned
    assert!(ops::attention(&mut plan, &shape, &x, &x, None, &y).is_err());
}

#[test]
fn attention_with_separate_k_and_v_buffers() {
    // The MPT layout: q and k normalised into buffers of their own, v still inside fused QKV.
    let ctx = context();
    let mut rng = Rng::new(7);
    let (s, h, d) = (9, 2, 16);
    let w = h * d;
    let q = rng.vec(s * w, 1.0);
    let k = rng.vec(s * w, 1.0);
    let qkv = rng.vec(s * 3 * w, 1.0);
    let v: Vec<f32> = (0..s).flat_map(|r| qkv[r * 3 * w + 2 * w..(r + 1) * 3 * w].to_vec()).collect();
    let qt = ctx.upload("q", &[s, w], &q).unwrap();
    let kt = ctx.upload("k", &[s, w], &k).unwrap();
    let vt = ctx.upload("qkv", &[s, 3 * w], &qkv).unwrap();
    let ot = ctx.tensor("o", &[s, w]).unwrap();
    let shape = AttentionShape {
        batch: 1,
        heads: h,
        head_dim: d,
        seq_q: s,
        seq_k: s,
        q_offset: 0,
        q_stride: w,
        k_offset: 0,
        v_offset: 2 * w,
        k_stride: w,
        v_stride: 3 * w,
        o_stride: w,
        scale: 0.25,
        causal: true,
        alibi_max: 8.0,
    };
    let mut plan = PlanBuilder::new(&ctx);
    ops::attention_kv(&mut plan, &shape, &qt, &kt, &vt, None, &ot).unwrap();
    plan.finish().unwrap().run(&ctx).unwrap();
    let want = attention_ref(&q, &k, &v, 1, h, d, s, s, 0.25, true, 8.0, None);
    let (rel, _) = rel_err(&ctx.read(&ot).unwrap(), &want);
    assert!(rel <= TOL, "separate k/v: rel {rel:e}");
}

/// One LSTM position (`ops::matmul::matmul_lstm_with`): gates += h_prev W_hh, then the cell step,
/// against an f64 reference (gates interleaved: column 4 u + q is gate q of unit u; PyTorch's
/// i, f, g, o). The row-vector kernels fuse the step into their epilogue (one dispatch, an
/// `_lstm` kernel); other variants and `[K, N]` rows run the product and `lstm_cell`. Hidden sizes
/// below one 64-column panel, across a partial workgroup (36: 144 columns), and the paper's 1024
/// in f16; the gates row, h_prev and the h output at offsets of wider buffers.
#[test]
fn matmul_lstm_matches_reference() {
    let ctx = context();
    let mut rng = Rng::new(19);
    let cpu = ops::texture_only_supported(&ctx);
    let mut cases = vec![];
    for variant in [MatmulVariant::CpuGemv, MatmulVariant::Gpu, MatmulVariant::Naive] {
        for storage in [Stored::F32, Stored::F32Panels, Stored::F16, Stored::F32Texture, Stored::F16Texture] {
            cases.push((variant, storage, [8, 36][cases.len() % 2]));
        }
    }
    if cpu {
        cases.push((MatmulVariant::CpuGemv, Stored::F32TextureOnly, 36));
        cases.push((MatmulVariant::CpuGemv, Stored::F16TextureOnly, 1024));
    }
    cases.push((MatmulVariant::Gpu, Stored::F16, 1024));
    for (variant, storage, h) in cases {
        let n = 4 * h;
        let w = rng.vec(h * n, 1.0 / (h as f32).sqrt());
        let lin = linear(&ctx, h, n, &w, None, storage);
        let w_ref = stored(&w, storage);
        // As in the LSTM: h_prev in row 1 and the output h in row 2 of one [4, h] buffer; the
        // gates in row 2 of [3, n].
        let hbuf = rng.vec(4 * h, 1.0);
        let gates0 = rng.vec(3 * n, 1.0);
        let c0: Vec<f32> = rng.vec(h, 2.0);
        let (ht, gt, ct) =
            (ctx.upload("h", &[4, h], &hbuf).unwrap(), ctx.upload("g", &[3, n], &gates0).unwrap(), ctx.upload("c", &[h], &c0).unwrap());
        let out = &ht;
        let mut plan = PlanBuilder::profiling(&ctx);
        let cell = ops::matmul::LstmCell { c: &ct, h: out, h_offset: 2 * h };
        let prev = MatView { t: &ht, offset: h, ld: h };
        ops::matmul::matmul_lstm_with(&mut plan, variant, prev, &lin, MatView { t: &gt, offset: 2 * n, ld: n }, cell).unwrap();
        let plan = plan.finish().unwrap();
        let names: Vec<String> = plan.stage_names().iter().map(|s| s.to_string()).collect();
        plan.run(&ctx).unwrap();

        let g = matmul_ref(&hbuf[h..2 * h], &w_ref, None, 1, h, n, 0, Some(&gates0[2 * n..]));
        let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
        let (mut c_want, mut h_want) = (vec![0f32; h], vec![0f32; h]);
        for u in 0..h {
            let q = |i: usize| g[4 * u + i] as f64;
            let c = sig(q(1)) * c0[u] as f64 + sig(q(0)) * q(2).tanh();
            c_want[u] = c as f32;
            h_want[u] = (sig(q(3)) * c.tanh()) as f32;
        }
        let what = format!("{variant:?} {storage:?} hidden {h} ({names:?})");
        let gates = ctx.read(&gt).unwrap();
        assert_eq!(gates[..2 * n], gates0[..2 * n], "{what}: rows before the gates row");
        for (name, got, want) in [
            ("gates", &gates[2 * n..], &g[..]),
            ("c", &ctx.read(&ct).unwrap()[..], &c_want[..]),
            ("h", &ctx.read(out).unwrap()[2 * h..3 * h], &h_want[..]),
        ] {
            let (rel, abs) = rel_err(got, want);
            assert!(rel <= TOL, "{what}: {name} rel {rel:e} abs {abs:e}");
        }
        let hs = ctx.read(out).unwrap();
        assert!(hs[..2 * h] == hbuf[..2 * h] && hs[3 * h..] == hbuf[3 * h..], "{what}: h written outside its row");
        // Which path ran: one fused dispatch, or the product and the cell.
        let fused = names.iter().any(|s| s.contains("_lstm"));
        let want_fused = match variant {
            MatmulVariant::CpuGemv => storage != Stored::F32 && cpu,
            MatmulVariant::Gpu => storage != Stored::F32 && ctx.features.contains(wgpu::Features::SUBGROUP),
            _ => false,
        };
        assert_eq!(fused, want_fused, "{what}");
        assert_eq!(names.iter().filter(|s| s.ends_with("/lstm_cell")).count(), usize::from(!fused), "{what}");
    }
    // A W_hh whose shape is not [hidden, 4 hidden] of the cell, and an h row past the buffer.
    let lin = linear(&ctx, 8, 32, &vec![0.1; 8 * 32], None, Stored::F32Panels);
    let (x, g, c, hout) =
        (ctx.tensor("x", &[8]).unwrap(), ctx.tensor("g", &[32]).unwrap(), ctx.tensor("c", &[4]).unwrap(), ctx.tensor("h", &[8]).unwrap());
    let mut plan = PlanBuilder::new(&ctx);
    let cell = ops::matmul::LstmCell { c: &c, h: &hout, h_offset: 0 };
    assert!(ops::matmul::matmul_lstm(&mut plan, x.mat(), &lin, g.mat(), cell).is_err());
    let c8 = ctx.tensor("c8", &[8]).unwrap();
    let cell = ops::matmul::LstmCell { c: &c8, h: &hout, h_offset: 1 };
    assert!(ops::matmul::matmul_lstm(&mut plan, x.mat(), &lin, g.mat(), cell).is_err());
}
