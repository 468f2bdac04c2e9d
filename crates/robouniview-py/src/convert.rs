//! Python values to the runtime's inputs. Every error names the argument (and the camera) it is
//! about: `TypeError` for a value of the wrong kind, `ValueError` for a wrong dtype or shape.

use numpy::prelude::*;
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayDyn, PyReadonlyArray3, PyUntypedArray};
use pyo3::prelude::*;

use crate::errors::{bad_input, bad_type};

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into())
}

fn shape_text(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    format!("({})", parts.join(", "))
}

fn dtype_text(a: &Bound<'_, PyUntypedArray>) -> String {
    a.dtype().str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into())
}

/// A matrix of `R` x `C` numbers from a numpy array (any float or int dtype) or nested sequences.
pub fn matrix<const R: usize, const C: usize>(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<[[f64; C]; R]> {
    let rows: Vec<Vec<f64>> = match obj.cast::<PyArray2<f64>>() {
        // Fast path: a float64 array, read without creating Python objects per element.
        Ok(a) => {
            let ro = a.try_readonly().map_err(|e| bad_input(what, e))?;
            ro.as_array().rows().into_iter().map(|r| r.to_vec()).collect()
        }
        Err(_) => match obj.extract::<Vec<Vec<f64>>>() {
            Ok(rows) => rows,
            Err(_) => {
                if let Ok(a) = obj.cast::<PyUntypedArray>() {
                    return Err(bad_input(
                        what,
                        format!("expected a {R}x{C} matrix of numbers, got a {} array of shape {}", dtype_text(a), shape_text(a.shape())),
                    ));
                }
                return Err(bad_type(what, format!("expected a {R}x{C} matrix (numpy array or nested sequences), got {}", type_name(obj))));
            }
        },
    };
    if rows.len() != R || rows.iter().any(|r| r.len() != C) {
        let cols: Vec<String> = rows.iter().map(|r| r.len().to_string()).collect();
        return Err(bad_input(what, format!("expected a {R}x{C} matrix, got {} rows of {} values", rows.len(), cols.join("/"))));
    }
    let mut m = [[0f64; C]; R];
    for (dst, src) in m.iter_mut().zip(&rows) {
        dst.copy_from_slice(src);
    }
    Ok(m)
}

/// `N` numbers from a flat sequence (a PyBullet tuple), a 1-D array, or a 2-D array read row by
/// row (`np.reshape(x, (4, 4))` of a PyBullet view matrix gives back the same 16 values).
pub fn numbers<const N: usize>(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<[f64; N]> {
    let flat: Vec<f64> = if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        a.try_readonly().map_err(|e| bad_input(what, e))?.as_array().iter().copied().collect()
    } else if let Ok(v) = obj.extract::<Vec<f64>>() {
        v
    } else if let Ok(rows) = obj.extract::<Vec<Vec<f64>>>() {
        rows.into_iter().flatten().collect()
    } else if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Err(bad_input(what, format!("expected {N} numbers, got a {} array of shape {}", dtype_text(a), shape_text(a.shape()))));
    } else {
        return Err(bad_type(what, format!("expected {N} numbers (a sequence or numpy array), got {}", type_name(obj))));
    };
    flat.as_slice().try_into().map_err(|_| bad_input(what, format!("expected {N} numbers, got {}", flat.len())))
}

/// An image's pixels: borrowed from a C-contiguous array, copied otherwise.
pub enum Pixels<'py> {
    Borrowed(PyReadonlyArray3<'py, u8>),
    Copied(Vec<u8>),
}

impl Pixels<'_> {
    pub fn bytes(&self) -> &[u8] {
        match self {
            // `image` only builds `Borrowed` for C-contiguous arrays.
            Pixels::Borrowed(a) => a.as_slice().unwrap_or(&[]),
            Pixels::Copied(v) => v,
        }
    }
}

/// An RGB image, numpy uint8 `[H, W, 3]`: (width, height, pixels).
pub fn image<'py>(what: &str, obj: &Bound<'py, PyAny>) -> PyResult<(usize, usize, Pixels<'py>)> {
    let Ok(untyped) = obj.cast::<PyUntypedArray>() else {
        return Err(bad_type(what, format!("expected a numpy.ndarray of dtype uint8 and shape [H, W, 3], got {}", type_name(obj))));
    };
    let shape = untyped.shape();
    if shape.len() != 3 || shape[2] != 3 {
        return Err(bad_input(what, format!("shape {}, expected [H, W, 3] (RGB)", shape_text(shape))));
    }
    let Ok(a) = obj.cast::<PyArray3<u8>>() else {
        return Err(bad_input(what, format!("dtype {}, expected uint8", dtype_text(untyped))));
    };
    let (height, width) = (shape[0], shape[1]);
    let ro = a.try_readonly().map_err(|e| bad_input(what, e))?;
    if ro.as_slice().is_ok() {
        return Ok((width, height, Pixels::Borrowed(ro)));
    }
    // Strided (calvin_env's `rgb[:, :, :3]` of an RGBA buffer, a crop, a flipped view): one copy
    // into row-major order (`assign` walks the strides an axis at a time, faster than `iter`).
    let view = ro.as_array();
    let mut copied = numpy::ndarray::Array3::<u8>::zeros(view.raw_dim());
    copied.assign(&view);
    let (copied, _) = copied.into_raw_vec_and_offset();
    Ok((width, height, Pixels::Copied(copied)))
}

/// CALVIN `robot_obs`: a 1-D float32 or float64 array, or a sequence of numbers. The length is
/// checked by the runtime (it names the expected 15).
pub fn robot_obs(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<f32>> {
    if let Ok(untyped) = obj.cast::<PyUntypedArray>() {
        if untyped.ndim() != 1 {
            return Err(bad_input(what, format!("shape {}, expected a 1-D array [15]", shape_text(untyped.shape()))));
        }
        if let Ok(a) = obj.cast::<PyArray1<f32>>() {
            return Ok(a.try_readonly().map_err(|e| bad_input(what, e))?.as_array().to_vec());
        }
        if let Ok(a) = obj.cast::<PyArray1<f64>>() {
            return Ok(a.try_readonly().map_err(|e| bad_input(what, e))?.as_array().iter().map(|&v| v as f32).collect());
        }
        return Err(bad_input(what, format!("dtype {}, expected float32 or float64", dtype_text(untyped))));
    }
    match obj.extract::<Vec<f64>>() {
        Ok(v) => Ok(v.into_iter().map(|x| x as f32).collect()),
        Err(_) => {
            Err(bad_type(what, format!("expected a numpy float32/float64 array [15] or a sequence of numbers, got {}", type_name(obj))))
        }
    }
}

/// The instruction: a `str` (`TypeError` otherwise). A `str` that is not valid Unicode text (a
/// lone surrogate, e.g. from `surrogateescape` decoding) is a `ValueError`: it is the right kind
/// of value with unusable contents.
pub fn instruction(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<String> {
    let Ok(text) = obj.cast::<pyo3::types::PyString>() else {
        return Err(bad_type(what, format!("expected a str, got {}", type_name(obj))));
    };
    text.to_cow()
        .map(|t| t.into_owned())
        .map_err(|_| bad_input(what, "not valid Unicode text (it holds a lone surrogate, which UTF-8 cannot encode)"))
}
