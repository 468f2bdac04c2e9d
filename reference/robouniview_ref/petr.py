"""The gripper camera's PETR position embedding (docs/model.md §5), ported from
liufanfanlff/RoboUniview robouniview/models/transformers/petr.py and the ``deproject`` /
``inverse_sigmoid`` helpers of robouniview/models/transformers/transformer_utils.py.

What the authors' code computes (robouniview_mpt.py, _encode_multi_vision_UVformer_fusion):
the gripper extrinsic handed to PETR is ``E_gripper @ inv(state_matrix)`` and at evaluation
``state_matrix`` is the gripper extrinsic itself (eval_utils.py passes gripper_extrinsic_matrix
twice), so PETR sees the identity pose: the deprojected points are in the gripper camera's own
(OpenCV) frame. PETR also hard-codes the camera as 84 x 84 pixels with fov 75 degrees
(``cam(..., 84, 84, 75)``) and deprojects integer pixel coordinates u, v = 0..83 around the
centre ``width // 2``. The result is a constant of the model.
"""

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def inverse_sigmoid(x, eps=1e-5):
    x = x.clamp(min=0, max=1)
    x1 = x.clamp(min=eps)
    x2 = (1 - x).clamp(min=eps)
    return torch.log(x1 / x2)


def deproject(view_matrix, height, width, fov, depth):
    """transformer_utils.deproject for a constant depth image: world points [3, H*W] of the
    pixels (u, v) (row-major, v outer), OpenGL camera convention, T_world_cam = inv(view)."""
    depth_img = np.ones((height, width)) * depth
    h, w = depth_img.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    u, v = u.ravel(), v.ravel()
    T_world_cam = np.linalg.inv(np.array(view_matrix))
    z = depth_img[v, u]
    foc = height / (2 * np.tan(np.deg2rad(fov) / 2))
    x = (u - width // 2) * z / foc
    y = -(v - height // 2) * z / foc
    z = -z
    ones = np.ones_like(z)
    cam_pos = np.stack([x, y, z, ones], axis=0)
    world_pos = T_world_cam @ cam_pos
    return world_pos[:3]


def petr_coords(view_matrices, depths, position_range, img_h, img_w, fov):
    """PETR.position_embeding up to the interpolation input: float64 [B, 3*D, img_h, img_w],
    channel = depth * 3 + axis, each axis normalised by position_range."""
    r = position_range
    coords3ds = []
    for vm in view_matrices:
        coords3d = []
        for depth in depths:
            c = deproject(vm, img_h, img_w, fov, depth).transpose(1, 0)
            c = np.reshape(c, (img_h, img_w, 3))
            c[..., 0:1] = (c[..., 0:1] - r[0]) / (r[3] - r[0])
            c[..., 1:2] = (c[..., 1:2] - r[1]) / (r[4] - r[1])
            c[..., 2:3] = (c[..., 2:3] - r[2]) / (r[5] - r[2])
            coords3d.append(c)
        coords3ds.append(np.concatenate(coords3d, axis=-1))
    return torch.from_numpy(np.array(coords3ds)).permute(0, 3, 1, 2)


class PETR(nn.Module):
    def __init__(self, hidden_dim=1024, depth_step=0.05, depth_num=4, depth_start=0.05,
                 position_range=(-0.2, -0.2, -0.05, 0.2, 0.2, 0.3), pe_hidden=None):
        super().__init__()
        self.embed_dims = hidden_dim
        self.depth_step = depth_step
        self.depth_num = depth_num
        self.position_dim = 3 * depth_num
        self.position_range = list(position_range)
        self.depth_start = depth_start
        pe_hidden = hidden_dim * 4 if pe_hidden is None else pe_hidden  # upstream: embed_dims*4
        self.adapt_pos3d = nn.Sequential(
            nn.Conv2d(hidden_dim, hidden_dim, kernel_size=1, stride=1, padding=0),
            nn.ReLU(),
            nn.Conv2d(hidden_dim, hidden_dim, kernel_size=1, stride=1, padding=0),
        )
        self.position_encoder = nn.Sequential(
            nn.Conv2d(self.position_dim, pe_hidden, kernel_size=1, stride=1, padding=0),
            nn.ReLU(),
            nn.Conv2d(pe_hidden, hidden_dim, kernel_size=1, stride=1, padding=0),
        )

    def depths(self):
        # upstream: self.depth_start + (depth_index * self.depth_step), in float64, which is
        # [0.05, 0.1, 0.15000000000000002, 0.2] for the paper values; a configuration that
        # lists the depths (``depth_list``) is taken as written.
        if getattr(self, "depth_list", None) is not None:
            return list(self.depth_list)
        return [self.depth_start + (i * self.depth_step) for i in range(self.depth_num)]

    def coords(self, img_feats, view_matrices, img_h=84, img_w=84, fov=75):
        """The 12-channel input of position_encoder: [B, 3*D, H, W] float32 after
        bilinear resizing (align_corners=False, in float64) and inverse_sigmoid."""
        B, C, H, W = img_feats.shape
        c = petr_coords(view_matrices, self.depths(), self.position_range, img_h, img_w, fov)
        c = F.interpolate(c, (H, W), mode='bilinear')
        return inverse_sigmoid(c.float())

    def forward(self, img_feats, view_matrices, pos, img_h=84, img_w=84, fov=75):
        """img_feats [B, C, G, G] (only its shape is used), view_matrices: one 4x4 OpenGL view
        matrix per batch item (the authors: (E_gripper @ inv(state_matrix)) with rows 1, 2
        negated), pos: the sine embedding [B, C, G, G]. Returns pe [B, C, G, G]."""
        coords_position_embeding = self.position_encoder(self.coords(img_feats, view_matrices, img_h, img_w, fov))
        return coords_position_embeding + self.adapt_pos3d(pos)
