//! Image preprocessing (docs/model.md §1): Pillow-exact bicubic resize and CLIP normalization.
//!
//! The resize reproduces Pillow's `Image.resize(size, Image.BICUBIC)` on uint8 RGB byte for
//! byte, because the model was trained on Pillow output and a one-level difference in a pixel
//! shows up in the features. It follows `src/libImaging/Resample.c`:
//! - coefficients of the a = -0.5 cubic with support `2 * max(scale, 1)`, computed in f64,
//!   normalized to sum 1, then rounded to fixed point with 22 fractional bits
//!   (`normalize_coeffs_8bpc`);
//! - two separable passes, each accumulating in i32 from `1 << 21` and clipping to u8
//!   (`>> 22`, clamp) before the next pass; horizontal first, except that Pillow 13 runs the
//!   vertical pass first when the height shrinks much more than the width (see
//!   `vertical_first`), and the order changes the rounding;
//! - a pass is skipped when its size is unchanged (same width: no horizontal pass; same
//!   height: no vertical pass; both: a plain copy);
//! - horizontal first, the horizontal pass only computes the source rows the vertical pass
//!   reads (`ybox_first..ybox_last`), which saves work but does not change any value.

use std::fmt;

/// Fractional bits of the fixed-point coefficients: 32 - 8 (result) - 2 (overflow headroom).
const PRECISION_BITS: u32 = 32 - 8 - 2;
/// Support of Pillow's bicubic filter at scale 1.
const BICUBIC_SUPPORT: f64 = 2.0;

/// A borrowed uint8 RGB image, row-major HWC.
#[derive(Debug, Clone, Copy)]
pub struct RgbImage<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [u8],
}

/// Errors name the problem: wrong buffer length (expected w*h*3, found n), zero size, or an
/// image whose size is not the one a [`BicubicResizer`] was built for.
#[derive(Debug, Clone, PartialEq)]
pub enum PreprocessError {
    BadBuffer {
        what: String,
        width: usize,
        height: usize,
        expected: usize,
        found: usize,
    },
    EmptyImage {
        what: String,
    },
    SizeMismatch {
        what: String,
        expected: (usize, usize),
        found: (usize, usize),
    },
    /// [`CameraPreprocessor::prepare`] got another number of images than it has cameras.
    CameraCount {
        expected: usize,
        found: usize,
    },
}

impl fmt::Display for PreprocessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PreprocessError::BadBuffer { what, width, height, expected, found } => {
                write!(f, "{what}: a {width}x{height} RGB buffer must hold {expected} bytes (w*h*3), found {found}")
            }
            PreprocessError::EmptyImage { what } => {
                write!(f, "{what}: width and height must be > 0")
            }
            PreprocessError::SizeMismatch { what, expected, found } => {
                write!(f, "{what}: expected a {}x{} image, found {}x{}", expected.0, expected.1, found.0, found.1)
            }
            PreprocessError::CameraCount { expected, found } => {
                write!(f, "{found} camera images given, the model takes {expected}")
            }
        }
    }
}

impl std::error::Error for PreprocessError {}

/// `w*h*3`, saturating so that absurd sizes give a length no buffer has instead of a panic.
fn rgb_len(width: usize, height: usize) -> usize {
    width.saturating_mul(height).saturating_mul(3)
}

fn check_buffer(what: &str, width: usize, height: usize, found: usize) -> Result<(), PreprocessError> {
    if width == 0 || height == 0 {
        return Err(PreprocessError::EmptyImage { what: what.to_string() });
    }
    let expected = rgb_len(width, height);
    if found != expected {
        return Err(PreprocessError::BadBuffer { what: what.to_string(), width, height, expected, found });
    }
    Ok(())
}

impl<'a> RgbImage<'a> {
    /// Checks that `data` holds exactly `width*height*3` bytes and that neither side is 0;
    /// `what` names the image in the error.
    pub fn new(what: &str, width: usize, height: usize, data: &'a [u8]) -> Result<Self, PreprocessError> {
        check_buffer(what, width, height, data.len())?;
        Ok(RgbImage { width, height, data })
    }
}

/// Pillow's `bicubic_filter` (a = -0.5), same expression order so the f64 values match.
fn bicubic_filter(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// One axis of coefficients: output `i` reads `count[i]` inputs from `start[i]` with the
/// fixed-point weights `k[i*ksize .. i*ksize + count[i]]`.
#[derive(Debug, Clone)]
struct Axis {
    start: Vec<usize>,
    count: Vec<usize>,
    ksize: usize,
    k: Vec<i32>,
}

impl Axis {
    /// Pillow's `precompute_coeffs` with box (0, in_size) then `normalize_coeffs_8bpc`.
    /// Needs `in_size > 0` and `out_size > 0`.
    fn new(in_size: usize, out_size: usize) -> Axis {
        // Pillow passes the box as C floats and subtracts them as floats.
        let in0 = 0.0f32;
        let in1 = in_size as f32;
        let scale = (in1 - in0) as f64 / out_size as f64;
        let filterscale = if scale < 1.0 { 1.0 } else { scale };
        let support = BICUBIC_SUPPORT * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let ss = 1.0 / filterscale;

        let mut start = Vec::with_capacity(out_size);
        let mut count = Vec::with_capacity(out_size);
        let mut k = vec![0i32; out_size * ksize];
        let mut w = vec![0f64; ksize];
        for xx in 0..out_size {
            let center = in0 as f64 + (xx as f64 + 0.5) * scale;
            // C `(int)` truncates toward zero; negatives are clamped to 0 right after, so
            // truncation and floor agree here.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).clamp(0, in_size as i64) as usize;
            let n = xmax.saturating_sub(xmin).min(ksize);
            let mut ww = 0.0f64;
            for (x, wx) in w.iter_mut().enumerate().take(n) {
                let v = bicubic_filter(((x + xmin) as f64 - center + 0.5) * ss);
                *wx = v;
                ww += v;
            }
            let row = &mut k[xx * ksize..xx * ksize + n];
            for (kx, &wx) in row.iter_mut().zip(&w[..n]) {
                let v = if ww != 0.0 { wx / ww } else { wx };
                let f = v * (1u32 << PRECISION_BITS) as f64;
                *kx = if v < 0.0 { (-0.5 + f) as i32 } else { (0.5 + f) as i32 };
            }
            start.push(xmin);
            count.push(n);
        }
        Axis { start, count, ksize, k }
    }

    fn taps(&self, i: usize) -> (usize, &[i32]) {
        let n = self.count[i];
        (self.start[i], &self.k[i * self.ksize..i * self.ksize + n])
    }
}

/// Pillow 13 (python-pillow/Pillow#9549) does the vertical pass first when the height shrinks
/// by more than twice as many pixels as the width: `in_h - out_h > 0 && in_h - out_h >
/// 2 * (in_w - out_w)`. Fitted on 4,861 size pairs against Pillow 13.0.0 with no exception;
/// the order changes the rounding of the intermediate u8 image, so it must match.
fn vertical_first(in_w: usize, in_h: usize, out_w: usize, out_h: usize) -> bool {
    let dy = in_h as i128 - out_h as i128;
    let dx = in_w as i128 - out_w as i128;
    dy > 0 && dy > 2 * dx
}

/// Pillow's `clip8`: drop the fractional bits, clamp to 0..=255.
#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

const ROUND: i32 = 1 << (PRECISION_BITS - 1);

/// Horizontal pass over `rows` source rows starting at `row0`: `src` is `in_w` wide, `dst`
/// is `out_w` wide and `rows` high.
fn horizontal(axis: &Axis, src: &[u8], in_w: usize, row0: usize, rows: usize, dst: &mut [u8]) {
    let out_w = axis.count.len();
    for y in 0..rows {
        let s = &src[(row0 + y) * in_w * 3..(row0 + y + 1) * in_w * 3];
        let d = &mut dst[y * out_w * 3..(y + 1) * out_w * 3];
        for xx in 0..out_w {
            let (xmin, k) = axis.taps(xx);
            let px = &s[xmin * 3..(xmin + k.len()) * 3];
            let (mut r, mut g, mut b) = (ROUND, ROUND, ROUND);
            for (p, &kx) in px.chunks_exact(3).zip(k) {
                // Wrapping: cannot overflow for this filter (|sum| < 2^31), and never panics.
                r = r.wrapping_add((p[0] as i32).wrapping_mul(kx));
                g = g.wrapping_add((p[1] as i32).wrapping_mul(kx));
                b = b.wrapping_add((p[2] as i32).wrapping_mul(kx));
            }
            d[xx * 3] = clip8(r);
            d[xx * 3 + 1] = clip8(g);
            d[xx * 3 + 2] = clip8(b);
        }
    }
}

/// Vertical pass: `src` rows are `row_len` bytes; output row `yy` reads source rows
/// `axis.start[yy] - row_shift ..`. Works in chunks so the accumulators stay on the stack and
/// each source row is read contiguously.
fn vertical(axis: &Axis, src: &[u8], row_len: usize, row_shift: usize, dst: &mut [u8]) {
    const CHUNK: usize = 96;
    let out_h = axis.count.len();
    let mut acc = [0i32; CHUNK];
    for yy in 0..out_h {
        let (ymin, k) = axis.taps(yy);
        let ymin = ymin - row_shift;
        let d = &mut dst[yy * row_len..(yy + 1) * row_len];
        let mut x0 = 0;
        while x0 < row_len {
            let n = CHUNK.min(row_len - x0);
            let acc = &mut acc[..n];
            acc.fill(ROUND);
            for (t, &ky) in k.iter().enumerate() {
                let off = (ymin + t) * row_len + x0;
                for (a, &p) in acc.iter_mut().zip(&src[off..off + n]) {
                    *a = a.wrapping_add((p as i32).wrapping_mul(ky));
                }
            }
            for (o, &a) in d[x0..x0 + n].iter_mut().zip(acc.iter()) {
                *o = clip8(a);
            }
            x0 += n;
        }
    }
}

/// Precomputed coefficients for a fixed (in_w,in_h)->(out_w,out_h), so the per-step path
/// allocates nothing once `scratch` has grown to the intermediate image size.
#[derive(Debug, Clone)]
pub struct BicubicResizer {
    in_w: usize,
    in_h: usize,
    out_w: usize,
    out_h: usize,
    /// None when the width is unchanged (Pillow skips the pass).
    horiz: Option<Axis>,
    /// None when the height is unchanged (Pillow skips the pass).
    vert: Option<Axis>,
    /// Pillow 13 runs the vertical pass first when the height shrinks much more than the width.
    vertical_first: bool,
    /// Source rows the vertical pass reads: the horizontal pass only computes these.
    ybox_first: usize,
    ybox_last: usize,
}

impl BicubicResizer {
    /// A zero size makes every [`resize_into`](Self::resize_into) call fail. The tables take
    /// about `out * (4 * max(in / out, 1) + 3) * 4` bytes per axis.
    pub fn new(in_w: usize, in_h: usize, out_w: usize, out_h: usize) -> Self {
        Self::with_order(in_w, in_h, out_w, out_h, vertical_first(in_w, in_h, out_w, out_h))
    }

    pub(crate) fn with_order(in_w: usize, in_h: usize, out_w: usize, out_h: usize, vertical_first: bool) -> Self {
        let valid = in_w > 0 && in_h > 0 && out_w > 0 && out_h > 0;
        let mut r = BicubicResizer { in_w, in_h, out_w, out_h, horiz: None, vert: None, vertical_first, ybox_first: 0, ybox_last: in_h };
        if !valid {
            return r;
        }
        if out_w != in_w {
            r.horiz = Some(Axis::new(in_w, out_w));
        }
        if out_h != in_h {
            let v = Axis::new(in_h, out_h);
            r.ybox_first = v.start[0];
            r.ybox_last = v.start[out_h - 1] + v.count[out_h - 1];
            r.vert = Some(v);
        }
        // With the height unchanged the vertical bounds span every row (Pillow computes them
        // anyway), so ybox stays 0..in_h.
        r
    }

    /// Output size in bytes (`out_w*out_h*3`).
    pub fn output_len(&self) -> usize {
        rgb_len(self.out_w, self.out_h)
    }

    /// Resizes `img` into `out` (`out_w*out_h*3` bytes, HWC). `scratch` holds the
    /// intermediate image and is grown on first use only. Errors, without touching `out`, if
    /// `img` is not the size this resizer was built for, a buffer has the wrong length, or a
    /// size is zero.
    pub fn resize_into(&self, img: &RgbImage, out: &mut [u8], scratch: &mut Vec<u8>) -> Result<(), PreprocessError> {
        check_buffer("resize input", img.width, img.height, img.data.len())?;
        if self.out_w == 0 || self.out_h == 0 {
            return Err(PreprocessError::EmptyImage { what: "resize output".to_string() });
        }
        if (img.width, img.height) != (self.in_w, self.in_h) {
            return Err(PreprocessError::SizeMismatch {
                what: "resize input".to_string(),
                expected: (self.in_w, self.in_h),
                found: (img.width, img.height),
            });
        }
        check_buffer("resize output", self.out_w, self.out_h, out.len())?;

        match (&self.horiz, &self.vert) {
            (None, None) => out.copy_from_slice(img.data),
            (Some(h), None) => horizontal(h, img.data, self.in_w, 0, self.in_h, out),
            (None, Some(v)) => vertical(v, img.data, self.in_w * 3, 0, out),
            (Some(h), Some(v)) if self.vertical_first => {
                let n = self.in_w * self.out_h * 3;
                if scratch.len() < n {
                    scratch.resize(n, 0);
                }
                let tmp = &mut scratch[..n];
                vertical(v, img.data, self.in_w * 3, 0, tmp);
                horizontal(h, tmp, self.in_w, 0, self.out_h, out);
            }
            (Some(h), Some(v)) => {
                let rows = self.ybox_last - self.ybox_first;
                let n = self.out_w * rows * 3;
                if scratch.len() < n {
                    scratch.resize(n, 0);
                }
                let tmp = &mut scratch[..n];
                horizontal(h, img.data, self.in_w, self.ybox_first, rows, tmp);
                vertical(v, tmp, self.out_w * 3, self.ybox_first, out);
            }
        }
        Ok(())
    }
}

/// Pillow-exact bicubic resize to out_w x out_h; returns HWC u8. Returns an empty Vec if a
/// requested size is zero (Pillow raises there) or `img` is inconsistent (only possible when
/// it was built without [`RgbImage::new`]); use [`BicubicResizer::resize_into`] to get the error.
pub fn resize_bicubic(img: &RgbImage, out_w: usize, out_h: usize) -> Vec<u8> {
    // Check before building the resizer: its tables grow with the claimed input size.
    if check_buffer("resize input", img.width, img.height, img.data.len()).is_err() || out_w == 0 || out_h == 0 {
        return Vec::new();
    }
    let r = BicubicResizer::new(img.width, img.height, out_w, out_h);
    let mut out = vec![0u8; r.output_len()];
    let mut scratch = Vec::new();
    match r.resize_into(img, &mut out, &mut scratch) {
        Ok(()) => out,
        Err(_) => Vec::new(),
    }
}

/// CLIP normalization: `out[c*S*S + y*S + x] = (px as f32 / 255.0 - mean[c]) / std[c]` (CHW
/// f32), in f32 and in this order because that is what torchvision ToTensor + Normalize
/// compute. Errors if `resized_hwc` is not `S*S*3` bytes or `out` not `3*S*S` floats.
pub fn normalize_chw(resized_hwc: &[u8], size: usize, mean: [f32; 3], std: [f32; 3], out: &mut [f32]) -> Result<(), PreprocessError> {
    check_buffer("normalize input", size, size, resized_hwc.len())?;
    let plane = size * size;
    if out.len() != plane * 3 {
        return Err(PreprocessError::BadBuffer {
            what: "normalize output (f32 CHW)".to_string(),
            width: size,
            height: size,
            expected: plane * 3,
            found: out.len(),
        });
    }
    let (o0, rest) = out.split_at_mut(plane);
    let (o1, o2) = rest.split_at_mut(plane);
    for (i, px) in resized_hwc.chunks_exact(3).enumerate() {
        o0[i] = (px[0] as f32 / 255.0 - mean[0]) / std[0];
        o1[i] = (px[1] as f32 / 255.0 - mean[1]) / std[1];
        o2[i] = (px[2] as f32 / 255.0 - mean[2]) / std[2];
    }
    Ok(())
}

/// Per-camera resize + normalization into one `[cameras, 3, S, S]` f32 buffer, the ViT's input:
/// the one place images are prepared for the GPU ([`CameraPreprocessor::prepare`]). Resizers are
/// cached per input size, and buffers are reused, so a steady control loop allocates nothing here.
pub struct CameraPreprocessor {
    size: usize,
    mean: [f32; 3],
    std: [f32; 3],
    resizers: Vec<Option<BicubicResizer>>,
    /// Each camera's resized image (HWC u8) of the last `prepare`.
    resized: Vec<Vec<u8>>,
    scratch: Vec<u8>,
    normalized: Vec<f32>,
}

impl CameraPreprocessor {
    pub fn new(cameras: usize, size: usize, mean: [f32; 3], std: [f32; 3]) -> Self {
        Self {
            size,
            mean,
            std,
            resizers: (0..cameras).map(|_| None).collect(),
            resized: vec![vec![0; size * size * 3]; cameras],
            scratch: Vec::new(),
            normalized: vec![0.0; cameras * 3 * size * size],
        }
    }

    /// Resize (Pillow-exact bicubic) and normalize every camera's image, in camera order, into
    /// the encoder's input `[cameras, 3, S, S]`; each image is named in its errors.
    pub fn prepare(&mut self, images: &[(&str, &RgbImage)]) -> Result<&[f32], PreprocessError> {
        if images.len() != self.resizers.len() {
            return Err(PreprocessError::CameraCount { expected: self.resizers.len(), found: images.len() });
        }
        let s = self.size;
        let plane = 3 * s * s;
        for (slot, (what, img)) in images.iter().enumerate() {
            check_buffer(what, img.width, img.height, img.data.len())?;
            let slot_resizer = &mut self.resizers[slot];
            let stale = !matches!(slot_resizer, Some(r) if (r.in_w, r.in_h) == (img.width, img.height));
            if stale {
                *slot_resizer = Some(BicubicResizer::new(img.width, img.height, s, s));
            }
            let resizer = slot_resizer.as_ref().ok_or_else(|| PreprocessError::EmptyImage { what: what.to_string() })?;
            let resized = &mut self.resized[slot];
            resizer.resize_into(img, resized, &mut self.scratch).map_err(|e| rename(e, what))?;
            let out = &mut self.normalized[slot * plane..(slot + 1) * plane];
            normalize_chw(resized, s, self.mean, self.std, out).map_err(|e| rename(e, what))?;
        }
        Ok(&self.normalized)
    }

    /// Camera `slot`'s resized image (HWC u8, S x S) of the last [`CameraPreprocessor::prepare`].
    pub fn resized(&self, slot: usize) -> &[u8] {
        self.resized.get(slot).map(Vec::as_slice).unwrap_or(&[])
    }
}

fn rename(e: PreprocessError, what: &str) -> PreprocessError {
    match e {
        PreprocessError::BadBuffer { width, height, expected, found, .. } => {
            PreprocessError::BadBuffer { what: what.into(), width, height, expected, found }
        }
        PreprocessError::EmptyImage { .. } => PreprocessError::EmptyImage { what: what.into() },
        PreprocessError::SizeMismatch { expected, found, .. } => PreprocessError::SizeMismatch { what: what.into(), expected, found },
        other @ PreprocessError::CameraCount { .. } => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect()
    }

    #[test]
    fn identity_size_is_a_copy() {
        let data = pattern(7, 5);
        let img = RgbImage::new("img", 7, 5, &data).unwrap();
        assert_eq!(resize_bicubic(&img, 7, 5), data);
    }

    #[test]
    fn constant_image_stays_constant() {
        // Coefficients sum to 1 within rounding, so a flat image stays flat in every direction.
        for &(w, h, ow, oh) in &[(10, 10, 3, 7), (4, 9, 17, 2), (1, 1, 5, 5), (13, 1, 4, 1)] {
            for v in [0u8, 1, 128, 254, 255] {
                let data = vec![v; w * h * 3];
                let img = RgbImage::new("img", w, h, &data).unwrap();
                let out = resize_bicubic(&img, ow, oh);
                assert_eq!(out.len(), ow * oh * 3);
                assert!(out.iter().all(|&p| p == v), "{w}x{h}->{ow}x{oh} value {v}");
            }
        }
    }

    #[test]
    fn pass_order_rule() {
        // Checked against Pillow 13: vertical first iff dy > 0 and dy > 2 * dx.
        assert!(vertical_first(97, 150, 40, 31)); // dy 119 > 2 * 57
        assert!(vertical_first(3, 500, 224, 224)); // width grows
        assert!(!vertical_first(268, 135, 229, 60)); // dy 75 < 2 * 39
        assert!(!vertical_first(200, 200, 56, 56));
        assert!(!vertical_first(70, 325, 260, 365)); // height grows
        assert!(!vertical_first(10, 10, 8, 6)); // dy 4 == 2 * 2: strict
    }

    #[test]
    fn upscale_1x1_replicates_the_pixel() {
        let data = [10u8, 200, 33];
        let img = RgbImage::new("img", 1, 1, &data).unwrap();
        let out = resize_bicubic(&img, 3, 2);
        assert_eq!(out, [10, 200, 33].repeat(6));
    }

    #[test]
    fn halving_width_of_two_columns_averages() {
        // 2 -> 1: center 1.0, support 4, taps at distance 0.5 each side: equal weights.
        let data = [0u8, 100, 255, 255, 101, 0];
        let img = RgbImage::new("img", 2, 1, &data).unwrap();
        assert_eq!(resize_bicubic(&img, 1, 1), [128, 101, 128]);
    }

    #[test]
    fn coefficients_are_pillow_fixed_point() {
        // Each output's fixed-point taps sum to 1.0 (2^22) up to one unit of rounding per tap.
        let a = Axis::new(4, 8);
        for i in 0..8 {
            let (_, k) = a.taps(i);
            let s: i32 = k.iter().sum();
            assert!((s - (1 << 22)).abs() <= k.len() as i32, "row {i} sums to {s}");
        }
        assert_eq!(bicubic_filter(0.0), 1.0);
        assert_eq!(bicubic_filter(1.0), 0.0);
        assert_eq!(bicubic_filter(0.5), 0.5625);
        assert_eq!(bicubic_filter(1.5), -0.0625);
    }

    #[test]
    fn buffer_errors() {
        let data = vec![0u8; 10];
        assert_eq!(
            RgbImage::new("cam", 2, 2, &data).unwrap_err(),
            PreprocessError::BadBuffer { what: "cam".into(), width: 2, height: 2, expected: 12, found: 10 }
        );
        assert_eq!(RgbImage::new("cam", 0, 2, &[]).unwrap_err(), PreprocessError::EmptyImage { what: "cam".into() });
        let msg = RgbImage::new("cam", 2, 2, &data).unwrap_err().to_string();
        assert!(msg.contains("cam") && msg.contains("12") && msg.contains("10"), "{msg}");

        let good = vec![0u8; 12];
        let img = RgbImage::new("cam", 2, 2, &good).unwrap();
        let r = BicubicResizer::new(2, 2, 3, 3);
        let mut scratch = Vec::new();
        let mut out = vec![0u8; 26];
        assert!(matches!(r.resize_into(&img, &mut out, &mut scratch), Err(PreprocessError::BadBuffer { .. })));
        let mut out = vec![0u8; 27];
        assert!(r.resize_into(&img, &mut out, &mut scratch).is_ok());
        let other = BicubicResizer::new(4, 1, 3, 3);
        assert!(matches!(
            other.resize_into(&img, &mut out, &mut scratch),
            Err(PreprocessError::SizeMismatch { expected: (4, 1), found: (2, 2), .. })
        ));
        let zero = BicubicResizer::new(2, 2, 0, 3);
        assert!(matches!(zero.resize_into(&img, &mut [], &mut scratch), Err(PreprocessError::EmptyImage { .. })));
        assert!(resize_bicubic(&img, 0, 3).is_empty());
        // A literal that bypasses `new` must not panic.
        let bad = RgbImage { width: 5, height: 5, data: &good };
        assert!(resize_bicubic(&bad, 3, 3).is_empty());
    }

    #[test]
    #[allow(clippy::excessive_precision)] // CLIP's constants as published
    fn normalize_order_and_errors() {
        let px = [0u8, 255, 51, 102, 153, 204, 255, 0, 1, 2, 3, 4];
        let mean = [0.48145466, 0.4578275, 0.40821073];
        let std = [0.26862954, 0.26130258, 0.27577711];
        let mut out = vec![0f32; 12];
        normalize_chw(&px, 2, mean, std, &mut out).unwrap();
        for i in 0..4 {
            for c in 0..3 {
                let want = (px[i * 3 + c] as f32 / 255.0 - mean[c]) / std[c];
                assert_eq!(out[c * 4 + i].to_bits(), want.to_bits());
            }
        }
        assert!(normalize_chw(&px, 3, mean, std, &mut out).is_err());
        assert!(normalize_chw(&px, 2, mean, std, &mut out[..11]).is_err());
    }

    #[test]
    fn resizer_reuses_scratch() {
        let data = pattern(20, 30);
        let img = RgbImage::new("img", 20, 30, &data).unwrap();
        let r = BicubicResizer::new(20, 30, 9, 11);
        let mut out = vec![0u8; r.output_len()];
        let mut scratch = Vec::new();
        r.resize_into(&img, &mut out, &mut scratch).unwrap();
        let cap = scratch.capacity();
        let first = out.clone();
        r.resize_into(&img, &mut out, &mut scratch).unwrap();
        assert_eq!(scratch.capacity(), cap);
        assert_eq!(out, first);
        assert_eq!(resize_bicubic(&img, 9, 11), first);
    }
}
