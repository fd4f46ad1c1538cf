"""Sparse residual 3D U-Net (the paper's ResUNet3D) behind one interface: ``Backbone(xyz) -> features``.

The U-Net topology is written once (``SparseResUNet``); its convolutions come from one of two
implementations with the same maths:

- ``spconv`` (default): spconv 2.x modules; on this project's 2-core CPU it measured 0.65-0.8x the
  predict time of the alternative below at one thread (bench/policy_speed.py).
- ``torch``: kernel maps (which voxel neighbours which) built by a numba hash table, each convolution
  a few dense matmuls; no compiled sparse library needed, so it also serves where spconv won't build.

Both take points in the world frame (metres), voxelise them on the same grid and return one
L2-normalised feature per point, so a dense-voxel or point-based backbone can replace them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Protocol

import numba
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policy.config import UFONetConfig

# ---------------------------------------------------------------------------------------------------
# voxel grid and kernel maps (numba)

_COORD_BITS = 18  # per axis, after shifting to non-negative: ~500 m at 2 mm; 9 bits left for the batch


def _encode(coords: np.ndarray) -> np.ndarray:
    """(M, 4) int64 [batch, i, j, k] with i, j, k in [0, 2**20) -> (M,) int64 keys, order-preserving."""
    b, i, j, k = coords.T
    return ((b << _COORD_BITS | i) << _COORD_BITS | j) << _COORD_BITS | k


@numba.njit(cache=True)
def _slot(key: int, mask: int) -> int:
    """Mix all bits of a voxel key into a table slot (coordinates alone cluster in the low bits)."""
    h = key ^ (key >> 18) ^ (key >> 36)
    h = (h * 0x9E3779B1) & 0x7FFFFFFFFFFFFFFF
    return (h ^ (h >> 29)) & mask


@numba.njit(cache=True)
def _hash_build(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open-addressing table of ``keys`` (unique int64) -> their row index."""
    size = 1
    while size < 2 * len(keys):
        size *= 2
    table_keys = np.full(size, -1, np.int64)
    table_vals = np.empty(size, np.int64)
    for row in range(len(keys)):
        slot = _slot(keys[row], size - 1)
        while table_keys[slot] != -1:
            slot = (slot + 1) & (size - 1)
        table_keys[slot] = keys[row]
        table_vals[slot] = row
    return table_keys, table_vals


@numba.njit(cache=True)
def _neighbours(coords: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(M, 4) coords, (O, 3) offsets -> (O, M) row index of coords[m] + offsets[o], or -1."""
    m_count = coords.shape[0]
    keys = np.empty(m_count, np.int64)
    for m in range(m_count):
        keys[m] = ((coords[m, 0] << 18 | coords[m, 1]) << 18 | coords[m, 2]) << 18 | coords[m, 3]
    table_keys, table_vals = _hash_build(keys)
    size = len(table_keys)
    out = np.full((offsets.shape[0], m_count), -1, np.int64)
    for o in range(offsets.shape[0]):
        for m in range(m_count):
            i = coords[m, 1] + offsets[o, 0]
            j = coords[m, 2] + offsets[o, 1]
            k = coords[m, 3] + offsets[o, 2]
            if i < 0 or j < 0 or k < 0:
                continue
            key = ((coords[m, 0] << 18 | i) << 18 | j) << 18 | k
            slot = _slot(key, size - 1)
            while table_keys[slot] != -1:
                if table_keys[slot] == key:
                    out[o, m] = table_vals[slot]
                    break
                slot = (slot + 1) & (size - 1)
    return out


@dataclass(frozen=True)
class KernelMap:
    """Neighbour pairs of a submanifold convolution, padded per kernel offset for one ``bmm``.

    ``inputs[o, p]`` feeds ``outputs[o, p]`` through weight slice o (non-centre offsets only; the centre
    offset is the identity pairing). Padding points at input 0 and at the dummy output row M.
    """

    inputs: torch.Tensor  # (O, P) int64
    outputs: torch.Tensor  # (O, P) int64


def kernel_map(coords: np.ndarray, kernel: int) -> KernelMap:
    """Pairs for a cubic kernel of odd size ``kernel`` over voxels ``coords`` (M, 4) int64."""
    r = kernel // 2
    offsets = np.array([o for o in itertools.product(range(-r, r + 1), repeat=3) if o != (0, 0, 0)],
                       dtype=np.int64).reshape(-1, 3)  # (O, 3)
    m_count = len(coords)
    nb = _neighbours(coords, offsets)  # (O, M)
    hit = nb >= 0
    counts = hit.sum(axis=1)  # (O,)
    width = max(int(counts.max()) if len(counts) else 0, 1)
    inputs = np.zeros((len(offsets), width), np.int64)
    outputs = np.full((len(offsets), width), m_count, np.int64)
    o_idx, m_idx = np.nonzero(hit)  # sorted by offset
    slot = np.arange(len(o_idx)) - (np.cumsum(counts) - counts)[o_idx]
    inputs[o_idx, slot] = nb[o_idx, m_idx]
    outputs[o_idx, slot] = m_idx
    return KernelMap(torch.from_numpy(inputs), torch.from_numpy(outputs))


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


def _coarsen(coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stride-2 parent of every voxel: (parents (Mc, 4), parent row (M,), child slot 0..7 (M,))."""
    half = coords.copy()
    half[:, 1:] //= 2
    _, first, parent = np.unique(_encode(half), return_index=True, return_inverse=True)
    child = ((coords[:, 1:] % 2) * np.array([4, 2, 1])).sum(axis=1)
    return half[first], parent.reshape(-1), child


# ---------------------------------------------------------------------------------------------------
# torch implementation of the three convolution kinds

@dataclass
class Geometry:
    """Voxel levels of one batch, and kernel maps built on first use and then shared by every layer."""

    coords: list[np.ndarray]  # level l: (M_l, 4)
    parents: list[torch.Tensor]  # level l -> l+1: (M_l,) int64
    children: list[torch.Tensor]  # (M_l,) int64 slot 0..7
    maps: dict[tuple[int, int], KernelMap] = field(default_factory=dict)

    @classmethod
    def build(cls, coords: np.ndarray, levels: int) -> Geometry:
        all_coords, parents, children = [coords], [], []
        for _ in range(levels - 1):
            coarse, parent, child = _coarsen(all_coords[-1])
            all_coords.append(coarse)
            parents.append(torch.from_numpy(parent))
            children.append(torch.from_numpy(child))
        return cls(all_coords, parents, children)

    def kernel_map(self, level: int, kernel: int) -> KernelMap:
        if (level, kernel) not in self.maps:
            self.maps[(level, kernel)] = kernel_map(self.coords[level], kernel)
        return self.maps[(level, kernel)]


@dataclass
class Voxels:
    """Features on one level of a ``Geometry``: the torch backend's sparse tensor."""

    features: torch.Tensor  # (M_level, C)
    level: int
    geometry: Geometry

    def replace_feature(self, features: torch.Tensor) -> Voxels:
        return Voxels(features, self.level, self.geometry)


def _init_weight(kernel_volume: int, cin: int, cout: int) -> nn.Parameter:
    return nn.Parameter(torch.randn(kernel_volume, cin, cout) * (2.0 / (kernel_volume * cin)) ** 0.5)


class TorchSubmConv(nn.Module):
    """Submanifold convolution: output voxels = input voxels, kernel ``kernel``^3, no bias."""

    def __init__(self, cin: int, cout: int, kernel: int) -> None:
        super().__init__()
        self.kernel = kernel
        self.weight = _init_weight(kernel ** 3, cin, cout)  # (k^3, cin, cout), centre at k^3 // 2

    def forward(self, x: Voxels) -> Voxels:
        centre = self.kernel ** 3 // 2
        out = x.features @ self.weight[centre]  # (M, cout)
        if self.kernel > 1:
            kmap = x.geometry.kernel_map(x.level, self.kernel)
            others = torch.cat([self.weight[:centre], self.weight[centre + 1:]])  # (O, cin, cout)
            gathered = x.features.index_select(0, kmap.inputs.flatten()).view(*kmap.inputs.shape, -1)  # (O, P, cin)
            contrib = torch.bmm(gathered, others).flatten(0, 1)  # (O * P, cout)
            padded = torch.cat([out, out.new_zeros(1, out.shape[1])])  # dummy row M takes padding
            out = padded.index_add(0, kmap.outputs.flatten(), contrib)[:-1]
        return x.replace_feature(out)


class TorchDown(nn.Module):
    """Kernel-2 stride-2 convolution: every voxel feeds its parent through the weight of its slot."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.weight = _init_weight(8, cin, cout)

    def forward(self, x: Voxels) -> Voxels:
        geo, lvl = x.geometry, x.level
        cin, cout = self.weight.shape[1:]
        per_slot = (x.features @ self.weight.permute(1, 0, 2).reshape(cin, 8 * cout)).view(-1, 8, cout)
        mine = per_slot[torch.arange(len(per_slot)), geo.children[lvl]]  # (M, cout)
        out = mine.new_zeros(len(geo.coords[lvl + 1]), cout).index_add(0, geo.parents[lvl], mine)
        return Voxels(out, lvl + 1, geo)


class TorchUp(nn.Module):
    """Transposed kernel-2 stride-2 convolution back onto the finer level's voxels."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.weight = _init_weight(8, cin, cout)

    def forward(self, x: Voxels) -> Voxels:
        geo, lvl = x.geometry, x.level - 1
        cin, cout = self.weight.shape[1:]
        per_slot = (x.features @ self.weight.permute(1, 0, 2).reshape(cin, 8 * cout)).view(-1, 8, cout)
        return Voxels(per_slot[geo.parents[lvl], geo.children[lvl]], lvl, geo)  # (M_fine, cout)


class ConvKit(Protocol):
    """What the U-Net needs from an implementation: three module factories and an input tensor."""

    def subm(self, cin: int, cout: int, kernel: int, level: int) -> nn.Module: ...
    def down(self, cin: int, cout: int, level: int) -> nn.Module: ...
    def up(self, cin: int, cout: int, level: int) -> nn.Module: ...
    def sparse_input(self, features: torch.Tensor, coords: np.ndarray, batch_size: int, levels: int): ...


class TorchKit:
    def subm(self, cin: int, cout: int, kernel: int, level: int) -> nn.Module:
        return TorchSubmConv(cin, cout, kernel)

    def down(self, cin: int, cout: int, level: int) -> nn.Module:
        return TorchDown(cin, cout)

    def up(self, cin: int, cout: int, level: int) -> nn.Module:
        return TorchUp(cin, cout)

    def sparse_input(self, features: torch.Tensor, coords: np.ndarray, batch_size: int,
                     levels: int) -> Voxels:
        return Voxels(features, 0, Geometry.build(coords, levels))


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


class SpconvKit:
    """spconv modules; layers of one level share an ``indice_key`` so their kernel maps are reused."""

    def __init__(self) -> None:
        patch_spconv_for_cpu()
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


# ---------------------------------------------------------------------------------------------------
# the U-Net, written once

def _norm_relu(bn: nn.BatchNorm1d, x, relu: bool = True):
    f = bn(x.features)
    return x.replace_feature(F.relu(f) if relu else f)


class ResidualBlock(nn.Module):
    """conv-BN-ReLU-conv-BN plus identity, then ReLU (channels kept, kernel 3)."""

    def __init__(self, kit: ConvKit, channels: int, level: int) -> None:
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
        kit: ConvKit = SpconvKit() if config.backbone == "spconv" else TorchKit()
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
