import subprocess
import sys
import textwrap

import pytest
import torch

from policy.backbone import SparseResUNet, voxelise
from policy.config import TINY

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_voxelise_maps_every_point_to_its_voxel():
    xyz = torch.tensor([[[0.0, 0.0, 0.0], [0.0005, 0.0, 0.0], [0.01, 0.0, 0.0]]])
    coords, point_voxel = voxelise(xyz, 0.002)
    assert len(coords) == 2 and point_voxel[0] == point_voxel[1] != point_voxel[2]


def test_backbone_gives_unit_features_per_point_and_trains():
    torch.manual_seed(0)
    net = SparseResUNet(TINY)
    xyz = torch.rand(2, 800, 3) * torch.tensor([0.3, 0.3, 0.02])
    out = net(xyz)  # train mode: includes the inverse convolutions' backward below
    assert out.shape == (2, 800, TINY.feature_dim)
    assert torch.allclose(out.norm(dim=-1), torch.ones(2, 800), atol=1e-5)
    out.square().sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_spconv_cpu_patch_is_still_needed():
    """If this fails, spconv's inverse-conv backward works on CPU unpatched: delete
    policy.backbone.patch_spconv_for_cpu and this test."""
    script = textwrap.dedent("""
        import torch, spconv.pytorch as sp
        x = sp.SparseConvTensor(torch.randn(8, 4, requires_grad=True),
                                torch.tensor([[0, i, i, 0] for i in range(8)], dtype=torch.int32), [16, 16, 4], 1)
        down = sp.SparseConv3d(4, 4, 2, stride=2, bias=False, indice_key="d")
        up = sp.SparseInverseConv3d(4, 4, 2, bias=False, indice_key="d")
        up(down(x)).features.sum().backward()
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode != 0 and "cuda" in run.stderr.lower(), run.stderr[-2000:]


def test_a_forward_pass_prints_no_torch_fx_notice_but_other_warnings_still_show():
    """torch's is_fx_tracing deprecation notice (spconv's to act on) is not shown to users; the
    filter takes that one message only."""
    script = textwrap.dedent("""
        import logging, torch
        from policy.backbone import SparseResUNet
        from policy.config import TINY
        SparseResUNet(TINY)(torch.rand(1, 300, 3))
        logging.getLogger("torch.fx._symbolic_trace").warning("another torch.fx warning")
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "is_fx_tracing" not in run.stderr and "another torch.fx warning" in run.stderr
