"""core.neural.sparse: the gather/scatter sparse convolutions against dense torch references."""

import pytest
import torch
import torch.nn.functional as F

from planarrecon_blender.core.neural.sparse import (CoordHash, DownConv3d, SparseTensor, SubMConv3d, UpConv3d,
                                                    children, pack_keys, unpack_keys)

G = 8


def random_sites(seed: int, density: float = 0.3, channels: int = 3):
    """A sparse G^3 grid: (sparse tensor, the same features as a dense (1, C, G, G, G) volume, sites (N, 3))."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(G, G, G, generator=g) < density
    idx = mask.nonzero()
    feats = torch.randn(len(idx), channels, generator=g, dtype=torch.float64)
    dense = torch.zeros(1, channels, G, G, G, dtype=torch.float64)
    dense[0, :, idx[:, 0], idx[:, 1], idx[:, 2]] = feats.T
    coords = torch.cat([torch.zeros(len(idx), 1, dtype=torch.int64), idx], 1)
    return SparseTensor(coords, feats), dense, idx


def at(dense: torch.Tensor, sites: torch.Tensor) -> torch.Tensor:
    return dense[0][:, sites[:, 0], sites[:, 1], sites[:, 2]].T


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_submanifold_conv_equals_dense_conv_at_active_sites(kernel_size):
    x, dense, idx = random_sites(0)
    conv = SubMConv3d(3, 5, kernel_size, bias=True).double()
    with torch.no_grad():
        conv.bias.uniform_(-1, 1)
    k = kernel_size
    w = conv.weight.detach().reshape(k, k, k, 3, 5).permute(4, 3, 0, 1, 2)
    ref = at(F.conv3d(dense, w, conv.bias.detach(), padding=k // 2), idx)
    out = conv(x)
    assert torch.equal(out.coords, x.coords)
    assert torch.allclose(out.feats, ref, atol=1e-10)


def test_submanifold_conv_gradients_equal_dense_gradients():
    x, dense, idx = random_sites(1)
    conv = SubMConv3d(3, 4).double()
    feats = x.feats.clone().requires_grad_(True)
    (conv(x.with_feats(feats)).feats ** 2).sum().backward()
    w = conv.weight.detach().reshape(3, 3, 3, 3, 4).permute(4, 3, 0, 1, 2).clone().requires_grad_(True)
    dense = dense.clone().requires_grad_(True)
    (at(F.conv3d(dense, w, padding=1), idx) ** 2).sum().backward()
    assert torch.allclose(feats.grad, at(dense.grad, idx), atol=1e-9)
    w_grad = conv.weight.grad.reshape(3, 3, 3, 3, 4).permute(4, 3, 0, 1, 2)
    assert torch.allclose(w_grad, w.grad, atol=1e-9)


def test_down_conv_equals_dense_strided_conv():
    x, dense, _ = random_sites(2)
    down = DownConv3d(3, 6).double()
    y = down(x)
    w = down.weight.detach().reshape(2, 2, 2, 3, 6).permute(4, 3, 0, 1, 2)
    ref_dense = F.conv3d(dense, w, stride=2)
    # output sites are exactly the parents of the active sites
    parents = torch.unique(torch.div(x.coords[:, 1:], 2, rounding_mode="floor"), dim=0)
    assert torch.equal(torch.unique(y.coords[:, 1:], dim=0), parents)
    assert torch.allclose(y.feats, at(ref_dense, y.coords[:, 1:]), atol=1e-10)


def test_up_conv_equals_dense_transposed_conv_at_target_sites():
    x, _, idx = random_sites(3)
    coarse = DownConv3d(3, 4).double()(x)
    coarse = coarse.with_feats(coarse.feats.detach())
    up = UpConv3d(4, 2).double()
    y = up(coarse, x)
    w = up.weight.detach().reshape(2, 2, 2, 4, 2).permute(3, 4, 0, 1, 2)
    cd = torch.zeros(1, 4, G // 2, G // 2, G // 2, dtype=torch.float64)
    cd[0][:, coarse.coords[:, 1], coarse.coords[:, 2], coarse.coords[:, 3]] = coarse.feats.T
    ref = at(F.conv_transpose3d(cd, w, stride=2), idx)
    assert torch.equal(y.coords, x.coords)
    assert torch.allclose(y.feats, ref, atol=1e-10)


def test_hash_lookup_children_and_key_round_trip():
    coords = torch.tensor([[0, -3, 5, 7], [1, 0, 0, 0], [0, 2, -65536, 65535], [3, 1, 1, 1]])
    assert torch.equal(unpack_keys(pack_keys(coords)), coords)
    h = CoordHash(coords)
    q = torch.tensor([[1, 0, 0, 0], [0, 0, 0, 0], [3, 1, 1, 1], [0, -3, 5, 7]])
    assert h.find(q).tolist() == [1, -1, 3, 0]
    ch, parent = children(coords[:2])
    assert ch.shape == (16, 4) and parent.tolist() == [0] * 8 + [1] * 8
    back = ch.clone()
    back[:, 1:] = torch.div(ch[:, 1:], 2, rounding_mode="floor")
    assert torch.equal(back, coords[:2][parent])
    assert len(torch.unique(ch, dim=0)) == 16
