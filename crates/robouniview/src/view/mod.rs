//! "See what the policy sees": one picture of a control step's geometry. The unified view is
//! the workspace grid projected into each camera with that camera's calibration, so the first
//! question after mounting a camera is whether the grid lands where it should. The picture
//! answers it at a glance:
//!
//! * top row: each camera image with every grid point drawn where the calibration puts it
//!   (coloured by height, hollow where the policy does not use it), and a top-down map of the
//!   grid cells: which camera sees each cell at how many heights;
//! * bottom row: both cameras' positions, viewing directions and ground footprints over the
//!   workspace; and, when the weights hold the occupancy decoder, its prediction seen from above
//!   (highest occupied voxel, predicted colour, shaded by height) and obliquely.
//!
//! The validity drawn is the policy's own ([`reference_points`]), so the picture and the
//! policy cannot disagree. Output is an RGB8 [`Canvas`] of [`WIDTH`] x [`HEIGHT`] pixels; the
//! CLI encodes it as PNG. Panels and how to read them: the README, "See what the policy sees".

pub mod canvas;
pub mod font;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::model::occupancy::Occupancy;
use crate::model::reference_points::{project, reference_points, GridConfig};
use crate::preprocess::RgbImage;
pub use canvas::Canvas;
use canvas::{mix, shade, text_width, Rgb, BLACK, WHITE};

/// Size of the picture in pixels, whatever the cameras and whether or not occupancy is drawn.
pub const WIDTH: usize = 1620;
pub const HEIGHT: usize = 1140;

const PANEL: i64 = 540;
const HEADER: i64 = 56;
const BACKGROUND: Rgb = [24, 24, 28];
const PANEL_BG: Rgb = [36, 36, 42];
const TEXT: Rgb = [235, 235, 235];
const DIM: Rgb = [150, 150, 160];
const STATIC_COLOUR: Rgb = [255, 150, 40];
const GRIPPER_COLOUR: Rgb = [60, 200, 255];

/// One camera as the policy got it this step.
pub struct ViewCamera<'a> {
    /// "static" or "gripper" (the policy's camera order).
    pub role: &'a str,
    pub camera: &'a Camera,
    pub image: RgbImage<'a>,
}

/// What to draw.
pub struct ViewInput<'a> {
    /// First header line (episode, step, weights).
    pub title: &'a str,
    pub grid: &'a GridConfig,
    /// Static then gripper, as the policy orders them.
    pub cameras: [ViewCamera<'a>; 2],
    /// The occupancy decoder's prediction for this step, when it ran.
    pub occupancy: Option<&'a Occupancy>,
    /// Shown in the occupancy panels when `occupancy` is None (why it did not run).
    pub occupancy_note: &'a str,
}

/// How one camera sees the grid (the policy's validity).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCoverage {
    /// (pillar, height) points the camera sees, of `points`.
    pub seen: usize,
    pub points: usize,
    /// Points in front of the camera but outside its image, and behind it.
    pub outside: usize,
    pub behind: usize,
    /// Per pillar (q = i * Y + j): heights seen, 0..=z_anchors.
    pub heights_per_cell: Vec<u8>,
}

/// Grid coverage of each camera, in the order given.
pub fn coverage(grid: &GridConfig, cams: &[&Camera]) -> Vec<CameraCoverage> {
    let rp = reference_points(grid, cams);
    let (xs, ys, zs) = grid.axes();
    let levels = zs.len() * cams.len();
    cams.iter()
        .enumerate()
        .map(|(ci, cam)| {
            let mut c = CameraCoverage {
                seen: rp.seen_per_camera[ci],
                points: grid.queries() * zs.len(),
                outside: 0,
                behind: 0,
                heights_per_cell: vec![0; grid.queries()],
            };
            for (i, &x) in xs.iter().enumerate() {
                for (j, &y) in ys.iter().enumerate() {
                    let q = i * ys.len() + j;
                    for (zi, &z) in zs.iter().enumerate() {
                        if rp.valid[q * levels + zi * cams.len() + ci] == 1 {
                            c.heights_per_cell[q] += 1;
                        } else if pixel(cam, [x, y, z]).is_some() {
                            c.outside += 1;
                        } else {
                            c.behind += 1;
                        }
                    }
                }
            }
            c
        })
        .collect()
}

/// Draw the whole picture.
pub fn render(v: &ViewInput) -> Result<Canvas> {
    for vc in &v.cameras {
        vc.camera.validate(vc.role)?;
        vc.camera.check_image(vc.role, vc.image.width, vc.image.height)?;
        if vc.image.data.len() != vc.image.width * vc.image.height * 3 {
            return Err(Error::BadInput { what: format!("{} camera image", vc.role), message: "buffer is not width * height * 3".into() });
        }
    }
    let g = v.grid;
    if g.grid.contains(&0) || g.z_anchors == 0 || g.pc_range.iter().chain(&g.voxel).any(|x| !x.is_finite()) {
        return Err(Error::BadInput { what: "workspace grid".into(), message: format!("{g:?} is empty or not finite") });
    }
    let cams = [v.cameras[0].camera, v.cameras[1].camera];
    let cover = coverage(g, &cams);
    let mut c = Canvas::new(WIDTH, HEIGHT, BACKGROUND);
    c.text(12, 10, v.title, 2, TEXT);
    let r = &g.pc_range;
    let sub = format!(
        "workspace grid {} x {} pillars x {} heights: x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2} m (world frame)",
        g.grid[0], g.grid[1], g.z_anchors, r[0], r[3], r[1], r[4], r[2], r[5]
    );
    c.text(12, 32, &sub, 2, DIM);
    let colours = [STATIC_COLOUR, GRIPPER_COLOUR];
    for (k, vc) in v.cameras.iter().enumerate() {
        camera_panel(&mut c, k as i64 * PANEL, HEADER, g, vc, &cover[k], colours[k]);
    }
    grid_map_panel(&mut c, 2 * PANEL, HEADER, g, &v.cameras, &cover);
    overview_panel(&mut c, 0, HEADER + PANEL, g, &v.cameras);
    match v.occupancy {
        Some(o) => {
            occupancy_top_panel(&mut c, PANEL, HEADER + PANEL, o);
            occupancy_oblique_panel(&mut c, 2 * PANEL, HEADER + PANEL, o);
        }
        None => {
            for (k, title) in [(1, "predicted occupancy, from above"), (2, "predicted occupancy, oblique")] {
                let (x, y) = (k * PANEL, HEADER + PANEL);
                panel_frame(&mut c, x, y, title);
                wrap_text(&mut c, x + 24, y + 240, PANEL - 48, v.occupancy_note, DIM);
            }
        }
    }
    Ok(c)
}

// ---------------------------------------------------------------------------------------------
// Geometry

type V3 = [f64; 3];

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// World -> camera (OpenCV axes: x right, y down, z forward).
fn to_camera(cam: &Camera, p: V3) -> V3 {
    let e = &cam.extrinsic;
    [0, 1, 2].map(|r| e[r][0] * p[0] + e[r][1] * p[1] + e[r][2] * p[2] + e[r][3])
}

/// Unrounded pixel of a camera-frame point in front of the camera.
fn camera_to_pixel(cam: &Camera, pc: V3) -> Option<(f64, f64)> {
    let k = &cam.intrinsic;
    let p = [0, 1, 2].map(|r| k[r][0] * pc[0] + k[r][1] * pc[1] + k[r][2] * pc[2]);
    (p[2] > 0.0).then(|| (p[0] / p[2], p[1] / p[2]))
}

/// Unrounded pixel of a world point, None when it is behind the camera.
fn pixel(cam: &Camera, p: V3) -> Option<(f64, f64)> {
    camera_to_pixel(cam, to_camera(cam, p))
}

/// Camera centre in the world: -R^T t.
pub fn camera_centre(cam: &Camera) -> V3 {
    let e = &cam.extrinsic;
    [0, 1, 2].map(|c| -(e[0][c] * e[0][3] + e[1][c] * e[1][3] + e[2][c] * e[2][3]))
}

/// Optical axis in the world (the third row of R).
pub fn camera_forward(cam: &Camera) -> V3 {
    let e = &cam.extrinsic;
    [e[2][0], e[2][1], e[2][2]]
}

/// World direction of the ray through pixel (u, v): R^T K^-1 [u, v, 1].
fn pixel_ray(cam: &Camera, u: f64, v: f64) -> V3 {
    let k = &cam.intrinsic;
    // K is upper triangular in every calibration the policy accepts; solve it as such.
    let y = (v - k[1][2]) / k[1][1];
    let x = (u - k[0][2] - k[0][1] * y) / k[0][0];
    let c = [x, y, 1.0];
    let e = &cam.extrinsic;
    [0, 1, 2].map(|j| e[0][j] * c[0] + e[1][j] * c[1] + e[2][j] * c[2])
}

/// Where the ray from `o` along `d` meets the plane z = `z`, if ahead and within `max` metres.
fn hit_plane(o: V3, d: V3, z: f64, max: f64) -> Option<V3> {
    if d[2].abs() < 1e-9 {
        return None;
    }
    let t = (z - o[2]) / d[2];
    let n = dot(d, d).sqrt();
    (t > 0.0 && t * n <= max).then(|| [o[0] + t * d[0], o[1] + t * d[1], z])
}

/// The 12 edges of the workspace box.
fn box_edges(r: &[f64; 6]) -> Vec<(V3, V3)> {
    let corner = |i: usize| [r[if i & 1 == 0 { 0 } else { 3 }], r[if i & 2 == 0 { 1 } else { 4 }], r[if i & 4 == 0 { 2 } else { 5 }]];
    let mut v = Vec::new();
    for i in 0..8usize {
        for bit in [1, 2, 4] {
            if i & bit == 0 {
                v.push((corner(i), corner(i | bit)));
            }
        }
    }
    v
}

/// A world segment clipped to the part in front of the camera (depth >= 1 cm), in pixels.
fn project_segment(cam: &Camera, a: V3, b: V3) -> Option<((f64, f64), (f64, f64))> {
    const NEAR: f64 = 0.01;
    let (mut ca, mut cb) = (to_camera(cam, a), to_camera(cam, b));
    if ca[2] < NEAR && cb[2] < NEAR {
        return None;
    }
    let cut = |p: V3, q: V3| {
        let t = (NEAR - p[2]) / (q[2] - p[2]);
        [0, 1, 2].map(|k| p[k] + t * (q[k] - p[k]))
    };
    if ca[2] < NEAR {
        ca = cut(ca, cb);
    } else if cb[2] < NEAR {
        cb = cut(cb, ca);
    }
    Some((camera_to_pixel(cam, ca)?, camera_to_pixel(cam, cb)?))
}

/// Colour of a height in [z_lo, z_hi]: a viridis-like ramp, dark blue (low) to yellow (high).
fn height_colour(z: f64, z_lo: f64, z_hi: f64) -> Rgb {
    const STOPS: [Rgb; 5] = [[72, 40, 140], [49, 104, 142], [33, 160, 135], [110, 206, 88], [253, 231, 37]];
    let t = if z_hi > z_lo { ((z - z_lo) / (z_hi - z_lo)).clamp(0.0, 1.0) } else { 0.5 };
    let s = t * (STOPS.len() - 1) as f64;
    let i = (s.floor() as usize).min(STOPS.len() - 2);
    mix(STOPS[i], STOPS[i + 1], s - i as f64)
}

// ---------------------------------------------------------------------------------------------
// Panels

fn panel_frame(c: &mut Canvas, x: i64, y: i64, title: &str) {
    c.fill_rect(x + 4, y + 4, PANEL - 8, PANEL - 8, PANEL_BG);
    c.text(x + 14, y + 12, title, 2, TEXT);
}

/// Text wrapped at spaces into lines of at most `width` pixels (scale 2).
fn wrap_text(c: &mut Canvas, x: i64, y: i64, width: i64, s: &str, colour: Rgb) -> i64 {
    let mut line = String::new();
    let mut yy = y;
    for word in s.split_whitespace() {
        let candidate = if line.is_empty() { word.to_string() } else { format!("{line} {word}") };
        if text_width(&candidate, 2) > width && !line.is_empty() {
            c.text(x, yy, &line, 2, colour);
            yy += 20;
            line = word.to_string();
        } else {
            line = candidate;
        }
    }
    if !line.is_empty() {
        c.text(x, yy, &line, 2, colour);
        yy += 20;
    }
    yy
}

fn camera_panel(c: &mut Canvas, x0: i64, y0: i64, g: &GridConfig, vc: &ViewCamera, cov: &CameraCoverage, colour: Rgb) {
    let cam = vc.camera;
    panel_frame(c, x0, y0, &format!("{} camera, {} x {}", vc.role, cam.width, cam.height));
    c.fill_rect(x0 + 14, y0 + 30, 20, 4, colour);
    let pct = 100.0 * cov.seen as f64 / cov.points.max(1) as f64;
    c.text(x0 + 14, y0 + 38, &format!("sees {} of {} grid points ({pct:.0}%)", cov.seen, cov.points), 2, TEXT);
    let detail = format!("not seen: {} outside the image, {} behind the camera", cov.outside, cov.behind);
    c.text(x0 + 14, y0 + 58, &detail, 1, DIM);
    // The image fitted into a square of side D, inside a margin of D/6 where grid points that
    // miss the image still show (hollow): a calibration that is off shows as a shifted grid.
    let d = 300i64;
    let m = d / 6;
    let (bx, by) = (x0 + (PANEL - d - 2 * m) / 2, y0 + 72);
    c.fill_rect(bx, by, d + 2 * m, d + 2 * m, [52, 52, 60]);
    let (w, h) = (cam.width as f64, cam.height as f64);
    let s = d as f64 / w.max(h);
    let (ix, iy) = (bx as f64 + m as f64 + (d as f64 - w * s) / 2.0, by as f64 + m as f64 + (d as f64 - h * s) / 2.0);
    c.image(
        ix.round() as i64,
        iy.round() as i64,
        (w * s).round() as i64,
        (h * s).round() as i64,
        vc.image.width,
        vc.image.height,
        vc.image.data,
    );
    c.rect(ix.round() as i64 - 1, iy.round() as i64 - 1, (w * s).round() as i64 + 2, (h * s).round() as i64 + 2, WHITE);
    c.set_clip(bx, by, d + 2 * m, d + 2 * m);
    let to_px = |(u, v): (f64, f64)| (ix + u * s, iy + v * s);
    // Workspace box edges and the world axes at the grid's centre bottom.
    for (a, b) in box_edges(&g.pc_range) {
        if let Some((pa, pb)) = project_segment(cam, a, b) {
            c.dashed_line(to_px(pa), to_px(pb), 1.0, 6.0, 4.0, [220, 220, 220]);
        }
    }
    let r = &g.pc_range;
    let o = [(r[0] + r[3]) / 2.0, (r[1] + r[4]) / 2.0, r[2]];
    let len = 0.25 * (r[3] - r[0]).max(r[4] - r[1]);
    for (k, (name, col)) in [("x", [255, 70, 70]), ("y", [70, 230, 70]), ("z", [90, 140, 255])].into_iter().enumerate() {
        let mut tip = o;
        tip[k] += len;
        if let Some((pa, pb)) = project_segment(cam, o, tip) {
            let (a, b) = (to_px(pa), to_px(pb));
            c.line(a, b, 2.5, col);
            c.text_outlined(b.0 as i64 + 3, b.1 as i64 - 3, name, 2, col, BLACK);
        }
    }
    // Grid points: low heights first, so the top of each pillar stays visible.
    let (xs, ys, zs) = g.axes();
    let (z_lo, z_hi) = (zs[0], zs[zs.len() - 1]);
    for &z in &zs {
        let col = height_colour(z, z_lo, z_hi);
        for &x in &xs {
            for &y in &ys {
                let Some(p) = pixel(cam, [x, y, z]) else { continue };
                let (px, py) = to_px(p);
                if project(cam, x, y, z).is_some() {
                    c.disk(px, py, 3.2, BLACK);
                    c.disk(px, py, 2.3, col);
                } else {
                    c.ring(px, py, 3.2, 1.3, col);
                }
            }
        }
    }
    c.reset_clip();
    // Legend: the height ramp at the grid's heights.
    let ly = by + d + 2 * m + 12;
    let mut lx = x0 + 14 + c.text(x0 + 14, ly, "height z (m):", 2, TEXT) + 10;
    for &z in &zs {
        c.disk(lx as f64 + 5.0, ly as f64 + 7.0, 6.0, height_colour(z, z_lo, z_hi));
        lx += 14 + c.text(lx + 14, ly, &format!("{z:.2}"), 2, TEXT) + 8;
    }
    let ly = ly + 22;
    let mut lx = x0 + 14;
    c.disk(lx as f64 + 6.0, ly as f64 + 7.0, 4.2, BLACK);
    c.disk(lx as f64 + 6.0, ly as f64 + 7.0, 3.2, TEXT);
    lx += 16 + c.text(lx + 16, ly, "seen", 2, TEXT) + 24;
    c.ring(lx as f64 + 6.0, ly as f64 + 7.0, 4.5, 1.4, TEXT);
    lx += 16 + c.text(lx + 16, ly, "not seen", 2, TEXT) + 24;
    c.dashed_line((lx as f64, ly as f64 + 7.0), (lx as f64 + 26.0, ly as f64 + 7.0), 1.0, 6.0, 4.0, [220, 220, 220]);
    c.text(lx + 34, ly, "workspace box", 2, TEXT);
}

/// A square map of the world's x-y plane: metres -> pixels, y up.
struct MapFrame {
    px: f64,
    py: f64,
    size: f64,
    x_min: f64,
    y_min: f64,
    span: f64,
}

impl MapFrame {
    /// The square of `size` pixels at (px, py) showing [x_lo, x_hi] x [y_lo, y_hi], padded.
    fn new(px: i64, py: i64, size: i64, x_lo: f64, x_hi: f64, y_lo: f64, y_hi: f64) -> Self {
        let span = (x_hi - x_lo).max(y_hi - y_lo).max(1e-6);
        let (cx, cy) = ((x_lo + x_hi) / 2.0, (y_lo + y_hi) / 2.0);
        Self { px: px as f64, py: py as f64, size: size as f64, x_min: cx - span / 2.0, y_min: cy - span / 2.0, span }
    }

    fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let s = self.size / self.span;
        (self.px + (x - self.x_min) * s, self.py + self.size - (y - self.y_min) * s)
    }

    fn metres(&self, pixels: f64) -> f64 {
        pixels * self.span / self.size
    }

    fn contains(&self, x: f64, y: f64) -> bool {
        let (a, b) = self.to_px(x, y);
        a >= self.px && a <= self.px + self.size && b >= self.py && b <= self.py + self.size
    }

    /// Frame, ticks every nice step, tick labels in metres, axis names.
    fn axes(&self, c: &mut Canvas) {
        let (px, py, sz) = (self.px as i64, self.py as i64, self.size as i64);
        c.rect(px - 1, py - 1, sz + 2, sz + 2, DIM);
        let step = nice_step(self.span / 5.0);
        let first = |lo: f64| (lo / step).ceil() as i64;
        for k in first(self.x_min)..=((self.x_min + self.span) / step).floor() as i64 {
            let v = k as f64 * step;
            let (x, _) = self.to_px(v, self.y_min);
            c.fill_rect(x as i64, py + sz, 1, 6, DIM);
            let label = tick_label(v, step);
            c.text(x as i64 - text_width(&label, 1) / 2, py + sz + 9, &label, 1, TEXT);
        }
        for k in first(self.y_min)..=((self.y_min + self.span) / step).floor() as i64 {
            let v = k as f64 * step;
            let (_, y) = self.to_px(self.x_min, v);
            c.fill_rect(px - 6, y as i64, 6, 1, DIM);
            let label = tick_label(v, step);
            c.text(px - 9 - text_width(&label, 1), y as i64 - 3, &label, 1, TEXT);
        }
        c.text(px + sz - text_width("x (m)", 1), py + sz + 20, "x (m)", 1, TEXT);
        c.text(px - 40, py - 12, "y (m)", 1, TEXT);
    }
}

/// 1, 2, 2.5 or 5 times a power of ten, near `rough`.
fn nice_step(rough: f64) -> f64 {
    let p = 10f64.powf(rough.max(1e-9).log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0].into_iter().map(|m| m * p).find(|s| *s >= rough * 0.8).unwrap_or(10.0 * p)
}

fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else if step >= 0.1 && (step * 10.0).fract().abs() < 1e-9 {
        1
    } else {
        2
    };
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

/// A camera's marker on a map: its position (or an arrow at the map's edge towards it) and its
/// viewing direction.
fn camera_marker(c: &mut Canvas, f: &MapFrame, cam: &Camera, role: &str, colour: Rgb) {
    let p = camera_centre(cam);
    let fw = camera_forward(cam);
    if f.contains(p[0], p[1]) {
        let (x, y) = f.to_px(p[0], p[1]);
        let horiz = (fw[0] * fw[0] + fw[1] * fw[1]).sqrt();
        // The arrow's length shows how much of the view is horizontal; a ring means "looks down".
        let len = 60.0 * horiz;
        let tip = (x + fw[0] * 60.0, y - fw[1] * 60.0);
        c.line((x, y), tip, 3.0, colour);
        if horiz > 0.05 {
            arrow_head(c, (x, y), tip, colour);
        }
        c.disk(x, y, 7.0, BLACK);
        c.disk(x, y, 5.5, colour);
        if fw[2] < -0.5 && len < 40.0 {
            c.ring(x, y, 11.0, 2.0, colour);
        }
        let lx = if x + 12.0 + text_width(role, 1) as f64 > f.px + f.size { x as i64 - 12 - text_width(role, 1) } else { x as i64 + 12 };
        c.text_outlined(lx, y as i64 + 8, role, 1, colour, BLACK);
    } else {
        // Clip the segment from the map's centre towards the camera at the frame.
        let centre = (f.x_min + f.span / 2.0, f.y_min + f.span / 2.0);
        let (dx, dy) = (p[0] - centre.0, p[1] - centre.1);
        let t = (f.span / 2.0 - f.metres(14.0)) / dx.abs().max(dy.abs()).max(1e-9);
        let edge = f.to_px(centre.0 + dx * t, centre.1 + dy * t);
        let back = f.to_px(centre.0 + dx * t * 0.82, centre.1 + dy * t * 0.82);
        c.line(back, edge, 3.0, colour);
        arrow_head(c, back, edge, colour);
        let label = format!("to {role}");
        let lx = (back.0 as i64 - text_width(&label, 1) / 2).clamp(f.px as i64 + 2, (f.px + f.size) as i64 - text_width(&label, 1) - 2);
        c.text_outlined(lx, back.1 as i64 + 10, &label, 1, colour, BLACK);
    }
}

fn arrow_head(c: &mut Canvas, from: (f64, f64), tip: (f64, f64), colour: Rgb) {
    let (dx, dy) = (tip.0 - from.0, tip.1 - from.1);
    let n = (dx * dx + dy * dy).sqrt().max(1e-9);
    let (ux, uy) = (dx / n, dy / n);
    let (l, w) = (11.0, 6.0);
    c.fill_polygon(&[tip, (tip.0 - ux * l - uy * w, tip.1 - uy * l + ux * w), (tip.0 - ux * l + uy * w, tip.1 - uy * l - ux * w)], colour);
}

fn grid_map_panel(c: &mut Canvas, x0: i64, y0: i64, g: &GridConfig, cams: &[ViewCamera; 2], cov: &[CameraCoverage]) {
    panel_frame(c, x0, y0, "grid cells from above");
    c.text(x0 + 14, y0 + 34, "each cell: left half static, right half gripper;", 1, DIM);
    c.text(x0 + 14, y0 + 44, "brighter = seen at more heights (the digit: how many)", 1, DIM);
    let (xs, ys, zs) = g.axes();
    let (dx, dy) = (cell_step(&xs, g.voxel[0]), cell_step(&ys, g.voxel[1]));
    let (x_lo, x_hi) = (xs[0] - dx / 2.0, xs[xs.len() - 1] + dx / 2.0);
    let (y_lo, y_hi) = (ys[0] - dy / 2.0, ys[ys.len() - 1] + dy / 2.0);
    let pad = 0.06 * (x_hi - x_lo).max(y_hi - y_lo);
    let f = MapFrame::new(x0 + 74, y0 + 66, 400, x_lo - pad, x_hi + pad, y_lo - pad, y_hi + pad);
    c.fill_rect(f.px as i64, f.py as i64, f.size as i64, f.size as i64, [28, 28, 32]);
    let nz = zs.len() as f64;
    for (i, &x) in xs.iter().enumerate() {
        for (j, &y) in ys.iter().enumerate() {
            let q = i * ys.len() + j;
            let (ax, ay) = f.to_px(x - dx / 2.0, y + dy / 2.0);
            let (bx, by) = f.to_px(x + dx / 2.0, y - dy / 2.0);
            let (ax, ay, bx, by) = (ax.round() as i64, ay.round() as i64, bx.round() as i64, by.round() as i64);
            let mid = (ax + bx) / 2;
            for (k, (lx, rx)) in [(ax, mid), (mid, bx)].into_iter().enumerate() {
                let n = cov[k].heights_per_cell[q];
                let base = [STATIC_COLOUR, GRIPPER_COLOUR][k];
                let col = if n == 0 { [40, 40, 46] } else { shade(base, 0.3 + 0.7 * n as f64 / nz) };
                c.fill_rect(lx, ay, rx - lx, by - ay, col);
                if n > 0 && rx - lx >= 7 && by - ay >= 9 {
                    let digit = n.to_string();
                    let tc = if n as f64 / nz > 0.5 { BLACK } else { TEXT };
                    c.text(lx + (rx - lx - 5) / 2, ay + (by - ay - 7) / 2, &digit, 1, tc);
                }
            }
            c.rect(ax, ay, bx - ax + 1, by - ay + 1, [20, 20, 24]);
        }
    }
    let (ox, oy) = f.to_px(0.0, 0.0);
    c.ring(ox, oy, 4.0, 1.5, WHITE);
    f.axes(c);
    c.set_clip(f.px as i64, f.py as i64, f.size as i64, f.size as i64);
    for (k, vc) in cams.iter().enumerate() {
        camera_marker(c, &f, vc.camera, vc.role, [STATIC_COLOUR, GRIPPER_COLOUR][k]);
    }
    c.reset_clip();
    // Labels outside the clip (the markers' own labels were clipped away above).
    for (k, vc) in cams.iter().enumerate() {
        let p = camera_centre(vc.camera);
        let col = [STATIC_COLOUR, GRIPPER_COLOUR][k];
        let row = y0 + 496 + 14 * k as i64;
        c.fill_rect(x0 + 14, row + 3, 14, 4, col);
        let s = format!("{}: at ({:.2}, {:.2}, {:.2}) m, sees {} cells", vc.role, p[0], p[1], p[2], cells_seen(&cov[k]));
        c.text(x0 + 34, row, &s, 1, TEXT);
    }
}

fn cells_seen(c: &CameraCoverage) -> usize {
    c.heights_per_cell.iter().filter(|&&n| n > 0).count()
}

/// Spacing of the pillar centres (the voxel size when there is one pillar).
fn cell_step(axis: &[f64], voxel: f64) -> f64 {
    if axis.len() > 1 {
        (axis[axis.len() - 1] - axis[0]) / (axis.len() - 1) as f64
    } else {
        voxel
    }
}

fn overview_panel(c: &mut Canvas, x0: i64, y0: i64, g: &GridConfig, cams: &[ViewCamera; 2]) {
    panel_frame(c, x0, y0, "cameras over the workspace, from above");
    c.text(x0 + 14, y0 + 34, "filled: what each camera's image covers on the plane z = grid bottom", 1, DIM);
    c.text(x0 + 14, y0 + 44, "arrow: viewing direction; grey square: the workspace grid", 1, DIM);
    let r = &g.pc_range;
    let z0 = r[2];
    let mut pts: Vec<(f64, f64)> = vec![(r[0], r[1]), (r[3], r[4])];
    // Footprints: each image border ray meets the plane, or (looking above it) is cut at a
    // horizon past the workspace, so a camera that sees the horizon still shows what it covers.
    let diagonal = ((r[3] - r[0]).powi(2) + (r[4] - r[1]).powi(2)).sqrt();
    let centre = [(r[0] + r[3]) / 2.0, (r[1] + r[4]) / 2.0, z0];
    let mut footprints: Vec<(Vec<V3>, Option<f64>)> = Vec::new();
    for vc in cams {
        let cam = vc.camera;
        let o = camera_centre(cam);
        let to_centre = [centre[0] - o[0], centre[1] - o[1], centre[2] - o[2]];
        let horizon = dot(to_centre, to_centre).sqrt() + 2.0 * diagonal;
        pts.push((o[0], o[1]));
        let (w, h) = (cam.width as f64, cam.height as f64);
        let n = 16;
        let border = (0..4 * n).map(|k| {
            let t = (k % n) as f64 / n as f64;
            match k / n {
                0 => (t * w, 0.0),
                1 => (w, t * h),
                2 => (w - t * w, h),
                _ => (0.0, h - t * h),
            }
        });
        let mut cut = false;
        let poly: Vec<V3> = border
            .map(|(u, v)| {
                let d = pixel_ray(cam, u, v);
                hit_plane(o, d, z0, horizon).unwrap_or_else(|| {
                    cut = true;
                    let dn = dot(d, d).sqrt().max(1e-12);
                    [o[0] + d[0] / dn * horizon, o[1] + d[1] / dn * horizon, z0]
                })
            })
            .collect();
        pts.extend(poly.iter().map(|p| (p[0], p[1])));
        footprints.push((poly, cut.then_some(horizon)));
    }
    let (x_lo, x_hi) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y_lo, y_hi) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let pad = 0.08 * (x_hi - x_lo).max(y_hi - y_lo);
    let f = MapFrame::new(x0 + 74, y0 + 66, 400, x_lo - pad, x_hi + pad, y_lo - pad, y_hi + pad);
    c.fill_rect(f.px as i64, f.py as i64, f.size as i64, f.size as i64, [28, 28, 32]);
    c.set_clip(f.px as i64, f.py as i64, f.size as i64, f.size as i64);
    let (a, b) = (f.to_px(r[0], r[1]), f.to_px(r[3], r[4]));
    c.fill_rect(a.0 as i64, b.1 as i64, (b.0 - a.0).max(1.0) as i64, (a.1 - b.1).max(1.0) as i64, [90, 90, 100]);
    let colours = [STATIC_COLOUR, GRIPPER_COLOUR];
    for (k, vc) in cams.iter().enumerate() {
        let (poly, _) = &footprints[k];
        let px: Vec<(f64, f64)> = poly.iter().map(|p| f.to_px(p[0], p[1])).collect();
        c.blend_polygon(&px, colours[k], 0.28);
        for i in 0..px.len() {
            c.line(px[i], px[(i + 1) % px.len()], 1.5, colours[k]);
        }
        let o = camera_centre(vc.camera);
        let op = f.to_px(o[0], o[1]);
        let n = px.len() / 4;
        for p in [px[0], px[n], px[2 * n], px[3 * n]] {
            c.dashed_line(op, p, 1.0, 4.0, 4.0, shade(colours[k], 0.7));
        }
    }
    for (k, vc) in cams.iter().enumerate() {
        camera_marker(c, &f, vc.camera, vc.role, colours[k]);
    }
    c.reset_clip();
    f.axes(c);
    for (k, vc) in cams.iter().enumerate() {
        let p = camera_centre(vc.camera);
        let fw = camera_forward(vc.camera);
        let row = y0 + 496 + 14 * k as i64;
        c.fill_rect(x0 + 14, row + 3, 14, 4, colours[k]);
        let pitch = (-fw[2]).clamp(-1.0, 1.0).asin().to_degrees();
        let s = format!("{}: at ({:.2}, {:.2}, {:.2}) m, looks {pitch:.0} deg down", vc.role, p[0], p[1], p[2]);
        c.text(x0 + 34, row, &s, 1, TEXT);
        if let Some(h) = footprints[k].1 {
            c.text(x0 + 34 + text_width(&s, 1) + 6, row, &format!("(view cut at {h:.1} m)"), 1, DIM);
        }
    }
}

fn occupancy_top_panel(c: &mut Canvas, x0: i64, y0: i64, o: &Occupancy) {
    panel_frame(c, x0, y0, "predicted occupancy, from above");
    c.text(x0 + 14, y0 + 34, "each column: its highest occupied voxel (logit > 0) in the", 1, DIM);
    c.text(x0 + 14, y0 + 44, "predicted colour, darker = lower; checkered: nothing occupied", 1, DIM);
    let r = &o.range;
    let f = MapFrame::new(x0 + 74, y0 + 66, 400, r[0], r[3], r[1], r[4]);
    // Empty columns: a faint checkerboard, told apart from voxels predicted black.
    for yy in 0..f.size as i64 {
        for xx in 0..f.size as i64 {
            let col = if (xx / 8 + yy / 8) % 2 == 0 { [34, 34, 40] } else { [44, 44, 52] };
            c.put(f.px as i64 + xx, f.py as i64 + yy, col);
        }
    }
    let d = o.voxel_size();
    let mut occupied = 0usize;
    for x in 0..o.x {
        for y in 0..o.y {
            let Some(z) = (0..o.z).rev().find(|&z| o.occupied(z, x, y)) else { continue };
            occupied += 1;
            let rgb = o.colour(z, x, y).map(|v| (v * 255.0).round() as u8);
            let col = shade(rgb, 0.3 + 0.7 * (z as f64 + 1.0) / o.z as f64);
            let p = o.voxel_centre(z, x, y);
            let (ax, ay) = f.to_px(p[0] - d[0] / 2.0, p[1] + d[1] / 2.0);
            let (bx, by) = f.to_px(p[0] + d[0] / 2.0, p[1] - d[1] / 2.0);
            let (ax, ay) = (ax.round() as i64, ay.round() as i64);
            c.fill_rect(ax, ay, (bx.round() as i64 - ax).max(1), (by.round() as i64 - ay).max(1), col);
        }
    }
    f.axes(c);
    let total = o.x * o.y;
    let s = format!("{} x {} x {} voxels of {:.4} m; {occupied} of {total} columns occupied", o.x, o.y, o.z, d[0]);
    c.text(x0 + 14, y0 + 496, &s, 1, TEXT);
    let mut lx = x0 + 14 + c.text(x0 + 14, y0 + 512, "height: low", 1, TEXT) + 6;
    for k in 0..10 {
        c.fill_rect(lx + k * 8, y0 + 511, 8, 9, shade([220, 220, 220], 0.3 + 0.07 * (k + 1) as f64));
    }
    lx += 86;
    c.text(lx, y0 + 512, &format!("high ({:.2}..{:.2} m)", r[2], r[5]), 1, TEXT);
}

fn occupancy_oblique_panel(c: &mut Canvas, x0: i64, y0: i64, o: &Occupancy) {
    panel_frame(c, x0, y0, "predicted occupancy, oblique");
    c.text(x0 + 14, y0 + 34, "occupied voxels in their predicted colour, seen from the", 1, DIM);
    c.text(x0 + 14, y0 + 44, "-x, -y side, 30 deg above; brighter = higher", 1, DIM);
    let r = &o.range;
    // Orthographic view: azimuth 40 deg from the x axis, elevation 30 deg.
    let (az, el) = (40f64.to_radians(), 30f64.to_radians());
    let right = [az.cos(), -az.sin(), 0.0];
    let toward_h = [-az.sin(), -az.cos(), 0.0];
    let toward = [toward_h[0] * el.cos(), toward_h[1] * el.cos(), el.sin()];
    let up = [-toward_h[0] * el.sin(), -toward_h[1] * el.sin(), el.cos()];
    let centre = [(r[0] + r[3]) / 2.0, (r[1] + r[4]) / 2.0, (r[2] + r[5]) / 2.0];
    let corners: Vec<V3> = box_edges(r).into_iter().flat_map(|(a, b)| [a, b]).collect();
    let extent = corners
        .iter()
        .map(|p| {
            let q = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
            dot(q, right).abs().max(dot(q, up).abs())
        })
        .fold(1e-6, f64::max);
    let (cx, cy, half) = ((x0 + PANEL / 2) as f64, (y0 + 66 + 210) as f64, 175.0);
    let s = half / extent;
    let screen = |p: V3| {
        let q = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
        (cx + dot(q, right) * s, cy - dot(q, up) * s, dot(q, toward))
    };
    c.set_clip(x0 + 8, y0 + 60, PANEL - 16, 430);
    // Back edges of the box first (dim), then the voxels far to near, then the front edges.
    let edges = box_edges(r);
    let depth_of = |(a, b): &(V3, V3)| screen(*a).2 + screen(*b).2;
    let mid_depth = depth_of(&(centre, centre));
    for e in edges.iter().filter(|e| depth_of(e) < mid_depth) {
        let (a, b) = (screen(e.0), screen(e.1));
        c.dashed_line((a.0, a.1), (b.0, b.1), 1.0, 5.0, 4.0, DIM);
    }
    let d = o.voxel_size();
    let mut voxels: Vec<(f64, f64, f64, Rgb)> = Vec::new();
    for z in 0..o.z {
        for x in 0..o.x {
            for y in 0..o.y {
                if !o.occupied(z, x, y) {
                    continue;
                }
                let p = screen(o.voxel_centre(z, x, y));
                let rgb = o.colour(z, x, y).map(|v| (v * 255.0).round() as u8);
                voxels.push((p.2, p.0, p.1, shade(rgb, 0.45 + 0.55 * (z as f64 + 1.0) / o.z as f64)));
            }
        }
    }
    voxels.sort_by(|a, b| a.0.total_cmp(&b.0));
    let side = (d[0].max(d[1]) * s * 1.25).max(1.5);
    // Each voxel a square with a lighter rim, so dark predicted colours still show their shape.
    let n = side.ceil() as i64;
    for (_, x, y, col) in &voxels {
        let (ax, ay) = ((x - side / 2.0).round() as i64, (y - side / 2.0).round() as i64);
        c.fill_rect(ax, ay, n, n, mix(*col, [210, 210, 210], 0.3));
        c.fill_rect(ax + 1, ay + 1, n - 2, n - 2, *col);
    }
    for e in edges.iter().filter(|e| depth_of(e) >= mid_depth) {
        let (a, b) = (screen(e.0), screen(e.1));
        c.line((a.0, a.1), (b.0, b.1), 1.0, [200, 200, 200]);
    }
    // Axis names beside the middles of the three edges through the (x_min, y_min, z_min)
    // corner, pushed away from the box's centre on screen.
    let origin = [r[0], r[1], r[2]];
    let mid_screen = screen(centre);
    // The height goes beside the vertical edge at the leftmost bottom corner, clear of the others.
    let left = [[r[0], r[1], r[2]], [r[3], r[1], r[2]], [r[0], r[4], r[2]], [r[3], r[4], r[2]]]
        .into_iter()
        .min_by(|a, b| screen(*a).0.total_cmp(&screen(*b).0))
        .unwrap_or(origin);
    for (k, name) in ["x", "y", "z"].iter().enumerate() {
        let base = if k == 2 { left } else { origin };
        let mut tip = base;
        tip[k] = [r[3], r[4], r[5]][k];
        let (a, b) = (screen(base), screen(tip));
        let m = ((a.0 + b.0) / 2.0, (a.1 + b.1) / 2.0);
        let (ox, oy) = if k == 2 { (-1.0, 0.0) } else { (m.0 - mid_screen.0, m.1 - mid_screen.1) };
        let n = (ox * ox + oy * oy).sqrt().max(1e-9);
        let label = format!("{name} {:.2}..{:.2} m", [r[0], r[1], r[2]][k], [r[3], r[4], r[5]][k]);
        let lw = text_width(&label, 1) as f64;
        let (lx, ly) = (m.0 + ox / n * 16.0, m.1 + oy / n * 16.0);
        let lx = if ox < 0.0 { lx - lw } else { lx };
        let lx = (lx as i64).clamp(x0 + 12, x0 + PANEL - 12 - lw as i64);
        c.text_outlined(lx, ly as i64 - 3, &label, 1, TEXT, BLACK);
    }
    c.reset_clip();
    let s = format!("{} occupied voxels of {}", voxels.len(), o.x * o.y * o.z);
    c.text(x0 + 14, y0 + 496, &s, 1, TEXT);
    c.text(x0 + 14, y0 + 512, "edges: the workspace box (dashed behind the voxels), metres", 1, TEXT);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_centre_and_forward_invert_the_look_at() {
        let eye = [0.3, -1.2, 1.5];
        let cam = Camera::look_at(eye, [0.0, 0.0, 0.4], [0.0, 0.0, 1.0], 40.0, 64, 48);
        let c = camera_centre(&cam);
        assert!((0..3).all(|k| (c[k] - eye[k]).abs() < 1e-5), "{c:?}");
        let f = camera_forward(&cam);
        let want = [-0.3, 1.2, -1.1];
        let n = dot(want, want).sqrt();
        assert!((0..3).all(|k| (f[k] - want[k] / n).abs() < 1e-5), "{f:?}");
        // The principal point's ray is the optical axis.
        let r = pixel_ray(&cam, cam.intrinsic[0][2], cam.intrinsic[1][2]);
        assert!((0..3).all(|k| (r[k] - f[k]).abs() < 1e-9));
    }

    #[test]
    fn segments_behind_the_camera_are_cut_at_the_near_plane() {
        let cam = Camera::look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 60.0, 100, 100);
        assert!(project_segment(&cam, [0.0, 0.0, 2.0], [0.0, 0.1, 3.0]).is_none());
        let (a, _) = project_segment(&cam, [0.0, 0.0, 0.0], [0.0, 0.0, 5.0]).unwrap_or_default();
        assert!((a.0 - 50.0).abs() < 1e-9 && (a.1 - 50.0).abs() < 1e-9);
    }

    #[test]
    fn coverage_counts_match_the_reference_points() {
        let g = GridConfig::default();
        let cams = [Camera::calvin_static(), Camera::example_gripper()];
        let cov = coverage(&g, &[&cams[0], &cams[1]]);
        let rp = reference_points(&g, &[&cams[0], &cams[1]]);
        for (c, &seen) in cov.iter().zip(&rp.seen_per_camera) {
            assert_eq!(c.seen, seen);
            assert_eq!(c.heights_per_cell.iter().map(|&n| n as usize).sum::<usize>(), c.seen);
            assert_eq!(c.seen + c.outside + c.behind, c.points);
        }
    }

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(0.21), 0.2);
        assert_eq!(nice_step(0.3), 0.25);
        assert_eq!(nice_step(0.9), 1.0);
        assert_eq!(nice_step(0.11), 0.1);
        assert_eq!(tick_label(-0.5, 0.25), "-0.50");
        assert_eq!(tick_label(1.0, 1.0), "1");
    }
}
