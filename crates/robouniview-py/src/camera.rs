//! `robouniview.Camera`: a calibration, the same conventions as `robouniview::camera::Camera`.

use numpy::PyArray2;
use pyo3::prelude::*;
use robouniview::camera::Camera;

use crate::convert::{matrix, numbers};
use crate::errors::{bad_input, to_py};

/// A camera calibration: extrinsic E (world -> camera, OpenCV axes: x right, y down, z forward,
/// 4x4, metres), intrinsic K (3x3, pixels of the image as captured, zero distortion) and the image
/// size the calibration is for. Pass one per camera to every `Policy.step`: the gripper camera
/// moves with the arm.
#[pyclass(name = "Camera", module = "robouniview", frozen, eq)]
#[derive(Clone, PartialEq)]
pub struct PyCamera {
    pub inner: Camera,
}

fn size(what: &str, v: i64) -> PyResult<usize> {
    usize::try_from(v).map_err(|_| bad_input(what, format!("{v} is negative")))
}

#[pymethods]
impl PyCamera {
    /// Camera(extrinsic, intrinsic, width, height): a 4x4 and a 3x3 matrix (numpy arrays or nested
    /// sequences of numbers) and the image size in pixels. Checked at each step (`validate`).
    #[new]
    #[pyo3(signature = (extrinsic, intrinsic, width, height))]
    fn new(extrinsic: &Bound<'_, PyAny>, intrinsic: &Bound<'_, PyAny>, width: i64, height: i64) -> PyResult<Self> {
        Ok(Self {
            inner: Camera {
                extrinsic: matrix::<4, 4>("camera extrinsic", extrinsic)?,
                intrinsic: matrix::<3, 3>("camera intrinsic", intrinsic)?,
                width: size("camera width", width)?,
                height: size("camera height", height)?,
            },
        })
    }

    /// From CALVIN / PyBullet: the 16-value OpenGL view matrix as PyBullet returns it
    /// (`computeViewMatrix`, column-major), the vertical field of view in degrees and the image
    /// size. E = reshape(view_matrix, (4, 4)).T with rows 1 and 2 negated (OpenGL -> OpenCV axes),
    /// K = [[f, 0, H/2], [0, f, H/2], [0, 0, 1]] with f = H / (2 tan(fov / 2)): what the authors'
    /// CALVIN evaluation builds.
    #[staticmethod]
    #[pyo3(signature = (view_matrix, fov, width, height))]
    fn from_calvin(view_matrix: &Bound<'_, PyAny>, fov: f64, width: i64, height: i64) -> PyResult<Self> {
        let vm = numbers::<16>("view matrix", view_matrix)?;
        Ok(Self { inner: Camera::from_calvin(&vm, fov, size("camera width", width)?, size("camera height", height)?) })
    }

    /// PyBullet's `computeViewMatrix(eye, target, up)` (rounded to float32 as PyBullet does),
    /// then `from_calvin`.
    #[staticmethod]
    #[pyo3(signature = (eye, target, up, fov, width, height))]
    fn look_at(
        eye: &Bound<'_, PyAny>,
        target: &Bound<'_, PyAny>,
        up: &Bound<'_, PyAny>,
        fov: f64,
        width: i64,
        height: i64,
    ) -> PyResult<Self> {
        let (eye, target, up) = (numbers::<3>("eye", eye)?, numbers::<3>("target", target)?, numbers::<3>("up", up)?);
        Ok(Self { inner: Camera::look_at(eye, target, up, fov, size("camera width", width)?, size("camera height", height)?) })
    }

    /// CALVIN's static camera (fov 10 degrees, 200 x 200).
    #[staticmethod]
    fn calvin_static() -> Self {
        Self { inner: Camera::calvin_static() }
    }

    /// A gripper camera pose above the table (fov 75 degrees, 84 x 84), for examples and tests.
    #[staticmethod]
    fn example_gripper() -> Self {
        Self { inner: Camera::example_gripper() }
    }

    /// Raise ValueError naming `role` ("static", "gripper") if the calibration would give garbage:
    /// NaN or Inf, an empty image, a singular K, a bottom row of E other than [0, 0, 0, 1], a
    /// rotation that is not orthonormal. `Policy.step` runs the same checks.
    #[pyo3(signature = (role = "camera".to_string()))]
    fn validate(&self, role: String) -> PyResult<()> {
        self.inner.validate(&role).map_err(to_py)
    }

    /// E, float64 [4, 4] (a copy).
    #[getter]
    fn extrinsic<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let rows: Vec<Vec<f64>> = self.inner.extrinsic.iter().map(|r| r.to_vec()).collect();
        PyArray2::from_vec2(py, &rows).map_err(|e| bad_input("camera extrinsic", e))
    }

    /// K, float64 [3, 3] (a copy).
    #[getter]
    fn intrinsic<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let rows: Vec<Vec<f64>> = self.inner.intrinsic.iter().map(|r| r.to_vec()).collect();
        PyArray2::from_vec2(py, &rows).map_err(|e| bad_input("camera intrinsic", e))
    }

    #[getter]
    fn width(&self) -> usize {
        self.inner.width
    }

    #[getter]
    fn height(&self) -> usize {
        self.inner.height
    }

    fn __repr__(&self) -> String {
        let k = &self.inner.intrinsic;
        let e = &self.inner.extrinsic;
        format!(
            "Camera({}x{}, fx={:.4}, fy={:.4}, cx={:.4}, cy={:.4}, t=[{:.4}, {:.4}, {:.4}])",
            self.inner.width, self.inner.height, k[0][0], k[1][1], k[0][2], k[1][2], e[0][3], e[1][3], e[2][3]
        )
    }
}
