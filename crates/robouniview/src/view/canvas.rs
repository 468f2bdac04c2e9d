//! An RGB8 raster with the few primitives the picture needs: rectangles, lines, dots, rings,
//! polygons, scaled images and 5 x 7 text. Everything is clipped to the canvas and to an
//! optional clip rectangle, so callers can draw past a panel's edge without checks.

use super::font;

pub type Rgb = [u8; 3];

pub const BLACK: Rgb = [0, 0, 0];
pub const WHITE: Rgb = [255, 255, 255];

/// Row-major RGB8 pixels, `rgb.len() == width * height * 3`.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    /// Drawing is limited to [x0, x1) x [y0, y1).
    clip: (i64, i64, i64, i64),
}

impl Canvas {
    pub fn new(width: usize, height: usize, background: Rgb) -> Self {
        let rgb = background.iter().copied().cycle().take(width * height * 3).collect();
        Self { width, height, rgb, clip: (0, 0, width as i64, height as i64) }
    }

    /// Limit drawing to a rectangle (intersected with the canvas).
    pub fn set_clip(&mut self, x: i64, y: i64, w: i64, h: i64) {
        let (cw, ch) = (self.width as i64, self.height as i64);
        self.clip = (x.clamp(0, cw), y.clamp(0, ch), (x + w).clamp(0, cw), (y + h).clamp(0, ch));
    }

    pub fn reset_clip(&mut self) {
        self.clip = (0, 0, self.width as i64, self.height as i64);
    }

    pub fn pixel(&self, x: usize, y: usize) -> Option<Rgb> {
        (x < self.width && y < self.height).then(|| {
            let i = (y * self.width + x) * 3;
            [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
        })
    }

    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        let (x0, y0, x1, y1) = self.clip;
        if x >= x0 && x < x1 && y >= y0 && y < y1 {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// `alpha` of `c` over what is there.
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f64) {
        let (x0, y0, x1, y1) = self.clip;
        if x >= x0 && x < x1 && y >= y0 && y < y1 {
            let i = (y as usize * self.width + x as usize) * 3;
            for (dst, src) in self.rgb[i..i + 3].iter_mut().zip(c) {
                let v = *dst as f64 * (1.0 - alpha) + src as f64 * alpha;
                *dst = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }

    pub fn fill_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.put(xx, yy, c);
            }
        }
    }

    pub fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        self.fill_rect(x, y, w, 1, c);
        self.fill_rect(x, y + h - 1, w, 1, c);
        self.fill_rect(x, y, 1, h, c);
        self.fill_rect(x + w - 1, y, 1, h, c);
    }

    /// A line `width` pixels wide (a square brush stepped every half pixel).
    pub fn line(&mut self, a: (f64, f64), b: (f64, f64), width: f64, c: Rgb) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if !len.is_finite() || len > 1e5 {
            return;
        }
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        let r = (width / 2.0).max(0.5);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let (x, y) = (a.0 + dx * t, a.1 + dy * t);
            let (xa, xb) = ((x - r + 0.5).floor() as i64, (x + r - 0.5).ceil() as i64);
            let (ya, yb) = ((y - r + 0.5).floor() as i64, (y + r - 0.5).ceil() as i64);
            for yy in ya..=yb {
                for xx in xa..=xb {
                    self.put(xx, yy, c);
                }
            }
        }
    }

    /// A dashed line: `on` pixels drawn, `off` skipped.
    pub fn dashed_line(&mut self, a: (f64, f64), b: (f64, f64), width: f64, on: f64, off: f64, c: Rgb) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if !(1e-9..=1e5).contains(&len) {
            return;
        }
        let mut s = 0.0;
        while s < len {
            let e = (s + on).min(len);
            self.line((a.0 + dx * s / len, a.1 + dy * s / len), (a.0 + dx * e / len, a.1 + dy * e / len), width, c);
            s += on + off;
        }
    }

    /// A filled disk of radius `r` centred on (x, y) (pixel centres at +0.5).
    pub fn disk(&mut self, x: f64, y: f64, r: f64, c: Rgb) {
        self.ring_or_disk(x, y, r, None, c);
    }

    /// A ring: the annulus between `r - width` and `r`.
    pub fn ring(&mut self, x: f64, y: f64, r: f64, width: f64, c: Rgb) {
        self.ring_or_disk(x, y, r, Some((r - width).max(0.0)), c);
    }

    fn ring_or_disk(&mut self, x: f64, y: f64, r: f64, inner: Option<f64>, c: Rgb) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        for yy in (y - r).floor() as i64..=(y + r).ceil() as i64 {
            for xx in (x - r).floor() as i64..=(x + r).ceil() as i64 {
                let (px, py) = (xx as f64 + 0.5 - x, yy as f64 + 0.5 - y);
                let d = (px * px + py * py).sqrt();
                if d <= r && inner.is_none_or(|i| d >= i) {
                    self.put(xx, yy, c);
                }
            }
        }
    }

    /// A filled convex or concave polygon (even-odd rule, sampled at pixel centres).
    pub fn fill_polygon(&mut self, pts: &[(f64, f64)], c: Rgb) {
        self.blend_polygon(pts, c, 1.0);
    }

    /// [`Canvas::fill_polygon`] with `alpha` of `c` over what is there.
    pub fn blend_polygon(&mut self, pts: &[(f64, f64)], c: Rgb, alpha: f64) {
        if pts.len() < 3 || pts.iter().any(|p| !(p.0.is_finite() && p.1.is_finite())) {
            return;
        }
        let ymin = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min).floor().max(self.clip.1 as f64) as i64;
        let ymax = pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max).ceil().min(self.clip.3 as f64) as i64;
        let mut xs = Vec::new();
        for y in ymin..=ymax {
            let yc = y as f64 + 0.5;
            xs.clear();
            for i in 0..pts.len() {
                let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
                if (a.1 <= yc) != (b.1 <= yc) {
                    xs.push(a.0 + (yc - a.1) / (b.1 - a.1) * (b.0 - a.0));
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                let (xa, xb) = ((pair[0] - 0.5).ceil() as i64, (pair[1] - 0.5).floor() as i64);
                for x in xa.max(self.clip.0)..=xb.min(self.clip.2) {
                    if alpha >= 1.0 {
                        self.put(x, y, c);
                    } else {
                        self.blend(x, y, c, alpha);
                    }
                }
            }
        }
    }

    /// An RGB8 image scaled (nearest neighbour) into the rectangle at (x, y), `w` x `h` pixels.
    pub fn image(&mut self, x: i64, y: i64, w: i64, h: i64, src_w: usize, src_h: usize, src: &[u8]) {
        if src_w == 0 || src_h == 0 || src.len() < src_w * src_h * 3 || w <= 0 || h <= 0 {
            return;
        }
        for yy in 0..h {
            let sy = ((yy as f64 + 0.5) * src_h as f64 / h as f64) as usize;
            for xx in 0..w {
                let sx = ((xx as f64 + 0.5) * src_w as f64 / w as f64) as usize;
                let i = (sy.min(src_h - 1) * src_w + sx.min(src_w - 1)) * 3;
                self.put(x + xx, y + yy, [src[i], src[i + 1], src[i + 2]]);
            }
        }
    }

    /// Text at (x, y) (top left), each font pixel `scale` x `scale`; returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Rgb) -> i64 {
        let sc = scale.max(1) as i64;
        let mut cx = x;
        for ch in s.chars() {
            let g = font::glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..font::WIDTH {
                    if bits >> (font::WIDTH - 1 - col) & 1 == 1 {
                        self.fill_rect(cx + col as i64 * sc, y + row as i64 * sc, sc, sc, c);
                    }
                }
            }
            cx += (font::WIDTH as i64 + 1) * sc;
        }
        cx - x
    }

    /// Text with a one-pixel dark outline, readable on any background.
    pub fn text_outlined(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Rgb, outline: Rgb) -> i64 {
        for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, 1), (-1, 1), (1, -1)] {
            self.text(x + dx, y + dy, s, scale, outline);
        }
        self.text(x, y, s, scale, c)
    }
}

/// Width in pixels of `s` drawn at `scale`.
pub fn text_width(s: &str, scale: usize) -> i64 {
    (s.chars().count() * (font::WIDTH + 1) * scale.max(1)) as i64
}

/// Linear interpolation between colours, `t` in [0, 1].
pub fn mix(a: Rgb, b: Rgb, t: f64) -> Rgb {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    [0, 1, 2].map(|k| (a[k] as f64 + (b[k] as f64 - a[k] as f64) * t).round() as u8)
}

/// Colour `c` scaled by `f` (0 = black, 1 = unchanged).
pub fn shade(c: Rgb, f: f64) -> Rgb {
    mix(BLACK, c, f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawing_is_clipped_to_the_canvas_and_the_clip_rectangle() {
        let mut c = Canvas::new(10, 8, BLACK);
        c.fill_rect(-5, -5, 100, 100, WHITE);
        assert!(c.rgb.iter().all(|&v| v == 255));
        c.set_clip(2, 2, 3, 3);
        c.fill_rect(0, 0, 10, 8, BLACK);
        assert_eq!(c.pixel(2, 2), Some(BLACK));
        assert_eq!(c.pixel(4, 4), Some(BLACK));
        assert_eq!(c.pixel(5, 4), Some(WHITE));
        assert_eq!(c.pixel(1, 2), Some(WHITE));
        c.reset_clip();
        c.line((-1e9, 0.0), (f64::NAN, 3.0), 1.0, BLACK);
        c.disk(f64::INFINITY, 1.0, 3.0, BLACK);
        assert_eq!(c.pixel(9, 7), Some(WHITE));
    }

    #[test]
    fn text_draws_the_glyph_pixels() {
        let mut c = Canvas::new(20, 10, BLACK);
        let w = c.text(1, 1, "L", 1, WHITE);
        assert_eq!(w, 6);
        assert_eq!(c.pixel(1, 1), Some(WHITE));
        assert_eq!(c.pixel(2, 1), Some(BLACK));
        assert_eq!(c.pixel(5, 7), Some(WHITE));
        assert_eq!(text_width("abc", 2), 36);
    }

    #[test]
    fn polygon_fills_its_inside_only() {
        let mut c = Canvas::new(10, 10, BLACK);
        c.fill_polygon(&[(2.0, 2.0), (8.0, 2.0), (8.0, 8.0), (2.0, 8.0)], WHITE);
        assert_eq!(c.pixel(2, 2), Some(WHITE));
        assert_eq!(c.pixel(7, 7), Some(WHITE));
        assert_eq!(c.pixel(8, 8), Some(BLACK));
        assert_eq!(c.pixel(1, 5), Some(BLACK));
    }
}
