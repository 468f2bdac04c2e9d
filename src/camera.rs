//! Camera calibration (SPEC §3), in f64. Passed every step: the gripper camera moves with the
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
    /// K = [[f,0,H/2],[0,f,H/2],[0,0,1]], f = H / (2 tan(fov/2)).
    pub fn from_calvin(view_matrix: &[f64; 16], fov_deg: f64, width: usize, height: usize) -> Self {
        let mut e = [[0f64; 4]; 4];
        for r in 0..4 {
            for c in 0..4 {
                // reshape(4,4) gives m[i][j] = v[4i + j]; .T swaps to v[4j + i].
                e[r][c] = view_matrix[4 * c + r];
            }
        }
        for c in 0..4 {
            e[1][c] = -e[1][c];
            e[2][c] = -e[2][c];
        }
        let h = height as f64;
        let f = h / (2.0 * (fov_deg.to_radians() / 2.0).tan());
        let k = [[f, 0.0, h / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]];
        Self { extrinsic: e, intrinsic: k, width, height }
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
        let k = &self.intrinsic;
        let det = k[0][0] * (k[1][1] * k[2][2] - k[1][2] * k[2][1]) - k[0][1] * (k[1][0] * k[2][2] - k[1][2] * k[2][0])
            + k[0][2] * (k[1][0] * k[2][1] - k[1][1] * k[2][0]);
        if det.abs() < 1e-12 || k[0][0] == 0.0 || k[1][1] == 0.0 {
            return bad(format!("intrinsic matrix is singular (det {det:e}, fx {}, fy {})", k[0][0], k[1][1]));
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
