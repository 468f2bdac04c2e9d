//! Camera calibration (docs/model.md §3), in f64. Passed every step: the gripper camera moves with the
//! arm, and a caller may swap in a camera the policy never saw.

use crate::error::{Error, Result};

/// Extrinsic (world -> camera, OpenCV axes: x right, y down, z forward), intrinsic, image size.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub extrinsic: [[f64; 4]; 4],
    pub intrinsic: [[f64; 3]; 3],
    pub width: usize,
    pub height: usize,
}

impl Camera {
    /// From CALVIN / PyBullet data: a 16-float OpenGL view matrix (column-major, as PyBullet
    /// returns it), the vertical field of view in degrees and the square image size.
    /// E = viewMatrix.reshape(4,4).T with rows 1 and 2 negated (OpenGL -> OpenCV axes);
    /// `K = [[f,0,H/2],[0,f,H/2],[0,0,1]]`, `f = H / (2 tan(fov/2))`.
    pub fn from_calvin(view_matrix: &[f64; 16], fov_deg: f64, width: usize, height: usize) -> Self {
        let mut e = [[0f64; 4]; 4];
        for r in 0..4 {
            for c in 0..4 {
                // reshape(4,4) gives m[i][j] = v[4i + j]; .T swaps to v[4j + i].
                e[r][c] = view_matrix[4 * c + r];
            }
        }
        // OpenGL camera (y up, looking down -z) to OpenCV (y down, looking down +z).
        for row in &mut e[1..3] {
            row.iter_mut().for_each(|v| *v = -*v);
        }
        let h = height as f64;
        let f = h / (2.0 * (fov_deg.to_radians() / 2.0).tan());
        let k = [[f, 0.0, h / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]];
        Self { extrinsic: e, intrinsic: k, width, height }
    }

    /// PyBullet's `computeViewMatrix(eye, target, up)` (column-major, rounded to f32 as PyBullet
    /// computes it), then [`Camera::from_calvin`].
    pub fn look_at(eye: [f64; 3], target: [f64; 3], up: [f64; 3], fov_deg: f64, width: usize, height: usize) -> Self {
        let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
        let norm = |a: [f64; 3]| {
            let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
            [a[0] / n, a[1] / n, a[2] / n]
        };
        let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        let f = norm(sub(target, eye));
        let s = norm(cross(f, norm(up)));
        let u = cross(s, f);
        // Row-major world -> OpenGL camera; stored column-major.
        let rows =
            [[s[0], s[1], s[2], -dot(s, eye)], [u[0], u[1], u[2], -dot(u, eye)], [-f[0], -f[1], -f[2], dot(f, eye)], [0.0, 0.0, 0.0, 1.0]];
        let mut vm = [0f64; 16];
        for r in 0..4 {
            for c in 0..4 {
                vm[4 * c + r] = rows[r][c] as f32 as f64;
            }
        }
        Self::from_calvin(&vm, fov_deg, width, height)
    }

    /// CALVIN's static camera (`calvin_env` conf/cameras/static.yaml: fov 10, 200 x 200).
    pub fn calvin_static() -> Self {
        Self::look_at(
            [2.871459009488717, -2.166602199425597, 2.555159848480571],
            [-0.026242351159453392, -0.0302329882979393, 0.3920000493526459],
            [0.4041403970338857, 0.22629790978217404, 0.8862616969685161],
            10.0,
            200,
            200,
        )
    }

    /// A gripper camera pose above the table (fov 75, 84 x 84), for benchmarks and examples.
    pub fn example_gripper() -> Self {
        Self::look_at([0.06, -0.14, 0.62], [0.36, 0.06, -0.31], [1.0, 0.1, 0.3], 75.0, 84, 84)
    }

    /// Reject what would give garbage or NaN downstream; `name` is the camera's role.
    pub fn validate(&self, name: &str) -> Result<()> {
        let bad = |m: String| Err(Error::BadInput { what: format!("{name} camera calibration"), message: m });
        if self.extrinsic.iter().flatten().chain(self.intrinsic.iter().flatten()).any(|v| !v.is_finite()) {
            return bad("contains NaN or Inf".into());
        }
        if self.width == 0 || self.height == 0 {
            return bad(format!("image size {}x{} is empty", self.width, self.height));
        }
        let max = crate::model::config::CAMERA_SIZE.max;
        if self.width > max || self.height > max {
            return bad(format!("image size {}x{} exceeds {max} pixels per side", self.width, self.height));
        }
        let k = &self.intrinsic;
        let det = k[0][0] * (k[1][1] * k[2][2] - k[1][2] * k[2][1]) - k[0][1] * (k[1][0] * k[2][2] - k[1][2] * k[2][0])
            + k[0][2] * (k[1][0] * k[2][1] - k[1][1] * k[2][0]);
        if det.abs() < 1e-12 || k[0][0] == 0.0 || k[1][1] == 0.0 {
            return bad(format!("intrinsic matrix is singular (det {det:e}, fx {}, fy {})", k[0][0], k[1][1]));
        }
        // OpenCV's pinhole model: a negative focal length mirrors the image, which no calibration
        // of a real camera gives (and the validity test would then accept points behind it).
        if !(k[0][0] > 0.0 && k[1][1] > 0.0) {
            return bad(format!("focal lengths fx = {}, fy = {} must be positive", k[0][0], k[1][1]));
        }
        let e = &self.extrinsic;
        if e[3] != [0.0, 0.0, 0.0, 1.0] {
            return bad(format!("extrinsic bottom row is {:?}, expected [0, 0, 0, 1]", e[3]));
        }
        // R R^T = I within 1e-6.
        let mut worst = 0f64;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|c| e[i][c] * e[j][c]).sum();
                worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
            }
        }
        if worst > 1e-6 {
            return bad(format!("extrinsic rotation is not orthonormal (|R R^T - I| = {worst:e} > 1e-6)"));
        }
        Ok(())
    }

    /// Check this calibration against the image the caller passed with it.
    pub fn check_image(&self, name: &str, width: usize, height: usize) -> Result<()> {
        if (width, height) != (self.width, self.height) {
            return Err(Error::BadInput {
                what: format!("{name} camera"),
                message: format!("image is {width}x{height} but its calibration is for {}x{}", self.width, self.height),
            });
        }
        Ok(())
    }
}
