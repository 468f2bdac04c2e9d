//! The occupancy decoder of the pre-training (the authors' `occ_head.py`): from the UVFormer's
//! unified view to a voxel grid of occupancy and colour over the workspace. Not part of a
//! control step; run on demand for pictures (`view`).

/// A predicted voxel grid `[4, Z, X, Y]` (PyTorch's `C x Z x H x W` with H along x, W along y):
/// channel 0 the occupancy logit (trained with a binary cross-entropy on logits, so occupied
/// where > 0), channels 1..=3 r, g, b (regressed toward the point colours / 255).
#[derive(Debug, Clone, PartialEq)]
pub struct Occupancy {
    pub data: Vec<f32>,
    pub z: usize,
    pub x: usize,
    pub y: usize,
    /// The world box the voxels tile: [x_min, y_min, z_min, x_max, y_max, z_max] (metres).
    pub range: [f64; 6],
}

impl Occupancy {
    pub const CHANNELS: usize = 4;

    /// Channel `c` of voxel (z, x, y).
    pub fn get(&self, c: usize, z: usize, x: usize, y: usize) -> f32 {
        self.data[((c * self.z + z) * self.x + x) * self.y + y]
    }

    pub fn occupied(&self, z: usize, x: usize, y: usize) -> bool {
        self.get(0, z, x, y) > 0.0
    }

    /// The predicted colour, clamped to [0, 1].
    pub fn colour(&self, z: usize, x: usize, y: usize) -> [f32; 3] {
        [1, 2, 3].map(|c| {
            let v = self.get(c, z, x, y);
            if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
    }

    /// Edge lengths of one voxel [dx, dy, dz] (metres).
    pub fn voxel_size(&self) -> [f64; 3] {
        let r = &self.range;
        [(r[3] - r[0]) / self.x as f64, (r[4] - r[1]) / self.y as f64, (r[5] - r[2]) / self.z as f64]
    }

    /// Centre of voxel (z, x, y) in world coordinates [x, y, z].
    pub fn voxel_centre(&self, z: usize, x: usize, y: usize) -> [f64; 3] {
        let d = self.voxel_size();
        let r = &self.range;
        [r[0] + (x as f64 + 0.5) * d[0], r[1] + (y as f64 + 0.5) * d[1], r[2] + (z as f64 + 0.5) * d[2]]
    }
}
