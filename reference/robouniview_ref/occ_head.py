"""The occupancy decoder of the pre-training, ported from liufanfanlff/RoboUniview
``robouniview/models/occ_head.py`` (classes ``Upsample2d_3d`` and ``Decoder_3d``), layer for
layer, so that ``state_dict()`` keys equal the authors' (``Upsample2d_3d.*`` and
``occ_decoder.*`` under ``OccupancyHead``, the attribute names of the authors' ``MPTFlamingo``).
The only change: the sizes are arguments (the authors hard-code in_channels 1024, out_channels
128, z 10, 4 output channels) so a tiny configuration can be built.

How the authors run it (``robouniview_mpt.py``, ``_encode_multi_vision_UVformer_fusion``):
``uv_feat = self.uvformer(x, calib)`` is ``hs / valid_weight`` reshaped to [B, C, X, Y]
(before the sine position and the alignment layer); ``occ_feat, _ = self.Upsample2d_3d(uv_feat)``;
``self.occ = self.occ_decoder(occ_feat)`` of shape [B, 4, 4z, 4X, 4Y]; channel 0 is the
occupancy logit (``Balanced_BCE_loss``, binary cross-entropy with logits), 1..3 r, g, b
(L1 against the point colours / 255).
"""

import torch
from torch import nn


def _conv_bn(cin, cout, k=3):
    return [nn.Conv3d(cin, cout, kernel_size=k, padding=k // 2, bias=False), nn.BatchNorm3d(cout)]


class Upsample2d_3d(nn.Module):
    """``occ_head.Upsample2d_3d``: 1x1 conv to out_channels * z (+ BN), viewed as
    [C, Z, H, W]; a 3D conv pair; max-pool; a 3D conv triple at half resolution; trilinear x2
    (align_corners=True) plus the skip; a 3D conv pair plus its input."""

    def __init__(self, in_channels=1024, out_channels=128, z=10):
        super().__init__()
        self.out_channels = out_channels
        self.z = z
        c = out_channels
        self.Up2d_3d = nn.Sequential(
            nn.Conv2d(in_channels, c * z, kernel_size=1, padding=0, bias=False),
            nn.BatchNorm2d(c * z),
        )
        self.Conv3d_1 = nn.Sequential(*_conv_bn(c, c), nn.ReLU(inplace=True), *_conv_bn(c, c))
        self.MaxPool3d_1 = nn.MaxPool3d(2, stride=2)
        self.Conv3d_2 = nn.Sequential(
            *_conv_bn(c, 2 * c), nn.ReLU(inplace=True),
            *_conv_bn(2 * c, 2 * c), nn.ReLU(inplace=True),
            *_conv_bn(2 * c, c),
        )
        self.Upsample = nn.Upsample(scale_factor=2, mode="trilinear", align_corners=True)
        self.Conv3d_3 = nn.Sequential(*_conv_bn(c, c), nn.ReLU(inplace=True), *_conv_bn(c, c))

    def forward(self, x1, stages=None):
        x1 = self.Up2d_3d(x1)
        b, _, h, w = x1.shape
        x1 = x1.reshape(b, self.out_channels, self.z, h, w)  # "B (C Z) H W -> B C Z H W"
        if stages is not None:
            stages["up2d_3d"] = x1
        x1 = self.Conv3d_1(x1)
        x2 = self.MaxPool3d_1(x1)
        if stages is not None:
            stages["conv3d_1"], stages["maxpool"] = x1, x2
        x2 = self.Conv3d_2(x2)
        x3 = self.Upsample(x2) + x1
        x4 = self.Conv3d_3(x3) + x3
        if stages is not None:
            stages["conv3d_2"], stages["skip"], stages["unified_3d"] = x2, x3, x4
        return x4, x2


class Decoder_3d(nn.Module):
    """``occ_head.Decoder_3d``: a 3D conv pair, trilinear x2, a conv pair to in/2 channels,
    trilinear x2, conv to in/4 channels and a 1x1 conv (no BN, no bias) to out_channels. The
    commented-out layers of the authors' file are left out, as there."""

    def __init__(self, in_channels=128, out_channels=4):
        super().__init__()
        self.out_channels = out_channels
        self.in_channels = in_channels
        c = in_channels
        self.Conv3d_1 = nn.Sequential(*_conv_bn(c, c), nn.ReLU(inplace=True), *_conv_bn(c, c))
        self.Conv3d_2 = nn.Sequential(*_conv_bn(c, c // 2), nn.ReLU(inplace=True), *_conv_bn(c // 2, c // 2))
        self.Upsample = nn.Upsample(scale_factor=2, mode="trilinear", align_corners=True)
        self.Conv3d_3 = nn.Sequential(
            *_conv_bn(c // 2, c // 4), nn.ReLU(inplace=True),
            nn.Conv3d(c // 4, out_channels, kernel_size=1, padding=0, bias=False),
        )

    def forward(self, x1, stages=None):
        x1 = self.Conv3d_1(x1)
        x2 = self.Upsample(x1)
        x2 = self.Conv3d_2(x2)
        x3 = self.Upsample(x2)
        x3 = self.Conv3d_3(x3)
        if stages is not None:
            stages["decoder.conv3d_1"], stages["decoder.conv3d_2"] = x1, x2
        return x3


class OccupancyHead(nn.Module):
    """The two modules under the authors' attribute names of ``MPTFlamingo``."""

    def __init__(self, in_channels=1024, channels=128, z=10, out_channels=4):
        super().__init__()
        self.Upsample2d_3d = Upsample2d_3d(in_channels, channels, z)
        self.occ_decoder = Decoder_3d(channels, out_channels)

    def forward(self, uv_feat, stages=None):
        """uv_feat [B, C, X, Y] (the UVFormer output before the alignment layer) ->
        [B, out_channels, 4z, 4X, 4Y]."""
        occ_feat, _ = self.Upsample2d_3d(uv_feat, stages)
        return self.occ_decoder(occ_feat, stages)
