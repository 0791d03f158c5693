"""SAVLA head and GR00T baseline: equivariance of every layer, of the velocity field and of the
K-step sampler (float32 and float64), the helper's power to fail, non-degeneracy, masking,
flow matching and shapes. Tiny configs: the file runs in seconds on one thread."""

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from equivariance import TOL, equivariance_error
from savla_cli.models import GrootHead, HeadConfig, SavlaHead, budget_matched, flow, param_count
from savla_cli.models.layers import EqAttention, EqBlock, EqFFN, EqNormModulation, VNLinear, vector_norms

torch.set_num_threads(1)

CFG = HeadConfig(
    depth=2,
    c0=16,
    c1=16,
    heads=2,
    horizon=4,
    cond_dim=8,
    ffn_mult=2,
    groot_heads=2,
    groot_head_dim=8,
    groot_future_tokens=3,
    groot_mlp_hidden=16,
)
B, N = 3, 5
DTYPES = [torch.float64, torch.float32]
HEAD_IN = ["1", "0", "0", "1", "0", "0", "1", "0"]  # z_vec z_sca tau s_vec s_sca c_sca c_vec c_mask
HEAD_OUT = ["1", "0"]


def _randomize(module, seed=0):
    """Random non-trivial weights everywhere (the zero-initialised modulation included)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            fan = p.shape[-1] if p.dim() > 1 else 4
            p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(fan))
    return module


def _inputs(seed=0, cfg=CFG, mask=True):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)
    c_mask = torch.ones(B, N, dtype=torch.bool)
    if mask:
        c_mask[0, -2:] = False  # sample 0 has two padded condition tokens
    c_vec = r(B, N, 3)
    c_vec[:, 0] = 0  # a wrist/language token: zero reference point
    return dict(
        z_vec=r(B, cfg.horizon, 2, 3),
        z_sca=r(B, cfg.horizon, 1),
        tau=torch.rand(B, generator=g, dtype=torch.float64),
        s_vec=r(B, 4, 3),
        s_sca=r(B, 2),
        c_sca=r(B, N, cfg.cond_dim),
        c_vec=c_vec,
        c_mask=c_mask,
    )


def _head_args(x):
    return [x[k] for k in ("z_vec", "z_sca", "tau", "s_vec", "s_sca", "c_sca", "c_vec", "c_mask")]


def _call(m, *a):
    return m(*a)


def _block_call(m, h, V, t, ch, cV, mask):
    return m(h, V, t, m.attn.keys_values(ch, cV) if m.cross else None, mask)


# --- every layer -----------------------------------------------------------------------------


def _layer_cases():
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)
    C0, C1 = CFG.c0, CFG.c1
    h, V, t, ch, cV = r(B, 6, C0), r(B, 6, 3, C1), r(B, C0), r(B, N, C0), r(B, N, 3, C1)
    mask = _inputs()["c_mask"]
    return {
        "vn_linear": (VNLinear(C1, 7), _call, [V], ["1c"], ["1c"]),
        "vector_norms": (None, lambda m, V: vector_norms(V, 1e-6), [V], ["1c"], ["0"]),
        "norm_modulation": (EqNormModulation(C0, C1, 1e-6), _call, [h, V, t], ["0", "1c", "0"], ["0", "1c"]),
        "self_attention": (
            EqAttention(C0, C1, 2),
            lambda m, h, V: m(h, V, m.keys_values(h, V)),
            [h, V],
            ["0", "1c"],
            ["0", "1c"],
        ),
        "cross_attention": (
            EqAttention(C0, C1, 2),
            lambda m, h, V, ch, cV, mask: m(h, V, m.keys_values(ch, cV), mask),
            [h, V, ch, cV, mask],
            ["0", "1c", "0", "1c", "0"],
            ["0", "1c"],
        ),
        "ffn": (EqFFN(C0, C1, 24, 24, 1e-6), _call, [h, V], ["0", "1c"], ["0", "1c"]),
        "block_cross": (
            EqBlock(C0, C1, 2, 24, 24, 1e-6, cross=True),
            _block_call,
            [h, V, t, ch, cV, mask],
            ["0", "1c", "0", "0", "1c", "0"],
            ["0", "1c"],
        ),
        "block_self": (
            EqBlock(C0, C1, 2, 24, 24, 1e-6, cross=False),
            _block_call,
            [h, V, t, ch, cV, None],
            ["0", "1c", "0", "0", "1c", "0"],
            ["0", "1c"],
        ),
    }


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("name", list(_layer_cases()))
def test_layer_equivariance(name, dtype):
    module, call, args, tin, tout = _layer_cases()[name]
    if module is not None:
        _randomize(module)
    assert equivariance_error(module, call, args, tin, tout, dtype) <= TOL[dtype]


# --- the whole velocity field and the K-step sampler -----------------------------------------


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_velocity_field_equivariance(dtype):
    head = _randomize(SavlaHead(CFG))
    err = equivariance_error(head, _call, _head_args(_inputs()), HEAD_IN, HEAD_OUT, dtype)
    assert err <= TOL[dtype], err


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_sampler_equivariance(dtype):
    """Rotated noise, state and reference points in, rotated action chunk out (Eq. eqflow)."""
    head = _randomize(SavlaHead(CFG))
    x = _inputs()
    g = torch.Generator().manual_seed(2)
    noise = (
        torch.randn(B, CFG.horizon, 2, 3, generator=g, dtype=torch.float64),
        torch.randn(B, CFG.horizon, 1, generator=g, dtype=torch.float64),
    )
    args = [x["s_vec"], x["s_sca"], x["c_sca"], x["c_vec"], x["c_mask"], noise]
    call = lambda m, sv, ss, cs, cv, cm, n: m.sample(sv, ss, cs, cv, cm, noise=n, steps=4)
    err = equivariance_error(head, call, args, ["1", "0", "0", "1", "0", ("1", "0")], HEAD_OUT, dtype)
    assert err <= TOL[dtype], err


# --- the helper can fail ---------------------------------------------------------------------


class _BrokenVectorGelu(nn.Module):
    """A deliberately wrong layer: GELU applied to raw vector components."""

    def __init__(self):
        super().__init__()
        self.lin = VNLinear(CFG.c1, CFG.c1)

    def forward(self, V):
        return F.gelu(self.lin(V))


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_helper_detects_broken_layer(dtype):
    V = torch.randn(B, 6, 3, CFG.c1, dtype=torch.float64)
    assert equivariance_error(_BrokenVectorGelu(), _call, [V], ["1c"], ["1c"], dtype) > 1e-2


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_helper_reports_baseline_not_equivariant(dtype):
    head = _randomize(GrootHead(CFG))
    assert equivariance_error(head, _call, _head_args(_inputs()), HEAD_IN, HEAD_OUT, dtype) > 1e-2


def test_helper_rejects_zero_output():
    with pytest.raises(AssertionError, match="identically zero"):
        equivariance_error(None, lambda m, V: 0 * V, [torch.randn(2, 3, 4)], ["1c"], ["1c"])


# --- non-degeneracy and masking (default initialisation, as training starts) -----------------


@pytest.mark.parametrize("cls", [SavlaHead, GrootHead])
def test_shapes_and_non_degeneracy(cls):
    torch.manual_seed(0)
    head = cls(CFG).double().eval()
    x = _inputs()
    v_vec, v_sca = head(*_head_args(x))
    assert v_vec.shape == x["z_vec"].shape and v_sca.shape == x["z_sca"].shape
    assert v_vec.abs().max() > 1e-6 and v_sca.abs().max() > 1e-6
    g = torch.Generator().manual_seed(9)
    # perturbations are random: a constant shift of c_sca would be removed by its LayerNorm
    moved = lambda k: head(*_head_args({**x, k: x[k] + 0.1 * torch.randn(x[k].shape, generator=g, dtype=x[k].dtype)}))
    diff = lambda y, i: (y[i] - (v_vec, v_sca)[i]).abs().max().item()
    assert diff(moved("s_vec"), 0) > 1e-6  # the vector output follows the state's vectors
    assert diff(moved("c_sca"), 1) > 1e-6  # the scalar output follows C^(0)
    assert diff(moved("z_vec"), 0) > 1e-6 and diff(moved("z_sca"), 1) > 1e-6
    if cls is SavlaHead:  # the baseline ignores the reference points by design
        y = head(*_head_args({**x, "c_vec": x["c_vec"] + 0.1}))
        assert (y[0] - v_vec).abs().max() > 1e-6
    # the time enters (tau changes the output) once the modulation is trained away from zero
    y = _randomize(cls(CFG)).double().eval()
    assert (y(*_head_args({**x, "tau": x["tau"] * 0.5}))[0] - y(*_head_args(x))[0]).abs().max() > 1e-6


def test_savla_vector_output_depends_on_reference_points():
    """c_vec moves the vector output (geometry flows through attention), not just the scalars."""
    head = SavlaHead(CFG).double().eval()
    x = _inputs()
    base = head(*_head_args(x))
    moved = head(*_head_args({**x, "c_vec": x["c_vec"] * 2}))
    assert (moved[0] - base[0]).abs().max() > 1e-6


@pytest.mark.parametrize("cls", [SavlaHead, GrootHead])
def test_masked_condition_token_has_no_influence(cls):
    head = _randomize(cls(CFG)).double().eval()
    x = _inputs()
    base = head(*_head_args(x))
    y = {**x, "c_sca": x["c_sca"].clone(), "c_vec": x["c_vec"].clone()}
    g = torch.Generator().manual_seed(3)
    y["c_sca"][0, -2:] += 100.0 * torch.randn(2, CFG.cond_dim, generator=g, dtype=torch.float64)
    y["c_vec"][0, -2:] -= 50.0  # sample 0's padded tokens
    out = head(*_head_args(y))
    assert torch.equal(out[0][0], base[0][0]) and torch.equal(out[1][0], base[1][0])
    # the same perturbation on a kept token does change the output (the test can fail)
    z = {**x, "c_sca": x["c_sca"].clone()}
    z["c_sca"][0, 1] += 100.0 * torch.randn(CFG.cond_dim, generator=g, dtype=torch.float64)
    assert (head(*_head_args(z))[1][0] - base[1][0]).abs().max() > 1e-6
    with pytest.raises(ValueError, match="c_mask"):
        head(*_head_args({**x, "c_mask": torch.zeros(B, N, dtype=torch.bool)}))


# --- flow matching ---------------------------------------------------------------------------


def test_tau_distribution_and_interpolant():
    g = torch.Generator().manual_seed(0)
    tau = flow.sample_tau(100000, "beta", 1.5, 0.999, generator=g, dtype=torch.float64)
    assert tau.min() >= -0.001 / 0.999 - 1e-12 and tau.max() <= 1
    assert abs(tau.mean().item() - (0.999 - 0.6) / 0.999) < 0.01  # E[Beta(1.5, 1)] = 0.6
    u = flow.sample_tau(1000, "uniform", generator=g)
    assert 0 <= u.min() and u.max() < 1
    with pytest.raises(ValueError, match="tau_dist"):
        flow.sample_tau(2, "normal")
    a, e, t = torch.ones(2, 4, 2, 3), torch.zeros(2, 4, 2, 3), torch.tensor([0.0, 1.0])
    z = flow.interpolate(a, e, t)
    assert torch.equal(z[0], e[0]) and torch.equal(z[1], a[1])


def test_euler_sampler_exact_on_constant_velocity():
    noise = (torch.randn(2, 4, 2, 3, dtype=torch.float64), torch.randn(2, 4, 1, dtype=torch.float64))
    taus = []

    def v(zv, zs, tau):
        taus.append(tau[0].item())
        return torch.ones_like(zv), 2 * torch.ones_like(zs)

    zv, zs = flow.euler_sample(v, noise, 4)
    assert taus == [0.0, 0.25, 0.5, 0.75]
    assert torch.allclose(zv, noise[0] + 1) and torch.allclose(zs, noise[1] + 2)


@pytest.mark.parametrize("cls", [SavlaHead, GrootHead])
def test_loss_trains_and_sample_is_reproducible(cls):
    torch.manual_seed(0)
    head = cls(CFG)
    x = {k: v.float() if v.is_floating_point() else v for k, v in _inputs(mask=False).items()}
    a_vec, a_sca = 0.5 * x["z_vec"], x["z_sca"].sign()
    conds = (x["s_vec"], x["s_sca"], x["c_sca"], x["c_vec"], x["c_mask"])
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    losses = []
    for step in range(30):
        loss = head.loss(a_vec, a_sca, *conds, generator=torch.Generator().manual_seed(step % 3))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses) and sum(losses[-3:]) < sum(losses[:3])
    head.eval()
    s1 = head.sample(*conds, generator=torch.Generator().manual_seed(5))
    s2 = head.sample(*conds, generator=torch.Generator().manual_seed(5))
    assert torch.equal(s1[0], s2[0]) and s1[0].shape == a_vec.shape and s1[1].shape == a_sca.shape


# --- parameter budget (counted on the meta device: no memory) --------------------------------


def test_paper_config_parameter_budget():
    """Sec. V: SAVLA 103.3 M, the budget-matched GR00T head 100.8 M."""
    s, g = param_count(SavlaHead, HeadConfig()), param_count(GrootHead, HeadConfig())
    assert abs(s / 103.3e6 - 1) < 0.10 and abs(g / s - 1) < 0.05, (s, g)


def test_budget_matched_baseline_for_another_width():
    cfg = HeadConfig(depth=2, c0=32, c1=32, heads=4, horizon=4, cond_dim=48, groot_heads=2)
    matched = budget_matched(cfg)
    assert abs(param_count(GrootHead, matched) / param_count(SavlaHead, cfg) - 1) < 0.05


def test_parameter_split_into_trunk_and_condition_encoder():
    from savla_cli.models import param_split

    for cls in (SavlaHead, GrootHead):
        n = param_split(cls, CFG)
        assert n["trunk"] + n["condition"] == n["total"] == param_count(cls, CFG) and n["condition"] > 0
    # the baseline's VL encoder is its condition encoder: layers move that count only; dropout moves none
    import dataclasses

    two = param_split(GrootHead, dataclasses.replace(CFG, groot_vl_layers=2))
    one = param_split(GrootHead, CFG)
    assert two["trunk"] == one["trunk"] and two["condition"] > one["condition"]
    assert param_split(GrootHead, dataclasses.replace(CFG, groot_dropout=0.0)) == one


def test_trunk_matched_baseline_has_at_least_savlas_trunk():
    """At the cpu preset and the default backbone's width (cond_dim 384) the paper's total matching
    leaves the baseline's DiT a sixth of SAVLA's trunk; trunk matching gives the smallest width
    with at least SAVLA's trunk, the VL encoder on top."""
    import dataclasses

    from savla_cli.cli.head import PRESETS
    from savla_cli.models import param_split

    cpu = HeadConfig(**{k: v for k, v in PRESETS["cpu"].items()}, cond_dim=384)
    savla = param_split(SavlaHead, cpu)
    total = param_split(GrootHead, budget_matched(cpu))
    fair_cfg = budget_matched(cpu, "trunk")
    fair = param_split(GrootHead, fair_cfg)
    smaller = param_split(GrootHead, dataclasses.replace(fair_cfg, groot_head_dim=fair_cfg.groot_head_dim - 1))
    assert total["trunk"] < 0.2 * savla["trunk"] and abs(total["total"] / savla["total"] - 1) < 0.01
    assert smaller["trunk"] < savla["trunk"] <= fair["trunk"]
    assert fair["condition"] == total["condition"] and fair["total"] == fair["trunk"] + fair["condition"]
    assert PRESETS["cpu-fair"]["match_scope"] == "trunk"
    with pytest.raises(ValueError, match="scope"):
        budget_matched(cpu, "half")


def test_dropout_and_vl_layers_reach_the_baseline():
    import dataclasses

    torch.manual_seed(0)
    none = GrootHead(dataclasses.replace(CFG, groot_dropout=0.0, groot_vl_layers=0)).double().train()
    assert len(none.vl_enc) == 0
    x = _head_args(_inputs())
    assert torch.equal(none(*x)[0], none(*x)[0])  # no dropout: train mode is deterministic
    drop = GrootHead(dataclasses.replace(CFG, groot_dropout=0.5, groot_vl_layers=2)).double().train()
    assert len(drop.vl_enc) == 2
    assert not torch.equal(drop(*x)[0], drop(*x)[0])
