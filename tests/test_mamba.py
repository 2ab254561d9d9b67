"""Mamba selective scan and mixer against step-by-step references written independently of the module."""

import math

import pytest
import torch
import torch.nn.functional as F

from e2e.layers.mamba import Mamba, MambaStack, selective_scan, selective_scan_reference


def _scan_inputs(batch=3, length=8, dim=6, state=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, length, dim, generator=g)
    dt = F.softplus(torch.randn(batch, length, dim, generator=g))
    A = -torch.rand(dim, state, generator=g) * 3 - 0.1
    B = torch.randn(batch, length, state, generator=g)
    C = torch.randn(batch, length, state, generator=g)
    return [t.double().requires_grad_() for t in (x, dt, A, B, C)]


def test_reference_scan_matches_hand_computed_recurrence():
    # One channel, one state: h1 = dt1*x1*B1, h2 = exp(dt2*A)*h1 + dt2*x2*B2, y = h*C.
    x = torch.tensor([[[2.0], [3.0]]])
    dt = torch.tensor([[[0.5], [0.25]]])
    A = torch.tensor([[-2.0]])
    B = torch.tensor([[[1.0], [4.0]]])
    C = torch.tensor([[[3.0], [0.5]]])
    h1 = 0.5 * 2.0 * 1.0
    h2 = math.exp(-0.5) * h1 + 0.25 * 3.0 * 4.0
    y = selective_scan_reference(x, dt, A, B, C)
    assert torch.allclose(y.flatten(), torch.tensor([h1 * 3.0, h2 * 0.5]))


@pytest.mark.parametrize("method", ["fused", "parallel", "auto"])
@pytest.mark.parametrize("length", [1, 5, 8])
def test_fast_scans_match_reference_values_and_gradients(method, length):
    inputs = _scan_inputs(length=length)
    weights = torch.randn(3, length, 6, dtype=torch.float64)
    y_ref = selective_scan_reference(*inputs)
    grads_ref = torch.autograd.grad((y_ref * weights).sum(), inputs)
    y = selective_scan(*inputs, method=method)
    # allow_unused: with L = 1 the output does not depend on A, and the parallel scan never touches it.
    grads = torch.autograd.grad((y * weights).sum(), inputs, allow_unused=True)
    grads = [torch.zeros_like(t) if g is None else g for g, t in zip(grads, inputs)]
    assert y.dtype == torch.float64  # double in, double out: no silent downcast
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    for g, g_ref in zip(grads, grads_ref):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-10)


def test_half_precision_inputs_are_scanned_in_fp32():
    x, dt, A, B, C = (t.detach() for t in _scan_inputs())
    y = selective_scan(*(t.to(torch.bfloat16) for t in (x, dt, A, B, C)), method="fused")
    assert y.dtype == torch.bfloat16
    y32 = selective_scan(*(t.to(torch.bfloat16).float() for t in (x, dt, A, B, C)), method="fused")
    torch.testing.assert_close(y.float(), y32.to(torch.bfloat16).float())


def test_unknown_scan_method_is_rejected():
    with pytest.raises(ValueError, match="unknown Mamba scan method 'blelloch'"):
        Mamba(8, scan="blelloch")


def _reference_direction(ssm, x, z, reverse):
    """One SSM direction computed pose by pose in the original time order: the conv window is the last d_conv
    inputs (forward) or the next d_conv inputs (backward, kernel applied to the time-flipped sequence)."""
    length = x.shape[1]
    w = ssm.conv1d.weight[:, 0, :]  # (D, k)
    k = w.shape[1]
    A = -torch.exp(ssm.A_log)
    h = x.new_zeros(x.shape[0], x.shape[2], A.shape[1])
    out = [None] * length
    order = range(length - 1, -1, -1) if reverse else range(length)
    for t in order:
        conv = ssm.conv1d.bias.expand(x.shape[0], -1).clone()
        for j in range(k):
            src = t + (k - 1 - j) if reverse else t - (k - 1 - j)
            if 0 <= src < length:
                conv = conv + w[:, j] * x[:, src]
        xc = F.silu(conv)
        dt_raw, B, C = torch.split(ssm.x_proj(xc), [ssm.dt_rank, ssm.d_state, ssm.d_state], dim=-1)
        dt = F.softplus(ssm.dt_proj(dt_raw))
        h = torch.exp(dt[..., None] * A) * h + (dt * xc)[..., None] * B[:, None, :]
        y = (h * C[:, None, :]).sum(-1) + ssm.D * xc
        out[t] = y * F.silu(z[:, t])
    return torch.stack(out, dim=1)


@pytest.mark.parametrize("bidirectional", [False, True])
def test_mixer_matches_step_by_step_reference(bidirectional):
    torch.manual_seed(0)
    mixer = Mamba(16, d_state=4, bidirectional=bidirectional).double()
    u = torch.randn(2, 8, 16, dtype=torch.float64)
    x, z = mixer.in_proj(u).chunk(2, dim=-1)
    expected = _reference_direction(mixer.forward_ssm, x, z, reverse=False)
    if bidirectional:
        expected = expected + _reference_direction(mixer.backward_ssm, x, z, reverse=True)
    torch.testing.assert_close(mixer(u), mixer.out_proj(expected), rtol=1e-7, atol=1e-7)


def test_unidirectional_is_causal_and_bidirectional_sees_the_future():
    torch.manual_seed(0)
    u = torch.randn(1, 8, 16)
    u2 = u.clone()
    u2[:, 5:] += 1.0
    uni, bi = Mamba(16), Mamba(16, bidirectional=True)
    with torch.no_grad():
        assert torch.allclose(uni(u)[:, :5], uni(u2)[:, :5])
        assert not torch.allclose(uni(u)[:, 5:], uni(u2)[:, 5:])
        assert not torch.allclose(bi(u)[:, :5], bi(u2)[:, :5], atol=1e-4)


def test_bidirectional_gradients_are_finite_and_reach_both_directions():
    torch.manual_seed(0)
    stack = MambaStack(16, n_layers=2, bidirectional=True, d_state=4)
    u = torch.randn(3, 8, 16, requires_grad=True)
    stack(u).pow(2).mean().backward()
    for name, p in stack.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    for mixer in stack.mixers:
        for branch in (mixer.forward_ssm, mixer.backward_ssm):
            assert branch.A_log.grad.abs().sum() > 0 and branch.dt_proj.weight.grad.abs().sum() > 0
    assert torch.isfinite(u.grad).all()


def test_standard_init_and_parameter_counts():
    mixer = Mamba(128, bidirectional=True)
    for branch in (mixer.forward_ssm, mixer.backward_ssm):
        dt = F.softplus(branch.dt_proj.bias)
        assert dt.min() >= 1e-3 * 0.999 and dt.max() <= 0.1 * 1.001
        torch.testing.assert_close(torch.exp(branch.A_log.detach()[3]), torch.arange(1, 17, dtype=torch.float32))
        assert torch.equal(branch.D, torch.ones(256))
        assert branch.dt_proj.weight.abs().max() <= 8 ** -0.5
    assert mixer.backward_ssm.A_log is not mixer.forward_ssm.A_log
    # docs/model.md: 116,480 per unidirectional mixer at C = 128, +18,176 for the backward direction.
    assert sum(p.numel() for p in Mamba(128).parameters()) == 116_480
    assert sum(p.numel() for p in mixer.parameters()) == 116_480 + 18_176
