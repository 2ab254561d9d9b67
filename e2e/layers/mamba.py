"""Pure-PyTorch Mamba-1 (S6) selective scan, unidirectional and DeMo-style bidirectional.

The DeMo decoder runs Mamba over short sequences (T = 8 waypoint states), so the scan is cheap in FLOPs but
dominated by memory traffic over the (batch, T, d_inner, d_state) tensors.  Three scan implementations share one
contract (``tools/bench_planner.py`` times them):

* ``selective_scan_reference``: the recurrence written step by step, the ground truth for the tests;
* ``"fused"`` (default on CPU): the recurrence in one buffer inside a custom ``autograd.Function`` whose backward
  is the reverse recurrence contracted straight into the input gradients: one graph node instead of ~6 per step,
  fewer saved tensors, and on the 2-core CPU 1.0-1.55x the speed of autograd through the step loop (forward +
  backward, depending on shape and load);
* ``"parallel"``: a Hillis-Steele log-depth scan (ceil(log2 T) stages); 2-4x slower on CPU, meant for
  accelerators, where the number of sequential stages rather than memory traffic bounds a scan (not timed on one
  here).

A closed form (cumulative log-decays, a T x T decay kernel per channel and state) was measured 10-30x slower on
CPU and is not offered.  With ``scan="auto"`` the ``mamba_ssm`` CUDA kernel is used when it is importable and the
tensors are on CUDA; it is never required.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

try:  # optional CUDA kernel; the pure-PyTorch paths below are always available
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _mamba_ssm_scan
except ImportError:  # pragma: no cover - depends on the environment
    _mamba_ssm_scan = None

SCAN_METHODS = ("auto", "fused", "parallel", "reference")


def selective_scan_reference(x, dt, A, B, C):
    """Step-by-step S6 recurrence: h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_t, y_t = <h_t, C_t>.

    x, dt: (batch, L, D); A: (D, N); B, C: (batch, L, N).  Returns y (batch, L, D) without the D-skip.
    """
    batch, length, dim = x.shape
    h = x.new_zeros(batch, dim, A.shape[1])
    ys = []
    for t in range(length):
        decay = torch.exp(dt[:, t, :, None] * A)
        inp = dt[:, t, :, None] * x[:, t, :, None] * B[:, t, None, :]
        h = decay * h + inp
        ys.append((h * C[:, t, None, :]).sum(-1))
    return torch.stack(ys, dim=1)


class _FusedScan(torch.autograd.Function):
    """S6 scan as one autograd node: forward runs the recurrence in a single buffer; backward runs the reverse
    recurrence dL/dh_t = dL/dy_t C_t + exp(dt_{t+1} A) dL/dh_{t+1} and contracts it into the input gradients,
    instead of autograd's per-step graph and its broadcast intermediates."""

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, x, dt, A, B, C):
        decay = torch.exp(dt[..., None] * A)  # (b, L, D, N)
        h = (dt * x)[..., None] * B[:, :, None, :]  # the inputs, overwritten by the states
        for t in range(1, h.shape[1]):
            h[:, t].addcmul_(decay[:, t], h[:, t - 1])
        ctx.save_for_backward(x, dt, A, B, C, decay, h)
        return torch.einsum("bldn,bln->bld", h, C)

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad_y):
        x, dt, A, B, C, decay, h = ctx.saved_tensors
        grad_C = torch.einsum("bld,bldn->bln", grad_y, h)
        grad_h = grad_y[..., None] * C[:, :, None, :]
        for t in range(h.shape[1] - 2, -1, -1):
            grad_h[:, t].addcmul_(decay[:, t + 1], grad_h[:, t + 1])
        # h_t = decay_t h_{t-1} + u_t B_t with u = dt x, decay = exp(dt A); h_0's predecessor is 0.
        grad_log_decay = grad_h[:, 1:] * h[:, :-1] * decay[:, 1:]  # dL/d(dt A) for t >= 1
        grad_A = torch.einsum("bldn,bld->dn", grad_log_decay, dt[:, 1:])
        grad_u = torch.einsum("bldn,bln->bld", grad_h, B)
        grad_B = torch.einsum("bldn,bld->bln", grad_h, dt * x)
        grad_dt = grad_u * x
        grad_dt[:, 1:] += (grad_log_decay * A).sum(-1)
        return grad_u * dt, grad_dt, grad_A, grad_B, grad_C


def _parallel_scan(a: torch.Tensor, b: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Hillis-Steele inclusive scan of the affine maps (a_t, b_t): ceil(log2 L) stages, autograd-friendly."""
    length = b.shape[1]
    offset = 1
    while offset < length:
        b = torch.cat([b[:, :offset], torch.addcmul(b[:, offset:], a[:, offset:], b[:, :-offset])], dim=1)
        if 2 * offset < length:
            a = torch.cat([a[:, :offset], a[:, offset:] * a[:, :-offset]], dim=1)
        offset *= 2
    return torch.einsum("bldn,bln->bld", b, C)


def selective_scan(x, dt, A, B, C, method: str = "auto"):
    """Selective scan with the shapes of ``selective_scan_reference``; computed in at least fp32 (as the official
    kernel), returned in x's dtype."""
    if method not in SCAN_METHODS:
        raise ValueError(f"unknown Mamba scan method {method!r}; choose one of {SCAN_METHODS}")
    out_dtype = x.dtype
    compute = torch.promote_types(out_dtype, torch.float32)
    x, dt, A, B, C = (t.to(compute) for t in (x, dt, A, B, C))
    if method == "auto":
        if _mamba_ssm_scan is not None and x.is_cuda:
            y = _mamba_ssm_scan(
                x.transpose(1, 2).contiguous(), dt.transpose(1, 2).contiguous(), A.contiguous(),
                B.transpose(1, 2).contiguous(), C.transpose(1, 2).contiguous(),
            )
            return y.transpose(1, 2).to(out_dtype)
        method = "fused"
    if method == "reference":
        return selective_scan_reference(x, dt, A, B, C).to(out_dtype)
    if method == "fused":
        return _FusedScan.apply(x, dt, A, B, C).to(out_dtype)
    return _parallel_scan(torch.exp(dt[..., None] * A), (dt * x)[..., None] * B[:, :, None, :], C).to(out_dtype)


class SelectiveSSM(nn.Module):
    """One scan direction: causal depthwise conv, input-dependent (dt, B, C), S6 scan, D-skip, SiLU(z) gate."""

    def __init__(self, d_inner: int, d_state: int, d_conv: int, dt_rank: int, dt_min: float, dt_max: float,
                 dt_init_floor: float, scan: str):
        super().__init__()
        self.d_state, self.dt_rank, self.scan = d_state, dt_rank, scan
        self.conv1d = nn.Conv1d(d_inner, d_inner, d_conv, groups=d_inner, padding=d_conv - 1, bias=True)
        self.x_proj = nn.Linear(d_inner, dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(dt_rank, d_inner, bias=True)
        # Standard Mamba init: dt_proj weight U(-1/sqrt(R), 1/sqrt(R)); bias = softplus^-1(dt), dt log-uniform.
        nn.init.uniform_(self.dt_proj.weight, -dt_rank ** -0.5, dt_rank ** -0.5)
        dt = torch.exp(torch.rand(d_inner) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        # S4D-real: A = -[1..N] per channel, stored as log for positivity; D = 1.
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(d_inner, 1))
        self.D = nn.Parameter(torch.ones(d_inner))

    def _causal_conv(self, x: torch.Tensor) -> torch.Tensor:
        """``conv1d`` (depthwise, left-padded, first L outputs) as d_conv shifted multiply-adds in (batch, L, D)
        layout: for short sequences this is several times faster on CPU than the convolution kernels, mostly in
        the backward pass."""
        length, width = x.shape[1], self.conv1d.kernel_size[0]
        padded = F.pad(x, (0, 0, width - 1, 0))
        weight = self.conv1d.weight[:, 0, :]  # (D, width)
        out = self.conv1d.bias
        for j in range(width):
            out = out + padded[:, j:j + length] * weight[:, j]
        return out

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """x, z: (batch, L, d_inner) -> (batch, L, d_inner)."""
        x = F.silu(self._causal_conv(x))
        dt_raw, B, C = torch.split(self.x_proj(x), [self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.softplus(self.dt_proj(dt_raw))
        A = -torch.exp(self.A_log.float())
        y = selective_scan(x, dt, A, B, C, self.scan) + x * self.D
        return y * F.silu(z)


class Mamba(nn.Module):
    """Mamba-1 mixer (B, L, C) -> (B, L, C); ``bidirectional`` adds a backward direction with its own conv,
    x/dt projections, A and D, run on the time-flipped (x, z) and summed with the forward one before out_proj
    (DeMo's "bimamba v2")."""

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: int | str = "auto", bidirectional: bool = False, dt_min: float = 1e-3,
                 dt_max: float = 0.1, dt_init_floor: float = 1e-4, scan: str = "auto"):
        super().__init__()
        if scan not in SCAN_METHODS:
            raise ValueError(f"unknown Mamba scan method {scan!r}; choose one of {SCAN_METHODS}")
        d_inner = expand * d_model
        rank = math.ceil(d_model / 16) if dt_rank == "auto" else int(dt_rank)
        self.in_proj = nn.Linear(d_model, 2 * d_inner, bias=False)
        branch = dict(d_inner=d_inner, d_state=d_state, d_conv=d_conv, dt_rank=rank, dt_min=dt_min,
                      dt_max=dt_max, dt_init_floor=dt_init_floor, scan=scan)
        self.forward_ssm = SelectiveSSM(**branch)
        self.backward_ssm = SelectiveSSM(**branch) if bidirectional else None
        self.out_proj = nn.Linear(d_inner, d_model, bias=False)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        x, z = self.in_proj(u).chunk(2, dim=-1)
        y = self.forward_ssm(x, z)
        if self.backward_ssm is not None:
            y = y + self.backward_ssm(x.flip(1), z.flip(1)).flip(1)
        return self.out_proj(y)


class MambaStack(nn.Module):
    """``n_layers`` residual Mamba blocks x + Mamba(RMSNorm(x)) and a final RMSNorm: the same function as DeMo's
    add-then-norm block chain with its closing fused add+norm."""

    def __init__(self, d_model: int, n_layers: int, bidirectional: bool = True, scan: str = "auto", **mamba_kwargs):
        super().__init__()
        self.norms = nn.ModuleList(nn.RMSNorm(d_model, eps=1e-5) for _ in range(n_layers))
        self.mixers = nn.ModuleList(
            Mamba(d_model, bidirectional=bidirectional, scan=scan, **mamba_kwargs) for _ in range(n_layers))
        self.final_norm = nn.RMSNorm(d_model, eps=1e-5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for norm, mixer in zip(self.norms, self.mixers):
            x = x + mixer(norm(x))
        return self.final_norm(x)
