//! C inputs to the runtime's: every pointer, size and stride is checked before anything is read,
//! and every error names the argument (`observation.rgb_static.stride`,
//! `entries[2].observation.instruction`).

use std::ffi::{c_char, CStr};

use robouniview::camera::Camera;
use robouniview::policy::Observation;
use robouniview::preprocess::RgbImage;

use crate::status::Failure;
use crate::types::{rv_camera, rv_image, rv_observation, RV_MAX_INSTRUCTION_BYTES, RV_ROBOT_OBS_LEN};

/// `ptr` as a reference, or an error naming `what`.
///
/// # Safety
/// `ptr` is NULL or points to a valid `T` for the lifetime chosen.
pub(crate) unsafe fn non_null<'a, T>(ptr: *const T, what: &str) -> Result<&'a T, Failure> {
    // SAFETY: the caller's promise; NULL is refused.
    unsafe { ptr.as_ref() }.ok_or_else(|| Failure::null(what))
}

/// A NUL-terminated UTF-8 string argument (a path, an adapter name); `None` for NULL.
///
/// # Safety
/// `ptr` is NULL or a NUL-terminated string.
pub(crate) unsafe fn optional_str<'a>(ptr: *const c_char, what: &str) -> Result<Option<&'a str>, Failure> {
    if ptr.is_null() {
        return Ok(None);
    }
    // SAFETY: the caller's promise: a NUL-terminated string.
    let text = unsafe { CStr::from_ptr(ptr) };
    text.to_str()
        .map(Some)
        .map_err(|e| Failure::invalid(what, format!("is not valid UTF-8 (invalid byte at offset {}: {:?})", e.valid_up_to(), text)))
}

/// An image's pixels: the caller's memory when the rows are contiguous, a copy otherwise.
enum Pixels {
    Borrowed { data: *const u8, len: usize },
    Copied(Vec<u8>),
}

/// One observation, checked and converted; [`Prepared::observation`] is the runtime's view of it.
pub(crate) struct Prepared {
    cameras: [Camera; 2],
    pixels: [Pixels; 2],
    robot_obs: *const f32,
    instruction: *const u8,
    instruction_len: usize,
}

/// The roles of the two cameras: the argument name and the runtime's name.
const ROLES: [(&str, &str); 2] = [("rgb_static", "static"), ("rgb_gripper", "gripper")];
/// The runtime's names of the two images.
const IMAGES: [&str; 2] = ["static camera image", "gripper camera image"];

/// A calibration from C: the row-major arrays as matrices.
pub(crate) fn camera(c: &rv_camera) -> Camera {
    let mut extrinsic = [[0f64; 4]; 4];
    for (r, row) in extrinsic.iter_mut().enumerate() {
        row.copy_from_slice(&c.extrinsic[4 * r..4 * r + 4]);
    }
    let mut intrinsic = [[0f64; 3]; 3];
    for (r, row) in intrinsic.iter_mut().enumerate() {
        row.copy_from_slice(&c.intrinsic[3 * r..3 * r + 3]);
    }
    Camera { extrinsic, intrinsic, width: c.width, height: c.height }
}

/// A calibration to C.
pub(crate) fn to_c(cam: &Camera) -> rv_camera {
    let mut out = rv_camera { extrinsic: [0.0; 16], intrinsic: [0.0; 9], width: cam.width, height: cam.height };
    for (r, row) in cam.extrinsic.iter().enumerate() {
        out.extrinsic[4 * r..4 * r + 4].copy_from_slice(row);
    }
    for (r, row) in cam.intrinsic.iter().enumerate() {
        out.intrinsic[3 * r..3 * r + 3].copy_from_slice(row);
    }
    out
}

/// What is wrong with an image's pointer, size or stride (named by the caller, on error only).
enum SpanError {
    Null,
    Empty,
    WidthOverflow,
    ShortStride { stride: usize, row: usize },
    Overflow { stride: usize },
}

impl SpanError {
    /// The failure, naming the image argument `what`.
    fn named(self, img: &rv_image, what: &str) -> Failure {
        let (w, h) = (img.width, img.height);
        match self {
            SpanError::Null => Failure::null(&format!("{what}.data")),
            SpanError::Empty => Failure::invalid(what, format!("width and height must be > 0, got {w}x{h}")),
            SpanError::WidthOverflow => Failure::invalid(&format!("{what}.width"), format!("{w} pixels overflow a row of width * 3 bytes")),
            SpanError::ShortStride { stride, row } => {
                Failure::invalid(&format!("{what}.stride"), format!("{stride} bytes is shorter than a row ({w} pixels x 3 = {row} bytes)"))
            }
            SpanError::Overflow { stride } => {
                Failure::invalid(what, format!("{h} rows of stride {stride} bytes overflow the address space"))
            }
        }
    }
}

/// The bytes an image of `img`'s size and stride spans, and its row length; an error for a NULL
/// pointer, a zero or overflowing size, or a stride shorter than a row.
fn image_span(img: &rv_image) -> Result<(usize, usize), SpanError> {
    if img.data.is_null() {
        return Err(SpanError::Null);
    }
    if img.width == 0 || img.height == 0 {
        return Err(SpanError::Empty);
    }
    let row = img.width.checked_mul(3).ok_or(SpanError::WidthOverflow)?;
    let stride = if img.stride == 0 { row } else { img.stride };
    if stride < row {
        return Err(SpanError::ShortStride { stride, row });
    }
    let span = stride.checked_mul(img.height - 1).and_then(|s| s.checked_add(row)).filter(|&s| s <= isize::MAX as usize);
    span.map(|span| (span, row)).ok_or(SpanError::Overflow { stride })
}

impl Prepared {
    /// Check `obs` (named `what`) and convert it. Rows that are not contiguous are copied into
    /// `scratch` (reused from step to step), taken here and handed back by
    /// [`Prepared::into_scratch`]. Calibrations are validated and each image's size checked
    /// against its calibration before a pixel is read, so an absurd size never reads memory.
    ///
    /// # Safety
    /// Every non-NULL pointer in `obs` points to memory of the size its fields describe, valid
    /// until the [`Prepared`] is dropped.
    pub unsafe fn new(obs: &rv_observation, what: &str, scratch: &mut [Vec<u8>; 2]) -> Result<Self, Failure> {
        // Argument names are formatted only for an error: a step that succeeds allocates nothing
        // here (but a copy buffer the first time an image is strided).
        // SAFETY: the caller's promise.
        let calib = |ptr: *const rv_camera, field: &str| unsafe { ptr.as_ref() }.ok_or_else(|| Failure::null(&format!("{what}.{field}")));
        let cameras = [camera(calib(obs.calib_static, "calib_static")?), camera(calib(obs.calib_gripper, "calib_gripper")?)];
        let image = |i: usize, img: &rv_image, scratch: &mut [Vec<u8>; 2]| -> Result<Pixels, Failure> {
            let (field, role) = ROLES[i];
            let (span, row) = image_span(img).map_err(|e| e.named(img, &format!("{what}.{field}")))?;
            let cam = &cameras[i];
            cam.validate(role)?;
            cam.check_image(role, img.width, img.height)?;
            let stride = if img.stride == 0 { row } else { img.stride };
            if stride == row {
                return Ok(Pixels::Borrowed { data: img.data, len: span });
            }
            let mut copy = std::mem::take(&mut scratch[i]);
            copy.clear();
            copy.reserve(row * img.height);
            for y in 0..img.height {
                // SAFETY: row y lies inside the `span` bytes the caller promised.
                copy.extend_from_slice(unsafe { std::slice::from_raw_parts(img.data.add(y * stride), row) });
            }
            Ok(Pixels::Copied(copy))
        };
        let pixels = [image(0, &obs.rgb_static, scratch)?, image(1, &obs.rgb_gripper, scratch)?];
        if obs.robot_obs.is_null() {
            return Err(Failure::null(&format!("{what}.robot_obs")));
        }
        if obs.instruction_len > RV_MAX_INSTRUCTION_BYTES {
            return Err(Failure::invalid(
                &format!("{what}.instruction_len"),
                format!(
                    "{} bytes, at most RV_MAX_INSTRUCTION_BYTES = {RV_MAX_INSTRUCTION_BYTES} (the prompt keeps 32 tokens)",
                    obs.instruction_len
                ),
            ));
        }
        if obs.instruction.is_null() && obs.instruction_len > 0 {
            return Err(Failure::invalid(
                &format!("{what}.instruction"),
                format!("is NULL with instruction_len {} (NULL is only for an empty instruction)", obs.instruction_len),
            ));
        }
        let prepared =
            Self { cameras, pixels, robot_obs: obs.robot_obs, instruction: obs.instruction.cast(), instruction_len: obs.instruction_len };
        if let Err(e) = std::str::from_utf8(prepared.instruction_bytes()) {
            let at = e.valid_up_to();
            return Err(Failure::invalid(
                &format!("{what}.instruction"),
                format!(
                    "is not valid UTF-8 (invalid byte 0x{:02x} at offset {at} of {})",
                    prepared.instruction_bytes()[at],
                    obs.instruction_len
                ),
            ));
        }
        Ok(prepared)
    }

    fn instruction_bytes(&self) -> &[u8] {
        if self.instruction_len == 0 {
            return &[];
        }
        // SAFETY: non-NULL (checked in `new`), `instruction_len` bytes by the caller's promise.
        unsafe { std::slice::from_raw_parts(self.instruction, self.instruction_len) }
    }

    /// The runtime's observation, borrowing this one's buffers and the caller's memory.
    pub fn observation(&self) -> Result<Observation<'_>, Failure> {
        let image = |i: usize| -> Result<RgbImage<'_>, Failure> {
            let bytes: &[u8] = match &self.pixels[i] {
                // SAFETY: `len` bytes from `data`, checked in `new` by the caller's promise.
                Pixels::Borrowed { data, len } => unsafe { std::slice::from_raw_parts(*data, *len) },
                Pixels::Copied(v) => v,
            };
            let cam = &self.cameras[i];
            Ok(RgbImage::new(IMAGES[i], cam.width, cam.height, bytes).map_err(robouniview::Error::from)?)
        };
        // SAFETY: non-NULL (checked in `new`), 15 floats by the caller's promise.
        let robot_obs = unsafe { std::slice::from_raw_parts(self.robot_obs, RV_ROBOT_OBS_LEN) };
        // Checked in `new`.
        let instruction = std::str::from_utf8(self.instruction_bytes()).map_err(|_| Failure::internal("instruction: UTF-8"))?;
        Ok(Observation {
            rgb_static: image(0)?,
            rgb_gripper: image(1)?,
            calib_static: &self.cameras[0],
            calib_gripper: &self.cameras[1],
            robot_obs,
            instruction,
        })
    }

    /// Hand the copy buffers back for the next step.
    pub fn into_scratch(self, scratch: &mut [Vec<u8>; 2]) {
        for (slot, p) in scratch.iter_mut().zip(self.pixels) {
            if let Pixels::Copied(v) = p {
                *slot = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(data: &[u8], width: usize, height: usize, stride: usize) -> rv_image {
        rv_image { data: data.as_ptr(), width, height, stride }
    }

    #[test]
    fn spans_and_strides() {
        let buf = [0u8; 64];
        let err = |img: rv_image| image_span(&img).err().map(|e| e.named(&img, "img").message).unwrap_or_default();
        assert_eq!(image_span(&image(&buf, 2, 3, 0)).ok(), Some((18, 6)));
        assert_eq!(image_span(&image(&buf, 2, 3, 8)).ok(), Some((22, 6)));
        assert!(err(image(&buf, 2, 3, 5)).starts_with("img.stride: 5 bytes is shorter than a row"));
        assert!(err(image(&buf, usize::MAX / 2, 1, 0)).starts_with("img.width:"));
        assert!(err(image(&buf, 2, usize::MAX, 0)).contains("overflow the address space"));
        assert!(err(image(&buf, 0, 3, 0)).contains("must be > 0"));
        assert_eq!(err(rv_image { data: std::ptr::null(), width: 2, height: 2, stride: 0 }), "img.data: is NULL");
    }

    #[test]
    fn cameras_round_trip() {
        let cam = Camera::calvin_static();
        assert_eq!(camera(&to_c(&cam)), cam);
    }
}
