//! Per-step reference points of the unified-view queries in each camera (docs/model.md §3), on the CPU
//! in f64 in the same order of operations as the authors' numpy and OpenCV calls
//! (`transformer_utils.project_grid_image`), so validity and the truncated pixel agree exactly.

use crate::camera::Camera;

/// The unified-view grid in the world frame (metres).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GridConfig {
    /// Queries per side [x, y].
    pub grid: [usize; 2],
    /// [x_min, y_min, z_min, x_max, y_max, z_max].
    pub pc_range: [f64; 6],
    /// [dx, dy, dz].
    pub voxel: [f64; 3],
    /// Number of z anchors per pillar.
    pub z_anchors: usize,
}

impl Default for GridConfig {
    fn default() -> Self {
        Self { grid: [20, 20], pc_range: [-0.5, -0.5, 0.3, 0.5, 0.5, 0.8], voxel: [0.05, 0.05, 0.1], z_anchors: 5 }
    }
}

/// numpy.linspace: start + i*step, the last value set to stop.
pub fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    if num == 1 {
        return vec![start];
    }
    let step = (stop - start) / (num - 1) as f64;
    let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
    if let Some(last) = v.last_mut() {
        *last = stop;
    }
    v
}

impl GridConfig {
    /// Pillar centres: x = linspace(x_min - dx/2, x_max + dx/2, nx), likewise y and z.
    pub fn axes(&self) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let r = &self.pc_range;
        let v = &self.voxel;
        (
            linspace(r[0] - v[0] / 2.0, r[3] + v[0] / 2.0, self.grid[0]),
            linspace(r[1] - v[1] / 2.0, r[4] + v[1] / 2.0, self.grid[1]),
            linspace(r[2] - v[2] / 2.0, r[5] + v[2] / 2.0, self.z_anchors),
        )
    }

    pub fn queries(&self) -> usize {
        self.grid[0] * self.grid[1]
    }
}

/// Reference points for all queries: `points[(q*L + l)*2 + {0: x, 1: y}]` in `[0, 1]` or -99,
/// level l = z*cams + cam; `valid[q*L + l]`; `valid_weight[q]` = valid count, at least 1.
#[derive(Debug, Clone, Default)]
pub struct ReferencePoints {
    pub points: Vec<f64>,
    pub valid: Vec<u8>,
    pub valid_weight: Vec<f32>,
    /// Per camera: how many (query, z) pairs it sees (0 = the camera sees none of the grid).
    pub seen_per_camera: Vec<usize>,
}

/// OpenCV's projectPoints round trip with zero distortion, as the authors apply it to a pixel
/// coordinate: ((u - c) / f) * f + c. At integers it can land one ulp below.
pub fn roundtrip(u: f64, c: f64, f: f64) -> f64 {
    ((u - c) / f) * f + c
}

/// OpenCV's undistortPoints of the image columns 0 and W (zero distortion), which multiplies by
/// the reciprocal: f * ((x - c) * (1 / f)) + c. The authors test the unrounded u against these.
pub fn undistort_bounds(cam: &Camera) -> (f64, f64) {
    let (fx, cx) = (cam.intrinsic[0][0], cam.intrinsic[0][2]);
    let undistort = |x: f64| fx * ((x - cx) * (1.0 / fx)) + cx;
    (undistort(0.0), undistort(cam.width as f64))
}

/// `p = K (E [x, y, z, 1])[:3]`, in the authors' order of operations.
pub fn homogeneous(cam: &Camera, x: f64, y: f64, z: f64) -> [f64; 3] {
    let e = &cam.extrinsic;
    let k = &cam.intrinsic;
    let pw = [x, y, z, 1.0];
    let mut pc = [0f64; 3];
    for (r, out) in pc.iter_mut().enumerate() {
        *out = e[r][0] * pw[0] + e[r][1] * pw[1] + e[r][2] * pw[2] + e[r][3] * pw[3];
    }
    let mut p = [0f64; 3];
    for (r, out) in p.iter_mut().enumerate() {
        *out = k[r][0] * pc[0] + k[r][1] * pc[1] + k[r][2] * pc[2];
    }
    p
}

/// The pixel (p0 / p2, p1 / p2) of `p`, and that after OpenCV's projectPoints round trip.
fn pixel(cam: &Camera, p: [f64; 3]) -> ((f64, f64), (f64, f64)) {
    let k = &cam.intrinsic;
    let (u, v) = (p[0] / p[2], p[1] / p[2]);
    ((u, v), (roundtrip(u, k[0][2], k[0][0]), roundtrip(v, k[1][2], k[1][1])))
}

/// Project one world point; `None` when it is behind the camera or outside the image.
/// Returns the truncated pixel divided by the image size.
pub fn project(cam: &Camera, x: f64, y: f64, z: f64) -> Option<(f64, f64)> {
    let p = homogeneous(cam, x, y, z);
    if !(p[2] > 0.0) {
        return None;
    }
    // The round trip decides the truncated pixel; the unrounded u (x only) is tested against
    // the undistorted image bounds, as the authors' project_grid_image does.
    let ((u, _), (u2, v2)) = pixel(cam, p);
    let (w, h) = (cam.width as f64, cam.height as f64);
    let (umin, umax) = undistort_bounds(cam);
    if !(umin < u && u < umax && u2 > 0.0 && u2 < w && v2 > 0.0 && v2 < h) {
        return None;
    }
    Some((u2.trunc() / w, v2.trunc() / h))
}

/// One camera's view of every grid point (query q, z anchor z), row-major over (q, z): the
/// depth p2, the pixel (u, v) and that pixel after the round trip (x, y pairs). The fixtures'
/// `expected.cam.<cam>.*`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Projections {
    pub depth: Vec<f64>,
    pub uv: Vec<f64>,
    pub uv_roundtrip: Vec<f64>,
}

pub fn projections(grid: &GridConfig, cam: &Camera) -> Projections {
    let (xs, ys, zs) = grid.axes();
    let mut out = Projections::default();
    for &x in &xs {
        for &y in &ys {
            for &z in &zs {
                let p = homogeneous(cam, x, y, z);
                let ((u, v), (u2, v2)) = pixel(cam, p);
                out.depth.push(p[2]);
                out.uv.extend([u, v]);
                out.uv_roundtrip.extend([u2, v2]);
            }
        }
    }
    out
}

pub const INVALID: f64 = -99.0;

pub fn reference_points(grid: &GridConfig, cams: &[&Camera]) -> ReferencePoints {
    let (xs, ys, zs) = grid.axes();
    let levels = zs.len() * cams.len();
    let q_n = grid.queries();
    let mut out = ReferencePoints {
        points: vec![INVALID; q_n * levels * 2],
        valid: vec![0; q_n * levels],
        valid_weight: vec![0.0; q_n],
        seen_per_camera: vec![0; cams.len()],
    };
    for (i, &x) in xs.iter().enumerate() {
        for (j, &y) in ys.iter().enumerate() {
            let q = i * grid.grid[1] + j;
            let mut count = 0usize;
            for (zi, &z) in zs.iter().enumerate() {
                for (ci, cam) in cams.iter().enumerate() {
                    let l = zi * cams.len() + ci;
                    if let Some((u, v)) = project(cam, x, y, z) {
                        out.points[(q * levels + l) * 2] = u;
                        out.points[(q * levels + l) * 2 + 1] = v;
                        out.valid[q * levels + l] = 1;
                        out.seen_per_camera[ci] += 1;
                        count += 1;
                    }
                }
            }
            out.valid_weight[q] = count.max(1) as f32;
        }
    }
    out
}
