//! `robouniview view` on the committed tiny episode: the PNG decodes, has the documented size,
//! and shows what the library drew.

use crate::common;
use common::repo_path;

fn decode(path: &str) -> (u32, u32, Vec<u8>) {
    let file = std::fs::File::open(path).expect("the PNG was written");
    let mut reader = png::Decoder::new(std::io::BufReader::new(file)).read_info().expect("a PNG header");
    let mut buf = vec![0u8; reader.output_buffer_size().expect("a buffer size")];
    let info = reader.next_frame(&mut buf).expect("PNG data");
    assert_eq!((info.color_type, info.bit_depth), (png::ColorType::Rgb, png::BitDepth::Eight));
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn run_view(args: &[&str], out: &str) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_robouniview"))
        .args(["view", "--episode", &repo_path("tests/fixtures/episode_tiny.safetensors"), "--out", out])
        .args(args)
        .output()
        .expect("the robouniview binary runs");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "view failed: {stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    stdout
}

#[test]
fn calib_only_view_of_the_tiny_episode_is_a_png_of_the_documented_size() {
    let dir = std::env::temp_dir().join(format!("robouniview-view-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temp dir");
    let out = dir.join("view.png").display().to_string();
    let stdout = run_view(&["--step", "3", "--calib-only"], &out);
    assert!(stdout.contains("static camera: sees"), "{stdout}");
    let (w, h, rgb) = decode(&out);
    assert_eq!((w as usize, h as usize), (robouniview::view::WIDTH, robouniview::view::HEIGHT));
    assert_eq!((w, h), (1620, 1140), "the README documents 1620 x 1140");

    // The file holds exactly what the library renders for that step.
    let ep = robouniview_cli::episode::Episode::open(&repo_path("tests/fixtures/episode_tiny.safetensors")).expect("episode");
    let req = robouniview_cli::view::ViewRequest {
        episode: &repo_path("tests/fixtures/episode_tiny.safetensors"),
        step: 3,
        weights: None,
        occupancy_weights: None,
        tokenizer: None,
        calib_only: true,
        options: Default::default(),
    };
    let report = robouniview_cli::view::render(&req).expect("render");
    assert!(rgb == report.canvas.rgb, "PNG pixels differ from the rendered canvas");
    assert!(ep.steps > 3);
    // Both cameras see part of the grid in the recorded episode.
    assert!(report.coverage.iter().all(|(_, c)| c.seen > 0 && c.seen < c.points));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_step_past_the_episode_is_an_error_that_names_it() {
    let req = robouniview_cli::view::ViewRequest {
        episode: &repo_path("tests/fixtures/episode_tiny.safetensors"),
        step: 1000,
        weights: None,
        occupancy_weights: None,
        tokenizer: None,
        calib_only: true,
        options: Default::default(),
    };
    let err = robouniview_cli::view::render(&req).err().expect("an error").to_string();
    assert!(err.contains("--step") && err.contains("1000"), "{err}");
}

#[test]
fn with_the_occupancy_decoder_the_prediction_is_drawn() {
    let dir = std::env::temp_dir().join(format!("robouniview-view-occ-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temp dir");
    let out = dir.join("view.png").display().to_string();
    let weights = repo_path("tests/fixtures/policy_tiny.safetensors");
    let occ = repo_path("tests/fixtures/occupancy_tiny.safetensors");
    // `--kernels gpu`: the step runs the whole policy, whose kernels compile in a third of the
    // default tier's time on the software adapter; what is checked (the decoder ran and its
    // prediction is drawn) does not depend on the kernels.
    let stdout = run_view(&["--step", "10", "--weights", &weights, "--occupancy-weights", &occ, "--kernels", "gpu"], &out);
    assert!(stdout.contains("occupancy: 80 x 80 x 16 voxels"), "{stdout}");
    let (w, h, _) = decode(&out);
    assert_eq!((w, h), (1620, 1140));
    // The policy's weights alone hold no decoder: the panels say so instead.
    let stdout = run_view(&["--step", "10", "--weights", &weights], &out);
    assert!(stdout.contains("occupancy: not drawn") && stdout.contains("holds no occupancy decoder"), "{stdout}");
    std::fs::remove_dir_all(&dir).ok();
}
