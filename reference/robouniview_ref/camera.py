"""CALVIN camera helpers and the UVFormer reference points (docs/model.md §3), float64 numpy.

Follows ``robouniview/eval/eval_utils.py`` (calibration from the CALVIN cameras) and
``robouniview/models/transformers/transformer_utils.py`` (``create_uv_grid``,
``project_grid_image``, ``get_undistorted_point``, ``get_distorted_point``) of the authors'
code. The OpenCV calls of ``project_grid_image`` (zero distortion) are written out as the
float64 arithmetic OpenCV performs; ``project_grid_image_cv2`` is the authors' function with
the real OpenCV calls, used to check that arithmetic bit for bit when OpenCV is installed.
"""

import numpy as np

# --------------------------------------------------------------------------------------------
# Calibration (eval_utils.py, ModelWrapper.step)
# --------------------------------------------------------------------------------------------
_FLIP = np.array([[1, 1, 1, 1], [-1, -1, -1, -1], [-1, -1, -1, -1], [1, 1, 1, 1]], np.float64)


def look_at_view_matrix(eye, target, up) -> np.ndarray:
    """pybullet.computeViewMatrix(eye, target, up): a 16-float OpenGL view matrix, column-major
    (the form CALVIN's cameras hold in ``viewMatrix``). pybullet computes it in float32, so the
    values are rounded to float32 (kept as float64)."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    u = up / np.linalg.norm(up)
    s = np.cross(f, u)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)  # row-major world -> OpenGL camera (x right, y up, looking along -z)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[0, 3], m[1, 3], m[2, 3] = -s @ eye, -u @ eye, f @ eye
    return m.T.reshape(16).astype(np.float32).astype(np.float64)


def extrinsic_from_view_matrix(view_matrix) -> np.ndarray:
    """E = viewMatrix.reshape(4,4).T with rows 1 and 2 negated: world -> OpenCV camera."""
    vm = np.asarray(view_matrix, np.float64)
    assert vm.shape == (16,)
    return vm.reshape((4, 4)).T * _FLIP


def view_matrix_from_extrinsic(E) -> np.ndarray:
    """The inverse of ``extrinsic_from_view_matrix`` (4x4 row-major OpenGL view matrix)."""
    return np.asarray(E, np.float64) * _FLIP


def intrinsic_from_fov(fov_deg: float, height: int) -> np.ndarray:
    """K = [[f, 0, H/2], [0, f, H/2], [0, 0, 1]], f = H / (2 tan(fov/2)), fov in degrees."""
    f = height / (2 * np.tan(np.deg2rad(fov_deg) / 2))
    return np.array([[f, 0.0, height / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# Unified-view grid (create_uv_grid with rotate = true)
# --------------------------------------------------------------------------------------------
def uv_range_from_pc_range(pc_range):
    """pc_range [x_min, y_min, z_min, x_max, y_max, z_max] -> the authors' uv_range
    [-front, back, -left, right, z_min, z_max] (``rotate: true`` in robouniview_finetune.yaml,
    PreProcessing front = back = left = right = 0.5, ref_z_range [0.3, 0.8])."""
    x0, y0, z0, x1, y1, z1 = pc_range
    return [x0, x1, y0, y1, z0, z1]


def create_uv_grid(uv_range, resolution) -> np.ndarray:
    """transformer_utils.create_uv_grid, verbatim: [X, Y, Z, 4] homogeneous world points."""
    uv_shape = [np.round((s - e) / r).astype(np.int_)
                for s, e, r in zip(uv_range[::2], uv_range[1::2], resolution)]
    x = np.linspace(uv_range[0] - resolution[0] / 2, uv_range[1] + resolution[0] / 2, abs(uv_shape[0]))
    y = np.linspace(uv_range[2] - resolution[1] / 2, uv_range[3] + resolution[1] / 2, abs(uv_shape[1]))
    z = np.linspace(uv_range[4] - resolution[2] / 2, uv_range[5] + resolution[2] / 2, abs(uv_shape[2]))
    uv_grid_y, uv_grid_x = np.meshgrid(y, x)
    uv_grid = []
    for h in z:
        z_grid = np.ones_like(uv_grid_x) * h
        uv_grid.append(np.stack((uv_grid_x, uv_grid_y, z_grid), axis=2))
    uv_grid = np.array(uv_grid).transpose(1, 2, 0, 3)
    scalar_grid = np.expand_dims(np.ones_like(uv_grid[..., 0]), 3)
    return np.concatenate((uv_grid, scalar_grid), axis=3)


# --------------------------------------------------------------------------------------------
# OpenCV's zero-distortion round trips, written out (checked bitwise against cv2)
# --------------------------------------------------------------------------------------------
def project_roundtrip(u, v, K):
    """get_distorted_point: (u - cx) / fx in numpy, then cv2.projectPoints with zero rvec, tvec
    and distortion, which computes x * fx + cx. Result: fx * ((u - cx) / fx) + cx."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return ((u - cx) / fx) * fx + cx, ((v - cy) / fy) * fy + cy


def undistort_roundtrip(u, K):
    """get_undistorted_point (cv2.undistortPoints, zero distortion, P = K) on the x coordinate:
    OpenCV multiplies by the reciprocal, (u - cx) * (1 / fx), then fx * x + cx."""
    fx, cx = K[0, 0], K[0, 2]
    return fx * ((u - cx) * (1.0 / fx)) + cx


def undistort_bounds(K, width):
    """project_grid_image's x bounds: the undistorted x of the image columns 0 and ``width``
    (min / max over the rows, which do not change them)."""
    return undistort_roundtrip(np.float64(0.0), K), undistort_roundtrip(np.float64(width), K)


# --------------------------------------------------------------------------------------------
# Reference points (project_grid_image + DeformableTransformer.generate_reference_points)
# --------------------------------------------------------------------------------------------
def project_grid(uv_grid, K, E):
    """p = K (E X)[:3] for every grid point, with np.dot as the authors do: [3, X*Y*Z]."""
    pt3d = uv_grid.transpose((3, 0, 1, 2)).reshape(4, -1)
    return np.dot(K, np.dot(E, pt3d)[:3])


def project_grid_image(uv_grid, K, E, height, width):
    """The authors' project_grid_image with zero distortion, OpenCV written out.

    Returns a dict of [X, Y, Z] (or [X, Y, Z, 2]) arrays: ``p`` (K E X), ``uv`` (p0/p2, p1/p2),
    ``uv_rt`` (after the projectPoints round trip), ``pix`` (uv_rt truncated toward zero, as
    ``astype(int)``), ``valid`` and ``behind`` (p2 <= 0)."""
    shape = uv_grid.shape[:3]
    p = project_grid(uv_grid, K, E)
    scale = p[2]
    valid = (p[2, :] > 0) * (scale > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = p[0] / scale, p[1] / scale
    umin, umax = undistort_bounds(K, width)
    ur, vr = project_roundtrip(u, v, K)
    und_valid = (umin < u) * (u < umax)
    x_valid = (0 < ur) * (ur < width)
    y_valid = (0 < vr) * (vr < height)
    valid = x_valid * y_valid * valid * und_valid
    with np.errstate(invalid="ignore"):
        pix = np.stack([ur, vr], -1).astype(int)  # garbage where not finite; those are invalid
    return {
        "p": p.T.reshape(*shape, 3),
        "uv": np.stack([u, v], -1).reshape(*shape, 2),
        "uv_rt": np.stack([ur, vr], -1).reshape(*shape, 2),
        "pix": pix.reshape(*shape, 2),
        "valid": valid.reshape(shape).astype(bool),
        "behind": (p[2] <= 0).reshape(shape),
    }


def project_grid_image_cv2(uv_grid, intrinsic, extrinsic, distortion, height, width):
    """transformer_utils.project_grid_image verbatim, with the real OpenCV calls
    (``np.float_`` replaced by ``np.float64``, gone in numpy 2). Returns (dist_cam_pt int,
    valid int, the float dist_cam_pt before astype(int))."""
    import cv2

    def get_undistorted_point(point, cameraMatrix, distCoeffs):
        pts = np.array(point).reshape((-1, 1, 2)).astype(np.float64)
        undistorted_pts = cv2.undistortPoints(pts, cameraMatrix, distCoeffs, P=cameraMatrix)
        return np.squeeze(undistorted_pts)

    def get_distorted_point(point, cameraMatrix, distCoeffs):
        pts = np.array(point).reshape((-1, 1, 2)).astype(np.float64)
        rtemp = ttemp = np.array([0, 0, 0], dtype='float32')
        pts[:, :, 0] = (pts[:, :, 0] - cameraMatrix[0, 2]) / cameraMatrix[0, 0]
        pts[:, :, 1] = (pts[:, :, 1] - cameraMatrix[1, 2]) / cameraMatrix[1, 1]
        pts_3d = cv2.convertPointsToHomogeneous(pts)
        distorted_pts, _ = cv2.projectPoints(pts_3d, rtemp, ttemp, cameraMatrix, distCoeffs)
        return np.squeeze(distorted_pts)

    uv_shape = uv_grid.shape[:3]
    pt3d = uv_grid.transpose((3, 0, 1, 2)).reshape(4, -1)
    undist_cam_pt = np.dot(intrinsic, np.dot(extrinsic, pt3d)[:3])
    depth_valid = undist_cam_pt[2, :] > 0
    scale = undist_cam_pt[2]
    scale_valid = scale > 0
    valid = depth_valid * scale_valid

    img_pts = np.arange(height)
    img_pts = np.vstack((np.zeros_like(img_pts), img_pts)).T
    undistorted_img_pts = get_undistorted_point(img_pts, intrinsic, distortion)
    undistorted_img_pts_min = undistorted_img_pts[:, 0].min()

    img_pts = np.arange(height)
    img_pts = np.vstack((np.ones_like(img_pts) * width, img_pts)).T
    undistorted_img_pts = get_undistorted_point(img_pts, intrinsic, distortion)
    undistorted_img_pts_max = undistorted_img_pts[:, 0].max()

    with np.errstate(divide="ignore", invalid="ignore"):
        undist_cam_pt = np.array([undist_cam_pt[0] / scale, undist_cam_pt[1] / scale])
    undist_cam_pt = undist_cam_pt.transpose()
    dist_cam_pt = get_distorted_point(undist_cam_pt, intrinsic, distortion)

    with np.errstate(invalid="ignore"):
        undistorted_cam_pt_valid = (undistorted_img_pts_min < undist_cam_pt[:, 0]) * \
                                   (undist_cam_pt[:, 0] < undistorted_img_pts_max)
        x_valid = (0 < dist_cam_pt[:, 0]) * (dist_cam_pt[:, 0] < width)
        y_valid = (0 < dist_cam_pt[:, 1]) * (dist_cam_pt[:, 1] < height)
    valid = x_valid * y_valid * valid * undistorted_cam_pt_valid
    valid = valid.reshape(uv_shape[0], uv_shape[1], uv_shape[2]).astype(int)
    raw = dist_cam_pt.reshape(uv_shape[0], uv_shape[1], uv_shape[2], -1)
    with np.errstate(invalid="ignore"):
        dist_cam_pt = raw.astype(int)
    return dist_cam_pt, valid, raw


def reference_points(cams, uv_grid):
    """DeformableTransformer.generate_reference_points (one input feature level).

    ``cams``: list of dicts with ``E``, ``K``, ``width``, ``height`` in the authors' camera order
    (static, gripper). Returns ``ref`` [Q, L, 2] float64 ((x, y) = truncated pixel / image size,
    -99 where invalid; the model casts it to float32), ``valid`` [Q, L] bool, ``valid_weight``
    [Q] int64 (at least 1) and the per-camera projections. Q = i * Y + j for grid point
    (x_i, y_j); level l = z * len(cams) + cam."""
    X, Y, Z = uv_grid.shape[:3]
    ncam = len(cams)
    ref = np.empty((X, Y, Z, ncam, 2))
    valid = np.empty((X, Y, Z, ncam), bool)
    proj = []
    for c, cam in enumerate(cams):
        pr = project_grid_image(uv_grid, cam["K"], cam["E"], cam["height"], cam["width"])
        pt = pr["pix"].astype(float)
        pt[..., 0] = pt[..., 0] / cam["width"]
        pt[..., 1] = pt[..., 1] / cam["height"]
        ref[..., c, :] = pt
        valid[..., c] = pr["valid"]
        proj.append(pr)
    ref = ref.reshape(X * Y, Z * ncam, 2)
    valid = valid.reshape(X * Y, Z * ncam)
    ref = np.where(valid[..., None], ref, -99.0)
    valid_weight = np.maximum(valid.sum(1), 1).astype(np.int64)
    return {"ref": ref, "valid": valid, "valid_weight": valid_weight, "proj": proj}
