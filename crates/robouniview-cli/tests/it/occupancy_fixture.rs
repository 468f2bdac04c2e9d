//! The occupancy decoder against the PyTorch reference (`reference/make_occupancy_fixture.py`,
//! the authors' `occ_head.py` modules): every stored stage at relative error <= 1e-4, and the
//! check fails for an input laid out the wrong way round.
use crate::common;

use robouniview::internals::gpu::PlanBuilder;
use robouniview::internals::model::occupancy::{OccupancyConfig, OccupancyHead};
use robouniview::internals::weights::SafetensorsFile;
use robouniview_cli::verify::{fixture_warnings, rel_err, verify_file};

fn path() -> String {
    common::repo_path("tests/fixtures/occupancy_tiny.safetensors")
}

#[test]
fn every_stage_of_the_occupancy_decoder_matches_pytorch() {
    let ctx = common::context();
    let reports = verify_file(&ctx, &path()).expect("fixture runs");
    let stages: Vec<&str> = reports.iter().map(|r| r.stage.as_str()).collect();
    for want in
        ["occupancy.up2d_3d", "occupancy.conv3d_1", "occupancy.maxpool", "occupancy.unified_3d", "occupancy.decoder.conv3d_2", "occupancy"]
    {
        assert!(stages.contains(&want), "stage {want} not checked; checked {stages:?}");
    }
    for r in &reports {
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
    }
    // Every decoder tensor is read: none is reported unused.
    let warnings = fixture_warnings(&SafetensorsFile::open(path()).unwrap()).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
}

#[test]
fn the_sizes_come_from_the_tensors_and_a_transposed_input_fails() {
    let ctx = common::context();
    let f = SafetensorsFile::open(path()).expect("fixture");
    let grid = robouniview::internals::model::config::ModelConfig::from_file(&f).unwrap().uvformer.unwrap().grid_config();
    let cfg = OccupancyConfig::from_file(&f, &grid).unwrap().expect("the fixture holds the decoder");
    assert_eq!((cfg.in_channels, cfg.channels, cfg.z, cfg.out_channels), (64, 8, 4, 4));
    assert_eq!(cfg.output_shape(), [4, 16, 80, 80]);
    // Feed the stored [C, X*Y] map as if it were [X*Y, C] tokens: the output must be far off.
    let (_, uv) = f.f32_any("input.occupancy.uv_feat").unwrap();
    let tokens = ctx.upload("wrong", &[400, 64], &uv).unwrap();
    let head = OccupancyHead::load(&ctx, &f, &cfg).unwrap();
    let mut plan = PlanBuilder::new(&ctx);
    head.record(&mut plan, &tokens).unwrap();
    plan.finish().unwrap().run(&ctx).unwrap();
    let (_, want) = f.f32_any("expected.occupancy").unwrap();
    let (rel, _) = rel_err(&ctx.read(head.output()).unwrap(), &want);
    assert!(rel > 1e-2, "a transposed input went unnoticed (rel {rel:e})");
    // A unified view of the wrong size is an error that names it.
    let small = ctx.tensor("small", &[100, 64]).unwrap();
    let e = head.record(&mut PlanBuilder::new(&ctx), &small).expect_err("wrong size").to_string();
    assert!(e.contains("unified view"), "{e}");
}
