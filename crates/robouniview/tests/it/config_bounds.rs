//! Every configuration field has bounds, checked when the configuration is read: a value just
//! outside each bound is an error naming the field, the value and the bounds, the paper and tiny
//! configurations fit inside, `{}` is the paper configuration, and docs/weights.md lists the same
//! bounds as the code. The sizes of the hostile files that used to panic or exhaust memory
//! (a window of 2^58 or 3000, an image of 10^5 pixels, a PETR image of 2^31, a zero width, a
//! negative LayerNorm epsilon) are errors too.
use robouniview::internals::model::config::*;
use robouniview::internals::model::decoder::{ALIBI_BIAS_MAX, CROSS_HEADS, VOCAB};
use robouniview::internals::model::perceiver::{HEAD_DIM, LATENTS, PERCEIVER_HEADS};
use robouniview::internals::model::policy_head::{LSTM_LAYERS, MLP_LAYERS, WINDOW};
use robouniview::internals::model::uvformer::{UV_GRID, UV_HEADS, UV_LAYERS, UV_POINTS, Z_ANCHORS};

type Edit = Box<dyn Fn(&mut ModelConfig, bool)>;

/// One bounded field: its row in docs/weights.md, its name in errors, its bounds, and an edit
/// of the paper configuration that sets it just above (`true`) or just below (`false`) them,
/// with the value the error shows.
struct Row {
    doc: &'static str,
    field: &'static str,
    bounds: String,
    edit: Edit,
    shown: (String, Option<String>),
}

fn usize_row(doc: &'static str, field: &'static str, b: Bounds<usize>, set: impl Fn(&mut ModelConfig, usize) + 'static) -> Row {
    let below = (b.min > 0).then(|| (b.min - 1).to_string());
    Row {
        doc,
        field,
        bounds: b.describe(),
        shown: ((b.max + 1).to_string(), below),
        edit: Box::new(move |c, above| set(c, if above { b.max + 1 } else { b.min.saturating_sub(1) })),
    }
}

fn real_row(
    doc: &'static str,
    field: &'static str,
    b: Bounds<f64>,
    over: f64,
    under: f64,
    set: impl Fn(&mut ModelConfig, f64) + 'static,
) -> Row {
    Row {
        doc,
        field,
        bounds: b.describe(),
        shown: (format!("{over}"), Some(format!("{under}"))),
        edit: Box::new(move |c, above| set(c, if above { over } else { under })),
    }
}

fn rows() -> Vec<Row> {
    vec![
        usize_row("vision.image_size", "vision.image_size", IMAGE_SIZE, |c, v| c.vision.image_size = v),
        usize_row("vision.patch_size", "vision.patch_size", PATCH_SIZE, |c, v| c.vision.patch_size = v),
        Row {
            doc: "vision.image_size / vision.patch_size",
            field: "vision.image_size / vision.patch_size",
            bounds: VIT_GRID.describe(),
            shown: ("65".into(), None),
            edit: Box::new(|c, _| {
                c.vision.image_size = 65 * 14;
                c.vision.patch_size = 14;
            }),
        },
        usize_row("vision.width", "vision.width", WIDTH, |c, v| c.vision.width = v),
        usize_row("vision.layers", "vision.layers", LAYERS, |c, v| c.vision.layers = v),
        usize_row("vision.heads", "vision.heads", HEADS, |c, v| c.vision.heads = v),
        usize_row("vision.mlp_dim", "vision.mlp_dim", FF_WIDTH, |c, v| c.vision.mlp_dim = v),
        real_row("vision.ln_eps", "vision.ln_eps", LN_EPS, 0.5, -1.0, |c, v| c.vision.ln_eps = v),
        real_row("vision.mean[c]", "vision.mean[1]", PIXEL_MEAN, 2.0, -0.5, |c, v| c.vision.mean[1] = v as f32),
        real_row("vision.std[c]", "vision.std[2]", PIXEL_STD, 1e4, 0.0, |c, v| c.vision.std[2] = v as f32),
        usize_row("uvformer.layers", "uvformer.layers", UV_LAYERS, |c, v| c.uvformer.as_mut().unwrap().layers = v),
        usize_row("uvformer.heads", "uvformer.heads", UV_HEADS, |c, v| c.uvformer.as_mut().unwrap().heads = v),
        usize_row("uvformer.points", "uvformer.points", UV_POINTS, |c, v| c.uvformer.as_mut().unwrap().points = v),
        usize_row("uvformer.z_anchors", "uvformer.z_anchors", Z_ANCHORS, |c, v| c.uvformer.as_mut().unwrap().z_anchors = v),
        usize_row("uvformer.grid[i]", "uvformer.grid[1]", UV_GRID, |c, v| c.uvformer.as_mut().unwrap().grid[1] = v),
        real_row("uvformer.pc_range[i]", "uvformer.pc_range[4]", METRES, 1e3, -1e3, |c, v| c.uvformer.as_mut().unwrap().pc_range[4] = v),
        real_row("uvformer.voxel[i]", "uvformer.voxel[0]", METRES, 101.0, -101.0, |c, v| c.uvformer.as_mut().unwrap().voxel[0] = v),
        usize_row("petr.depths (count)", "petr.depths (count)", PETR_DEPTHS, |c, v| c.petr.as_mut().unwrap().depths = vec![0.1; v]),
        real_row("petr.depths[i]", "petr.depths[2]", METRES, 101.0, -101.0, |c, v| c.petr.as_mut().unwrap().depths[2] = v),
        real_row("petr.range[i]", "petr.range[0]", METRES, 101.0, -101.0, |c, v| c.petr.as_mut().unwrap().range[0] = v),
        usize_row("petr.hidden", "petr.hidden", FF_WIDTH, |c, v| c.petr.as_mut().unwrap().hidden = v),
        usize_row("petr.image_size", "petr.image_size", IMAGE_SIZE, |c, v| c.petr.as_mut().unwrap().image_size = v),
        real_row("petr.fov_deg", "petr.fov_deg", FOV_DEG, 180.0, 0.0, |c, v| c.petr.as_mut().unwrap().fov_deg = v),
        usize_row("perceiver.layers", "perceiver.layers", LAYERS, |c, v| c.perceiver.as_mut().unwrap().layers = v),
        usize_row("perceiver.heads", "perceiver.heads", PERCEIVER_HEADS, |c, v| c.perceiver.as_mut().unwrap().heads = v),
        usize_row("perceiver.dim_head", "perceiver.dim_head", HEAD_DIM, |c, v| c.perceiver.as_mut().unwrap().dim_head = v),
        usize_row("perceiver.latents", "perceiver.latents", LATENTS, |c, v| c.perceiver.as_mut().unwrap().latents = v),
        usize_row("perceiver.ff_mult", "perceiver.ff_mult", FF_MULT, |c, v| c.perceiver.as_mut().unwrap().ff_mult = v),
        usize_row("cameras.<cam>.width", "cameras.static.width", CAMERA_SIZE, |c, v| c.cameras.as_mut().unwrap().r#static.width = v),
        usize_row("cameras.<cam>.height", "cameras.gripper.height", CAMERA_SIZE, |c, v| c.cameras.as_mut().unwrap().gripper.height = v),
        usize_row("decoder.d_model", "decoder.d_model", WIDTH, |c, v| c.decoder.as_mut().unwrap().d_model = v),
        usize_row("decoder.heads", "decoder.heads", HEADS, |c, v| c.decoder.as_mut().unwrap().heads = v),
        usize_row("decoder.layers", "decoder.layers", LAYERS, |c, v| c.decoder.as_mut().unwrap().layers = v),
        usize_row("decoder.mlp_ratio", "decoder.mlp_ratio", FF_MULT, |c, v| c.decoder.as_mut().unwrap().mlp_ratio = v),
        usize_row("decoder.vocab", "decoder.vocab", VOCAB, |c, v| c.decoder.as_mut().unwrap().vocab = v),
        real_row("decoder.alibi_bias_max", "decoder.alibi_bias_max", ALIBI_BIAS_MAX, 65.0, -1.0, |c, v| {
            c.decoder.as_mut().unwrap().alibi_bias_max = v as f32
        }),
        usize_row("decoder.cross_heads", "decoder.cross_heads", CROSS_HEADS, |c, v| c.decoder.as_mut().unwrap().cross_heads = v),
        usize_row("decoder.cross_dim_head", "decoder.cross_dim_head", HEAD_DIM, |c, v| c.decoder.as_mut().unwrap().cross_dim_head = v),
        usize_row("decoder.cross_ff_mult", "decoder.cross_ff_mult", FF_MULT, |c, v| c.decoder.as_mut().unwrap().cross_ff_mult = v),
        real_row("decoder.ln_eps", "decoder.ln_eps", LN_EPS, 0.5, -1.0, |c, v| c.decoder.as_mut().unwrap().ln_eps = v),
        usize_row("policy.lstm_hidden", "policy.lstm_hidden", WIDTH, |c, v| c.policy.as_mut().unwrap().lstm_hidden = v),
        usize_row("policy.lstm_layers", "policy.lstm_layers", LSTM_LAYERS, |c, v| c.policy.as_mut().unwrap().lstm_layers = v),
        usize_row("policy.window", "policy.window", WINDOW, |c, v| c.policy.as_mut().unwrap().window = v),
        usize_row("policy.mlp (count)", "policy.mlp (count)", MLP_LAYERS, |c, v| c.policy.as_mut().unwrap().mlp = vec![64; v]),
        usize_row("policy.mlp[i]", "policy.mlp[1]", WIDTH, |c, v| c.policy.as_mut().unwrap().mlp[1] = v),
    ]
}

#[test]
fn paper_and_tiny_configurations_are_within_bounds_and_empty_json_is_the_paper() {
    ModelConfig::paper().validate().unwrap();
    ModelConfig::tiny().validate().unwrap();
    assert_eq!(ModelConfig::from_json("{}").unwrap(), ModelConfig::paper());
    assert_eq!(ModelConfig::from_json(" { } ").unwrap(), ModelConfig::paper());
    // A configuration naming sections holds only those (the ViT fixture's).
    let vit = ModelConfig::from_json(r#"{"vision": {"image_size": 56, "width": 64, "heads": 4}}"#).unwrap();
    assert!(vit.uvformer.is_none() && vit.decoder.is_none());
    assert_eq!(ModelConfig::paper().to_json(), ModelConfig::from_json(&ModelConfig::paper().to_json()).unwrap().to_json());
}

#[test]
fn a_value_just_outside_each_bound_is_an_error_naming_field_value_and_bounds() {
    for row in rows() {
        for above in [true, false] {
            let shown = if above { Some(&row.shown.0) } else { row.shown.1.as_ref() };
            let Some(shown) = shown else { continue };
            let mut c = ModelConfig::paper();
            (row.edit)(&mut c, above);
            let e = c.validate().expect_err(&format!("{} = {shown} passed", row.field)).to_string();
            let want = format!("`{}` = {shown} is outside its bounds {}", row.field, row.bounds);
            assert!(e.contains(&want), "{}: wanted `{want}` in: {e}", row.field);
            // The same through the JSON a file carries.
            let e = ModelConfig::from_json(&c.to_json()).unwrap_err().to_string();
            assert!(e.contains(&want), "{} (JSON): {e}", row.field);
        }
    }
}

#[test]
fn the_docs_list_the_same_bounds() {
    let docs = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/weights.md")).unwrap();
    let table = &docs[docs.find("## Bounds").expect("docs/weights.md has a Bounds section")..];
    for row in rows() {
        let line = table.lines().find(|l| l.contains(&format!("`{}`", row.doc))).unwrap_or_else(|| panic!("no row for `{}`", row.doc));
        assert!(line.contains(&format!("| {} |", row.bounds)), "docs row of `{}` does not say {}: {line}", row.doc, row.bounds);
    }
}

#[test]
fn the_hostile_configurations_of_the_issue_are_named_errors() {
    let policy = |json: &str| {
        let mut v: serde_json::Value = serde_json::from_str(&ModelConfig::tiny().to_json()).unwrap();
        let patch: serde_json::Value = serde_json::from_str(json).unwrap();
        for (section, fields) in patch.as_object().unwrap() {
            for (k, x) in fields.as_object().unwrap() {
                v[section][k] = x.clone();
            }
        }
        ModelConfig::from_json(&v.to_string()).unwrap_err().to_string()
    };
    for (patch, field, value) in [
        (r#"{"policy": {"window": 288230376151711744}}"#, "policy.window", "288230376151711744"),
        (r#"{"policy": {"window": 3000}}"#, "policy.window", "3000"),
        (r#"{"petr": {"image_size": 2147483648}}"#, "petr.image_size", "2147483648"),
        (r#"{"vision": {"image_size": 100000, "patch_size": 14}}"#, "vision.image_size", "100000"),
        (r#"{"vision": {"width": 0}}"#, "vision.width", "0"),
        (r#"{"decoder": {"ln_eps": -1.0}}"#, "decoder.ln_eps", "-1"),
        (r#"{"decoder": {"vocab": 18446744073709551615}}"#, "decoder.vocab", "18446744073709551615"),
        (r#"{"vision": {"std": [0.2, 0.0, 0.2]}}"#, "vision.std[1]", "0"),
    ] {
        let e = policy(patch);
        assert!(e.contains(&format!("`{field}` = {value} is outside its bounds")), "{patch}: {e}");
    }
    // Contradictions other than bounds are named too.
    let e = policy(r#"{"uvformer": {"grid": [21, 20]}}"#);
    assert!(e.contains("`uvformer.grid[0]` = 21") && e.contains("round("), "{e}");
    let e = policy(r#"{"vision": {"heads": 3}}"#);
    assert!(e.contains("`width` = 64 is not divisible by `heads` = 3"), "{e}");
    // A type error shows where it is.
    let e = ModelConfig::from_json(r#"{"policy": {"window": -1}}"#).unwrap_err().to_string();
    assert!(e.contains("invalid JSON") && e.contains("\"window\": -1"), "{e}");
}

#[test]
fn shape_products_and_buffers_over_the_limits_are_errors_before_allocation() {
    use robouniview::internals::gpu::{checked_numel, f32_bytes, GpuContext, GpuOptions};
    let e = checked_numel("t", &[1 << 32, 1 << 32, 2]).unwrap_err().to_string();
    assert!(e.contains("tensor `t` is too large"), "{e}");
    assert_eq!(checked_numel("t", &[3, 0, 5]).unwrap(), 0);
    assert!(f32_bytes("t", usize::MAX / 2).is_err());
    let ctx = GpuContext::new(&GpuOptions::default()).unwrap();
    let before = ctx.buffers_created();
    // Wraps to 0 in 64-bit arithmetic: 2^62 * 4 bytes.
    let e = ctx.tensor("wrapping", &[1 << 31, 1 << 31]).unwrap_err().to_string();
    assert!(e.contains("`wrapping` is too large"), "{e}");
    let bind = ctx.limits.max_storage_buffer_binding_size;
    let e = ctx.tensor("over.binding", &[(bind / 4 + 1) as usize]).unwrap_err().to_string();
    assert!(e.contains("buffer `over.binding` is too large") && e.contains(&bind.to_string()), "{e}");
    let e = ctx.check_tensor("bench.x", &[100_000, 100_000]).unwrap_err().to_string();
    assert!(e.contains("`bench.x` is too large"), "{e}");
    assert_eq!(ctx.buffers_created(), before, "a refused buffer was created");
    // Op wrappers check offsets without overflow.
    let x = ctx.tensor("x", &[8]).unwrap();
    let mut plan = robouniview::internals::gpu::PlanBuilder::new(&ctx);
    let e = robouniview::internals::ops::copy(&mut plan, &x, usize::MAX, &x, 0, 2).unwrap_err().to_string();
    assert!(e.starts_with("copy"), "{e}");
    let e = robouniview::internals::ops::add_slices(&mut plan, &x, 1, &x, 0, 4, &x, usize::MAX - 2, 4).unwrap_err().to_string();
    assert!(e.starts_with("add"), "{e}");
}
