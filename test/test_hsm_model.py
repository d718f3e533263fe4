"""HSM network: output shapes for odd sizes at every scale, soft-argmin, confidence, and the disparity window."""

import pytest
import torch

from lapnav.stereo.hsm.model import HSMArch, HSMNet, difference_volume, entropy_confidence, soft_argmin
from lapnav.stereo.training.datasets import shift_right

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # fixture in conftest.py


@pytest.mark.parametrize("finest,refine", [(4, True), (8, False)])
@pytest.mark.parametrize("hw", [(37, 53), (64, 96), (33, 70)])
def test_outputs_every_scale_any_size(finest, refine, hw):
    torch.manual_seed(0)
    net = HSMNet(HSMArch(width=0.125, num_scales=4, finest_stride=finest, refine=refine)).eval()
    h, w = hw
    left, right = torch.rand(2, 3, h, w), torch.rand(2, 3, h, w)
    with torch.no_grad():
        outs, conf = net(left, right, 24, with_confidence=True)
    assert len(outs) == 4 == len(net.strides)
    assert net.strides == [finest * 2**m for m in range(4)]
    for o in outs:
        assert o.shape == (2, h, w)
        assert torch.isfinite(o).all()
        assert (o >= 0).all()
    for o in outs[int(refine) :]:
        assert (o <= 24).all()
    assert conf.shape == (2, h, w) and (conf >= 0).all() and (conf <= 1).all()


def test_soft_argmin_on_a_synthetic_cost():
    cand = torch.arange(6, dtype=torch.float32) * 4.0  # candidates 0, 4, ..., 20 px
    logits = torch.full((1, 6, 2, 3), -50.0)
    logits[0, 3] = 50.0  # sharp peak at k = 3 -> 12 px
    d, p = soft_argmin(logits, cand)
    assert torch.allclose(d, torch.full((1, 2, 3), 12.0), atol=1e-4)
    assert torch.allclose(p.sum(1), torch.ones(1, 2, 3))
    logits = torch.full((1, 6, 1, 1), -50.0)
    logits[0, 1] = logits[0, 2] = 10.0  # two equal peaks -> their mid-point 6 px
    d, _ = soft_argmin(logits, cand)
    assert d.item() == pytest.approx(6.0, abs=1e-4)
    # the confidence is ~1 for a sharp peak and ~0 for a flat cost
    sharp = torch.softmax(torch.tensor([50.0, 0, 0, 0]).view(1, 4, 1, 1), 1)
    flat = torch.full((1, 4, 1, 1), 0.25)
    assert entropy_confidence(sharp).item() > 0.99 and entropy_confidence(flat).item() < 1e-4


def test_difference_volume_is_zero_at_the_true_shift():
    torch.manual_seed(1)
    f = torch.rand(1, 5, 4, 20)
    shifted = torch.cat([f[..., 3:], f[..., -1:].expand(1, 5, 4, 3)], -1)  # fr(u) = fl(u + 3)
    vol = difference_volume(f, shifted, 6)
    assert vol.shape == (1, 5, 6, 4, 20)
    assert vol[:, :, 3, :, 3:17].abs().max() < 1e-6  # |fl(x) - fr(x - 3)| = 0
    assert vol[:, :, 2, :, 3:17].abs().mean() > 0.1


def test_shift_right_moves_the_window():
    r = torch.arange(10, dtype=torch.float32).view(1, 1, 1, 10)
    s = shift_right(r, 3)
    assert s.flatten().tolist() == [0, 0, 0, 0, 1, 2, 3, 4, 5, 6]  # R'(u) = R(u - 3), edge replicated
    assert torch.equal(shift_right(r, 0), r)
