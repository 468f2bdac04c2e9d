//! Calibrations from CALVIN / PyBullet data, as the runtime computes them.

use robouniview::camera::Camera;

use crate::convert::to_c;
use crate::status::{guard, rv_status, Failure};
use crate::types::rv_camera;

/// `n` doubles at `ptr`, or an error naming `what`.
///
/// # Safety
/// `ptr` is NULL or points to `N` doubles.
unsafe fn doubles<const N: usize>(ptr: *const f64, what: &str) -> Result<[f64; N], Failure> {
    if ptr.is_null() {
        return Err(Failure::null(what));
    }
    // SAFETY: the caller's promise: N doubles.
    Ok(unsafe { std::ptr::read_unaligned(ptr.cast::<[f64; N]>()) })
}

/// Write `cam` to `out` after the checks a step makes (`RV_INVALID_ARGUMENT` naming the camera
/// otherwise).
///
/// # Safety
/// `out` is NULL or valid for writing an `rv_camera`.
unsafe fn write(cam: Camera, out: *mut rv_camera) -> Result<(), Failure> {
    // SAFETY: the caller's promise.
    let out = unsafe { out.as_mut() }.ok_or_else(|| Failure::null("out"))?;
    cam.validate("camera")?;
    *out = to_c(&cam);
    Ok(())
}

/// `*out` = the calibration of a CALVIN / PyBullet camera: `view_matrix` is the 16-value OpenGL
/// view matrix as PyBullet returns it (column-major), `fov_deg` the vertical field of view in
/// degrees, `width` x `height` the image size. E = `viewMatrix.reshape(4,4).T` with rows 1 and
/// 2 negated (OpenGL to OpenCV axes); K = [[f, 0, H/2], [0, f, H/2], [0, 0, 1]],
/// f = H / (2 tan(fov/2)).
///
/// # Safety
/// `view_matrix` is NULL or points to 16 doubles; `out` is NULL or valid for writing an
/// `rv_camera`.
#[no_mangle]
pub unsafe extern "C" fn rv_camera_from_calvin(
    view_matrix: *const f64,
    fov_deg: f64,
    width: usize,
    height: usize,
    out: *mut rv_camera,
) -> rv_status {
    guard("rv_camera_from_calvin", || {
        // SAFETY: the caller's promise.
        let vm = unsafe { doubles::<16>(view_matrix, "view_matrix")? };
        unsafe { write(Camera::from_calvin(&vm, fov_deg, width, height), out) }
    })
}

/// `*out` = the calibration of a camera at `eye` looking at `target` with `up` (3 doubles each,
/// world frame), as PyBullet's `computeViewMatrix` then `rv_camera_from_calvin`.
///
/// # Safety
/// `eye`, `target` and `up` are NULL or point to 3 doubles; `out` is NULL or valid for writing
/// an `rv_camera`.
#[no_mangle]
pub unsafe extern "C" fn rv_camera_look_at(
    eye: *const f64,
    target: *const f64,
    up: *const f64,
    fov_deg: f64,
    width: usize,
    height: usize,
    out: *mut rv_camera,
) -> rv_status {
    guard("rv_camera_look_at", || {
        // SAFETY: the caller's promise.
        let (eye, target, up) = unsafe { (doubles::<3>(eye, "eye")?, doubles::<3>(target, "target")?, doubles::<3>(up, "up")?) };
        unsafe { write(Camera::look_at(eye, target, up, fov_deg, width, height), out) }
    })
}

/// `*out` = CALVIN's static camera (`calvin_env` conf/cameras/static.yaml: fov 10, 200 x 200).
///
/// # Safety
/// `out` is NULL or valid for writing an `rv_camera`.
#[no_mangle]
pub unsafe extern "C" fn rv_camera_calvin_static(out: *mut rv_camera) -> rv_status {
    // SAFETY: the caller's promise.
    guard("rv_camera_calvin_static", || unsafe { write(Camera::calvin_static(), out) })
}
