//! Calibration helpers and checks, against values worked out by hand.

use robouniview::camera::Camera;
use robouniview::internals::model::reference_points::{linspace, project, reference_points, GridConfig};

/// An OpenGL view matrix (column-major, as PyBullet returns) of a camera at `eye` looking
/// straight down the world -z axis with image-up = world +y.
fn looking_down(eye: [f64; 3]) -> [f64; 16] {
    // OpenGL camera axes in world: x_cam = +x, y_cam = +y, z_cam (backwards) = +z.
    // View = [R | -R eye] with R = I here; column-major storage.
    let mut m = [0f64; 16];
    m[0] = 1.0;
    m[5] = 1.0;
    m[10] = 1.0;
    m[12] = -eye[0];
    m[13] = -eye[1];
    m[14] = -eye[2];
    m[15] = 1.0;
    m
}

#[test]
fn calvin_camera_projects_the_point_below_it_to_the_centre() {
    let cam = Camera::from_calvin(&looking_down([0.1, -0.2, 1.5]), 10.0, 200, 200);
    cam.validate("static").unwrap();
    // f = H / (2 tan(fov/2)) with fov 10 degrees.
    let f = 200.0 / (2.0 * (5f64).to_radians().tan());
    assert!((cam.intrinsic[0][0] - f).abs() < 1e-9 && cam.intrinsic[0][2] == 100.0 && cam.intrinsic[1][2] == 100.0);
    // OpenCV axes: z forward = world -z, y down = world -y.
    assert_eq!(cam.extrinsic[2][2], -1.0);
    assert_eq!(cam.extrinsic[1][1], -1.0);
    assert!((cam.extrinsic[2][3] - 1.5).abs() < 1e-12, "depth of the world origin plane");
    // The point straight below the camera is at the principal point: pixel 100 -> 100/200.
    let (u, v) = project(&cam, 0.1, -0.2, 0.3).unwrap();
    assert_eq!((u, v), (0.5, 0.5));
    // A point 1 cm in +x moves right by f * 0.01 / depth pixels (truncated).
    let (u, _) = project(&cam, 0.11, -0.2, 0.3).unwrap();
    assert_eq!(u, (100.0 + f * 0.01 / 1.2).trunc() / 200.0);
    // A point above the camera is behind it.
    assert!(project(&cam, 0.1, -0.2, 2.0).is_none());
}

#[test]
fn grid_axes_follow_numpy_linspace() {
    let (x, _, z) = GridConfig::default().axes();
    assert_eq!(x.len(), 20);
    assert_eq!(x[0], -0.525);
    assert_eq!(x[19], 0.525);
    assert_eq!(z, vec![0.25, 0.4, 0.55, 0.7000000000000001, 0.8500000000000001]);
    assert_eq!(linspace(0.0, 1.0, 1), vec![0.0]);
}

#[test]
fn camera_that_sees_nothing_gives_weight_one() {
    // Looking down from below the table: every point is behind it.
    let mut view = looking_down([0.0, 0.0, -3.0]);
    view[10] = 1.0;
    let cam = Camera::from_calvin(&view, 10.0, 200, 200);
    let far = Camera::from_calvin(&looking_down([50.0, 50.0, 1.0]), 10.0, 84, 84);
    let r = reference_points(&GridConfig::default(), &[&cam, &far]);
    assert_eq!(r.seen_per_camera, vec![0, 0]);
    assert!(r.valid_weight.iter().all(|w| *w == 1.0));
    assert!(r.points.iter().all(|p| *p == -99.0));
}

#[test]
fn bad_calibrations_are_named_errors() {
    let good = Camera::from_calvin(&looking_down([0.0, 0.0, 1.0]), 75.0, 84, 84);
    good.validate("gripper").unwrap();

    let mut nan = good.clone();
    nan.extrinsic[0][3] = f64::NAN;
    let e = nan.validate("gripper").unwrap_err().to_string();
    assert!(e.contains("gripper camera") && e.contains("NaN"), "{e}");

    let mut singular = good.clone();
    singular.intrinsic[0][0] = 0.0;
    let e = singular.validate("static").unwrap_err().to_string();
    assert!(e.contains("static camera") && e.contains("singular"), "{e}");

    for (r, c) in [(0, 0), (1, 1)] {
        let mut mirrored = good.clone();
        mirrored.intrinsic[r][c] = -mirrored.intrinsic[r][c];
        let e = mirrored.validate("static").unwrap_err().to_string();
        assert!(e.contains("static camera") && e.contains("focal lengths") && e.contains("positive"), "{e}");
    }

    let mut huge = good.clone();
    huge.width = 1 << 40;
    let e = huge.validate("gripper").unwrap_err().to_string();
    assert!(e.contains("gripper camera") && e.contains("exceeds 8192"), "{e}");

    let mut skew = good.clone();
    skew.extrinsic[0][1] = 0.01;
    let e = skew.validate("gripper").unwrap_err().to_string();
    assert!(e.contains("orthonormal"), "{e}");

    let e = good.check_image("gripper", 200, 200).unwrap_err().to_string();
    assert!(e.contains("gripper camera") && e.contains("200x200") && e.contains("84x84"), "{e}");
}

#[test]
fn look_at_matches_the_fixture_view_matrix() {
    // The fixture's static camera was built by the reference's look_at (pybullet semantics).
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/uvformer_tiny.safetensors");
    let f = robouniview::internals::weights::SafetensorsFile::open(path).unwrap();
    let (_, vm) = f.f64_any("input.calib.static.view_matrix").unwrap();
    let want = Camera::from_calvin(&vm.try_into().unwrap(), 10.0, 200, 200);
    assert_eq!(Camera::calvin_static(), want);
    Camera::example_gripper().validate("gripper").unwrap();
}
