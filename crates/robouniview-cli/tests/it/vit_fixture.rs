//! The tiny CLIP ViT fixture (written by `reference/make_fixtures.py` with open_clip in fp32),
//! stage by stage: resized image byte-exact, every float stage at relative error <= 1e-4
//! (see `robouniview_cli::verify` for why that bound).
use crate::common;

use robouniview_cli::verify::{verify_file, FLOAT_REL_TOL};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/vit_tiny.safetensors");

#[test]
fn vit_tiny_matches_pytorch_stage_by_stage() {
    let ctx = common::context();
    let reports = verify_file(&ctx, FIXTURE).expect("fixture runs");
    let stages: Vec<&str> = reports.iter().map(|r| r.stage.as_str()).collect();
    for want in ["resized", "normalized", "patch_embed", "ln_pre", "block.0", "block.1", "vit_tokens"] {
        assert!(stages.contains(&want), "stage {want} not checked; checked {stages:?}");
    }
    for r in &reports {
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
        if r.mismatches.is_none() {
            assert!(r.rel <= FLOAT_REL_TOL);
        }
    }
}

/// On the `cpu` tier every ViT weight, f32 or f16, lives in a texture alone (the tile kernel
/// reads it, at any height): no buffer holds it, and the textures hold the panels (N padded to
/// 64 columns) in rows of 2048 rgba texels.
#[test]
fn vit_tiny_weights_are_textures_only_on_the_cpu_tier() {
    use robouniview::internals::gpu::KernelTier;
    use robouniview::internals::model::config::ModelConfig;
    use robouniview::internals::model::vit::Vit;
    use robouniview::internals::ops::{Placement, WeightStorage};
    use robouniview::internals::weights::SafetensorsFile;
    // Counts the bytes it allocates: a device no other test uses.
    let ctx = common::own_context();
    if ctx.tier != KernelTier::Cpu || !robouniview::internals::ops::texture_only_supported(&ctx) {
        eprintln!("skipped: {} has no texture-only weights", ctx.describe_kernels());
        return;
    }
    let f = SafetensorsFile::open(FIXTURE).unwrap();
    let cfg = ModelConfig::from_file(&f).unwrap().vision;
    let (textures, buffers) = (ctx.texture_bytes(), ctx.bytes_allocated());
    let vit = Vit::load(&ctx, &f, WeightStorage::F32, &cfg, 2).unwrap();
    let storages = vit.weight_storages();
    assert_eq!(storages.len(), 1 + 4 * cfg.layers);
    assert!(storages.iter().all(|s| *s == (WeightStorage::F32, Placement::TextureOnly)), "{storages:?}");
    // conv1 588 x 64, then per block 64 x 192, 64 x 64, 64 x 256, 256 x 64 (K x N): each texture
    // is whole rows of 2048 texels x 16 bytes, never a power of two of them (1 or 2 rows are 3,
    // 2^k rows 2^k + 1: `GpuContext::create_texture`); `bytes` a value (4 or 2).
    let row: usize = 2048 * 16;
    let rows = |n: usize| match n {
        0..=2 => 3,
        n if n.is_power_of_two() => n + 1,
        n => n,
    };
    let expect = |bytes: usize| -> usize {
        [588usize * 64, 64 * 192, 64 * 64, 64 * 256, 256 * 64]
            .iter()
            .zip([1, cfg.layers, cfg.layers, cfg.layers, cfg.layers])
            .map(|(values, count)| rows((values * bytes).div_ceil(row)) * row * count)
            .sum()
    };
    assert_eq!((ctx.texture_bytes() - textures) as usize, expect(4));
    // The buffers hold biases, norms, embeddings and activations, not the weights: an f16 load
    // adds the same buffers, and its f16 weights as textures alone too, half the bytes (rounded
    // to whole rows).
    let texture_only_buffers = ctx.bytes_allocated() - buffers;
    let f16_textures = ctx.texture_bytes();
    let f16 = Vit::load(&ctx, &f, WeightStorage::F16, &cfg, 2).unwrap();
    let f16_buffers = ctx.bytes_allocated() - buffers - texture_only_buffers;
    assert_eq!(f16_buffers, texture_only_buffers);
    assert!(f16.weight_storages().iter().all(|s| *s == (WeightStorage::F16, Placement::TextureOnly)), "{:?}", f16.weight_storages());
    assert_eq!((ctx.texture_bytes() - f16_textures) as usize, expect(2));
}

#[test]
fn corrupted_weight_is_reported_by_name() {
    // Break one tensor's shape in a copy of the fixture: the error must name it.
    use safetensors::tensor::TensorView;
    let bytes = std::fs::read(FIXTURE).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let target = "vision_encoder.visual.transformer.resblocks.1.mlp.c_fc.bias";
    let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in st.tensors() {
        if name == "vision_encoder.visual.ln_pre.weight" {
            continue; // and drop one tensor entirely
        }
        let (shape, data) = if name == target {
            (vec![t.shape()[0] - 4], t.data()[..t.data().len() - 16].to_vec())
        } else {
            (t.shape().to_vec(), t.data().to_vec())
        };
        owned.push((name, t.dtype(), shape, data));
    }
    let views: Vec<(String, TensorView)> =
        owned.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    let dir = std::env::temp_dir().join(format!("ruv-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("broken.safetensors");
    safetensors::serialize_to_file(views, meta.metadata().clone(), &path).unwrap();
    let ctx = common::context();
    let err = verify_file(&ctx, path.to_str().unwrap()).expect_err("broken fixture must fail").to_string();
    assert!(err.contains(target) && err.contains("[252]") && err.contains("[256]"), "{err}");
    assert!(err.contains("vision_encoder.visual.ln_pre.weight"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
