"""Sparse residual 3D U-Net (the paper's ResUNet3D, on spconv 2.x): ``SparseResUNet(xyz) -> features``.

Points in the world frame (metres) are voxelised on one grid and every point gets its voxel's
L2-normalised feature, so a dense-voxel or point-based backbone could replace it behind the same call.
One implementation: spconv is a hard requirement, so a second, hand-written one could never run.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policy.config import UFONetConfig

_COORD_BITS = 18  # per axis, after shifting to non-negative: ~500 m at 2 mm; 9 bits left for the batch


def _encode(coords: np.ndarray) -> np.ndarray:
    """(M, 4) int64 [batch, i, j, k] with i, j, k in [0, 2**18) -> (M,) int64 keys, order-preserving."""
    b, i, j, k = coords.T
    return ((b << _COORD_BITS | i) << _COORD_BITS | j) << _COORD_BITS | k


def voxelise(xyz: torch.Tensor, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Batch of clouds -> unique voxels and the voxel of every point.

    Args:
        xyz: (B, N, 3) world frame, metres.
    Returns:
        coords (M, 4) int64 [batch, i, j, k] sorted, shifted per cloud to start at 0;
        point_voxel (B * N,) int64 row of coords holding each point.
    """
    b_count, n_count, _ = xyz.shape
    pts = xyz.detach().cpu().numpy().astype(np.float64)
    grid = np.floor((pts - pts.min(axis=1, keepdims=True)) / voxel_size).astype(np.int64)  # (B, N, 3)
    if grid.max(initial=0) >= (1 << _COORD_BITS) - 8 or b_count >= 1 << 9:
        raise ValueError(f"batch of {b_count} clouds spanning {grid.max() * voxel_size:.0f} m exceeds the "
                         f"voxel key ({1 << 9} clouds, {(1 << _COORD_BITS) * voxel_size:.0f} m)")
    batch = np.repeat(np.arange(b_count, dtype=np.int64), n_count)[:, None]
    full = np.concatenate([batch, grid.reshape(-1, 3)], axis=1)  # (B*N, 4)
    _, first, point_voxel = np.unique(_encode(full), return_index=True, return_inverse=True)
    return full[first], point_voxel.reshape(-1)


def patch_spconv_for_cpu() -> None:
    """spconv 2.3.8 asks ``torch.cuda.current_stream()`` for a stream in the backward of its inverse
    convolution, which raises on a CPU-only torch. Stream 0 is what its CPU kernels expect. This is
    the only place the workaround lives; tests/policy/test_backbone.py says when it is obsolete."""
    if torch.cuda.is_available():
        return
    from spconv.pytorch import cppcore, ops

    cppcore.get_current_stream = _cpu_stream
    ops.get_current_stream = _cpu_stream


def _cpu_stream() -> int:
    return 0


def quiet_fx_tracing_notice() -> None:
    """spconv's ``SparseConvTensor`` asks torch.fx whether it is being traced, and torch logs, once
    per process, that the question is deprecated for spconv to change: nothing a FoldLoop user can
    act on (``make demo`` printed it 6 times). Only that one message is filtered out."""
    fx_log = logging.getLogger("torch.fx._symbolic_trace")
    if not any(f is _not_fx_tracing_notice for f in fx_log.filters):
        fx_log.addFilter(_not_fx_tracing_notice)


def _not_fx_tracing_notice(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("is_fx_tracing will return true")


class SpconvKit:
    """spconv modules; layers of one level share an ``indice_key`` so their kernel maps are reused."""

    def __init__(self) -> None:
        patch_spconv_for_cpu()
        quiet_fx_tracing_notice()
        import spconv.pytorch as spconv

        self.sp = spconv

    def subm(self, cin: int, cout: int, kernel: int, level: int) -> nn.Module:
        return self.sp.SubMConv3d(cin, cout, kernel, bias=False, indice_key=f"subm{level}k{kernel}")

    def down(self, cin: int, cout: int, level: int) -> nn.Module:
        return self.sp.SparseConv3d(cin, cout, 2, stride=2, bias=False, indice_key=f"down{level}")

    def up(self, cin: int, cout: int, level: int) -> nn.Module:
        return self.sp.SparseInverseConv3d(cin, cout, 2, bias=False, indice_key=f"down{level - 1}")

    def sparse_input(self, features: torch.Tensor, coords: np.ndarray, batch_size: int, levels: int):
        shape = (coords[:, 1:].max(axis=0) + 2 ** levels).tolist()
        indices = torch.from_numpy(coords.astype(np.int32))
        return self.sp.SparseConvTensor(features, indices, shape, batch_size)


def _norm_relu(bn: nn.BatchNorm1d, x, relu: bool = True):
    f = bn(x.features)
    return x.replace_feature(F.relu(f) if relu else f)


class ResidualBlock(nn.Module):
    """conv-BN-ReLU-conv-BN plus identity, then ReLU (channels kept, kernel 3)."""

    def __init__(self, kit: SpconvKit, channels: int, level: int) -> None:
        super().__init__()
        self.conv1 = kit.subm(channels, channels, 3, level)
        self.bn1 = nn.BatchNorm1d(channels)
        self.conv2 = kit.subm(channels, channels, 3, level)
        self.bn2 = nn.BatchNorm1d(channels)

    def forward(self, x):
        h = _norm_relu(self.bn2, self.conv2(_norm_relu(self.bn1, self.conv1(x))), relu=False)
        return x.replace_feature(F.relu(x.features + h.features))


class SparseResUNet(nn.Module):
    """Encoder: first conv (kernel ``first_kernel``) + residual block, then three stride-2 stages with a
    residual block each. Decoder: transposed stride-2 conv, concatenated skip, 1x1 fuse, back to level 0;
    a last 1x1 conv to ``feature_dim``; every point gets its voxel's L2-normalised feature."""

    in_channels = 3  # cloud-centred x, y and height z

    def __init__(self, config: UFONetConfig) -> None:
        super().__init__()
        self.voxel_size = config.voxel_size if config.backbone_voxel_size is None else config.backbone_voxel_size
        kit = SpconvKit()
        self.kit = kit
        enc, dec = config.encoder_channels, config.decoder_channels
        self.stem = kit.subm(self.in_channels, enc[0], config.first_kernel, 0)
        self.stem_bn = nn.BatchNorm1d(enc[0])
        self.downs = nn.ModuleList(kit.down(enc[i], enc[i + 1], i) for i in range(3))
        self.down_bns = nn.ModuleList(nn.BatchNorm1d(c) for c in enc[1:])
        self.blocks = nn.ModuleList(ResidualBlock(kit, enc[i], i) for i in range(4))
        ups_in = (dec[1], dec[2], enc[3])  # what arrives at level 0, 1, 2 from the level above
        self.ups = nn.ModuleList(kit.up(ups_in[i], dec[i], i + 1) for i in range(3))
        self.up_bns = nn.ModuleList(nn.BatchNorm1d(c) for c in dec)
        self.fuses = nn.ModuleList(kit.subm(dec[i] + enc[i], dec[i], 1, i)
                                   for i in range(3))
        self.fuse_bns = nn.ModuleList(nn.BatchNorm1d(c) for c in dec)
        self.head = kit.subm(dec[0], config.feature_dim, 1, 0)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) world-frame points (metres) -> (B, N, feature_dim) unit-norm features."""
        if xyz.ndim != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"backbone expects xyz of shape (B, N, 3), got {tuple(xyz.shape)}")
        b_count, n_count, _ = xyz.shape
        coords, point_voxel = voxelise(xyz, self.voxel_size)
        first = np.zeros(len(coords), np.int64)
        first[point_voxel] = np.arange(len(point_voxel))
        centre = xyz.mean(dim=1, keepdim=True) * xyz.new_tensor([1.0, 1.0, 0.0])
        feats = (xyz - centre).reshape(-1, 3)[torch.from_numpy(first)]  # (M, 3)
        x = self.kit.sparse_input(feats, coords, b_count, 4)
        x = self.blocks[0](_norm_relu(self.stem_bn, self.stem(x)))
        skips = [x]
        for i in range(3):
            x = self.blocks[i + 1](_norm_relu(self.down_bns[i], self.downs[i](x)))
            skips.append(x)
        for i in (2, 1, 0):
            x = _norm_relu(self.up_bns[i], self.ups[i](x))
            x = x.replace_feature(torch.cat([x.features, skips[i].features], dim=1))
            x = _norm_relu(self.fuse_bns[i], self.fuses[i](x))
        out = F.normalize(self.head(x).features, dim=1)  # (M, C)
        return out[torch.from_numpy(point_voxel)].view(b_count, n_count, -1)
