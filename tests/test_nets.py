"""Networks: A-LIX against the paper's four-term formula (the fused CPU kernel and the reference
shift both), the kernel against the reference, ND against a hand computation, S's direction of learning, the ensemble head and its l2 projection, the on-device bit unpacking."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from casog.algos.losses import shift_loss
from casog.kernels import ENV, alix_shift_kernel, fused_shift_applies
from casog.nets import (
    ALIX,
    CasogNet,
    EnsembleMLP,
    NetConfig,
    normalized_discontinuity,
    shift_bilinear,
    shift_separable,
)
from casog.train.data import unpack_bits, unpack_bits_channels_last

torch.set_num_threads(1)


@pytest.fixture(params=["kernel", "reference"])
def shift_impl(request, monkeypatch):
    """Runs a test once with the fused CPU kernel and once with the reference shift."""
    if request.param == "reference":
        monkeypatch.setenv(ENV, "torch")
    else:
        monkeypatch.delenv(ENV, raising=False)
    alix_shift_kernel.cache_clear()
    assert fused_shift_applies(torch.zeros(1, 1, 2, 2)) == (request.param == "kernel")
    yield request.param
    alix_shift_kernel.cache_clear()


def four_term(z: np.ndarray, dh: float, dw: float) -> np.ndarray:
    """Eq. A-LIX written out: z (C, H, W), indices clamped to the map (replicate border)."""
    c, h, w = z.shape
    out = np.zeros_like(z)
    at = lambda i, j: z[:, min(max(i, 0), h - 1), min(max(j, 0), w - 1)]  # noqa: E731
    for i in range(h):
        for j in range(w):
            hh, ww = i + dh, j + dw
            h0, w0 = math.floor(hh), math.floor(ww)
            h1, w1 = h0 + 1, w0 + 1  # ⌈ĥ⌉ for a non-integer ĥ
            out[:, i, j] = (at(h0, w0) * (h1 - hh) * (w1 - ww) + at(h0, w1) * (h1 - hh) * (ww - w0)
                            + at(h1, w0) * (hh - h0) * (w1 - ww) + at(h1, w1) * (hh - h0) * (ww - w0))
    return out


@pytest.mark.parametrize("dh,dw", [(0.3, -0.6), (-1.7, 2.2), (0.0, 0.5)])
def test_alix_equals_paper_four_term_formula(dh, dw, shift_impl):
    z = torch.arange(2 * 5 * 6, dtype=torch.float64).reshape(1, 2, 5, 6) ** 1.5  # non-linear, so a
    alix = ALIX(shift_init=1.0, shift_max=2.5).train()  # wrong weight would show
    out = alix(z, shift=torch.tensor([dh, dw]))
    np.testing.assert_allclose(out[0].numpy(), four_term(z[0].numpy(), dh, dw), rtol=1e-6, atol=1e-6)


def test_alix_integer_shift_is_a_translation_and_eval_is_identity(shift_impl):
    z = torch.randn(3, 4, 8, 8)
    out = shift_bilinear(z, torch.tensor([1.0, -2.0]))
    torch.testing.assert_close(out[..., :-1, 2:], z[..., 1:, :-2], atol=1e-5, rtol=1e-5)
    alix = ALIX().eval()
    assert alix(z) is z
    torch.testing.assert_close(alix(z, relu=True), F.relu(z), rtol=0, atol=0)  # the encoder's call


@pytest.mark.parametrize("shape", [(2, 3, 7, 6), (1, 2, 2, 5), (1, 1, 1, 4)])
@pytest.mark.parametrize("dh,dw", [(0.3, -0.6), (-2.5, 2.2), (1.0, -2.0), (2.4999, 0.0)])
def test_alix_shift_backward_is_the_adjoint(shape, dh, dw, shift_impl):
    """The hand-written backward (gathers, border sums) against autograd's numerical Jacobian, in
    both memory formats, including maps smaller than the shift (every row clamped)."""
    z = torch.randn(*shape, dtype=torch.float64)
    s = torch.tensor([dh, dw], dtype=torch.float64)
    for zz in (z, z.contiguous(memory_format=torch.channels_last)):
        zz = zz.detach().requires_grad_()
        assert torch.autograd.gradcheck(lambda t: shift_bilinear(t, s), (zz,))


def test_alix_keeps_channels_last_and_bf16(shift_impl):
    torch.manual_seed(0)
    z = torch.randn(2, 3, 9, 9)
    zc = z.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    out = shift_bilinear(zc, torch.tensor([0.4, -1.3]))
    assert out.dtype == torch.bfloat16 and out.is_contiguous(memory_format=torch.channels_last)
    ref = torch.from_numpy(np.stack([four_term(z[i].double().numpy(), 0.4, -1.3) for i in range(2)]))
    torch.testing.assert_close(out.double(), ref, atol=0.05, rtol=0.02)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("delta", [(0.37, -1.81), (-2.5, 2.5), (2.0, -0.0), (-0.001, 0.999)])
@pytest.mark.parametrize("relu", [False, True])
def test_fused_kernel_matches_the_reference(channels_last, dtype, delta, relu):
    """The fused CPU kernel (one pass each way) computes the reference's values and gradients, at the
    shapes A-LIX sees (odd sizes, maps smaller than the shift), keeping dtype and memory format; with
    relu, those of F.relu then the reference (ReLU's derivative included)."""
    alix_shift_kernel.cache_clear()
    assert alix_shift_kernel() is not None, "the fused A-LIX kernel did not build (C++ compiler, ninja)"
    torch.manual_seed(0)
    s = torch.tensor(delta)
    for shape in [(3, 5, 9, 7), (2, 16, 13, 13), (2, 3, 2, 1)]:
        z = torch.randn(shape).to(dtype)
        if channels_last:
            z = z.contiguous(memory_format=torch.channels_last)
        g = torch.randn(shape).to(dtype)
        za, zb = z.clone().requires_grad_(), z.clone().requires_grad_()
        out, ref = shift_bilinear(za, s, relu=relu), shift_separable(F.relu(zb) if relu else zb, s)
        assert out.dtype == dtype and out.is_contiguous(memory_format=z_format(z)), shape
        (ga,), (gb,) = torch.autograd.grad(out, za, g), torch.autograd.grad(ref, zb, g)
        tol = dict(atol=2e-6, rtol=1e-5) if dtype == torch.float32 else dict(atol=0.06, rtol=0.02)
        torch.testing.assert_close(out.float(), ref.float(), **tol)
        torch.testing.assert_close(ga.float(), gb.float(), **tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_alix_gradient_of_a_flattened_channels_last_map_stays_channels_last(dtype, shift_impl):
    """The gradient of a flattened map arrives in (C, H, W) order, here a slice of a wider input's
    gradient as in the heads; ∂L/∂z is still the adjoint's (the reference's) and keeps z's layout."""
    torch.manual_seed(0)
    z = torch.randn(3, 8, 9, 7).to(dtype).contiguous(memory_format=torch.channels_last)
    s, extra = torch.tensor([0.6, -1.4]), torch.randn(3, 5).to(dtype)
    w = torch.randn(3, 8 * 9 * 7 + 5).to(dtype)
    za, zb = z.clone().requires_grad_(), z.clone().requires_grad_()
    # autograd.grad hands back the gradient as computed (.grad would be laid out as z regardless)
    (ga,) = torch.autograd.grad((torch.cat([shift_bilinear(za, s).flatten(1), extra], 1) * w).sum(), za)
    (gb,) = torch.autograd.grad((torch.cat([shift_separable(zb, s).flatten(1), extra], 1) * w).sum(), zb)
    assert ga.is_contiguous(memory_format=torch.channels_last)
    tol = dict(atol=2e-6, rtol=1e-5) if dtype == torch.float32 else dict(atol=0.06, rtol=0.02)
    torch.testing.assert_close(ga.float(), gb.float(), **tol)


def z_format(z: torch.Tensor) -> torch.memory_format:
    return torch.contiguous_format if z.is_contiguous() else torch.channels_last


def test_a_killed_builds_leftover_lock_does_not_stop_the_next_build(monkeypatch, tmp_path):
    """A build killed mid-way leaves torch's ``lock`` file in its folder, and torch's ``load`` waits for it
    for ever (it hung a CI run). The next build removes it under its own flock and goes on."""
    import torch.utils.cpp_extension as cpp

    from casog import kernels

    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    isa = torch.backends.cpu.get_cpu_capability().lower()
    folder = kernels.build_directory(f"casog_alix_shift_{isa}")
    (folder / "lock").write_text("")  # what the killed build left
    seen = {}

    def fake_load(name, sources, build_directory, **kw):
        seen.update(name=name, folder=build_directory, lock_left=(Path(build_directory) / "lock").exists())
        return "built"

    monkeypatch.setattr(cpp, "load", fake_load)
    alix_shift_kernel.cache_clear()
    try:
        assert alix_shift_kernel() == "built"
    finally:
        alix_shift_kernel.cache_clear()
    assert seen == {"name": f"casog_alix_shift_{isa}", "folder": str(folder), "lock_left": False}
    assert folder.parent.parent == tmp_path and f"torch{torch.__version__}" in folder.parent.name


def test_fused_kernel_is_off_on_request(monkeypatch):
    monkeypatch.setenv(ENV, "torch")
    alix_shift_kernel.cache_clear()
    assert alix_shift_kernel() is None and not fused_shift_applies(torch.zeros(1, 1, 2, 2))
    monkeypatch.setenv(ENV, "fast")
    alix_shift_kernel.cache_clear()
    with pytest.raises(ValueError, match="auto' or 'torch"):
        alix_shift_kernel()
    monkeypatch.delenv(ENV)
    alix_shift_kernel.cache_clear()
    assert fused_shift_applies(torch.zeros(1, 1, 2, 2))
    assert not fused_shift_applies(torch.zeros(1, 1, 2, 2, dtype=torch.float16))


@pytest.mark.parametrize("channels_last", [False, True])
def test_compiled_alix_calls_the_kernel_in_one_graph(channels_last):
    """Under torch.compile the kernel is the custom operator ``casog::alix_shift`` inside the graph
    (no graph break, no traced reference), and its values and gradients are the eager ones."""
    torch._dynamo.reset()
    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    def f(z, s):
        return (shift_bilinear(torch.relu(z), s) * 2).sum(dim=1)

    z = torch.randn(2, 3, 7, 6)
    if channels_last:
        z = z.contiguous(memory_format=torch.channels_last)
    s = torch.tensor([0.4, -1.3])
    z1, z2 = z.clone().requires_grad_(), z.clone().requires_grad_()
    out = torch.compile(f, backend=backend, fullgraph=True)(z1, s)
    ref = f(z2, s)
    assert len(graphs) == 1
    targets = {n.target for n in graphs[0].graph.nodes if n.op == "call_function"}
    assert torch.ops.casog.alix_shift.default in targets
    torch.testing.assert_close(out, ref)
    out.square().sum().backward()
    ref.square().sum().backward()
    torch.testing.assert_close(z1.grad, z2.grad)
    torch.testing.assert_close(out, (shift_separable(torch.relu(z), s) * 2).sum(dim=1))


def test_alix_compiled_by_inductor_keeps_the_kernels_values_and_gradients(monkeypatch):
    """Inductor (what ``compile=True`` uses) around the custom operator: the strides it is told
    (``register_fake``) are the ones the kernel returns, in both layouts, forward and backward; and the
    compiled graph does call the kernel (asked eagerly first, as ``compile=True`` does)."""
    import casog.kernels as kernels

    torch._dynamo.reset()
    assert kernels.kernel_available()
    calls, run = [], kernels._run
    monkeypatch.setattr(kernels, "_run", lambda fn, *a: calls.append(fn) or run(fn, *a))
    f = lambda z, s: torch.tanh(shift_bilinear(z * 1.5, s))  # noqa: E731
    fc = torch.compile(f, fullgraph=True)
    s = torch.tensor([-0.7, 1.2])
    for z in (torch.randn(2, 3, 6, 5), torch.randn(2, 3, 6, 5).contiguous(memory_format=torch.channels_last)):
        z1, z2 = z.clone().requires_grad_(), z.clone().requires_grad_()
        out, ref = fc(z1, s), torch.tanh(shift_separable(z2 * 1.5, s))
        torch.testing.assert_close(out, ref)
        g = torch.randn_like(ref)
        (out * g).sum().backward()
        (ref * g).sum().backward()
        torch.testing.assert_close(z1.grad, z2.grad)
    assert {"shift_forward", "shift_backward"} <= set(calls)


def test_a_failed_kernel_build_falls_back_to_the_reference_with_a_warning(monkeypatch, caplog):
    import torch.utils.cpp_extension as ext

    def no_compiler(*a, **k):
        raise RuntimeError("no C++ compiler")

    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setattr(ext, "load", no_compiler)
    alix_shift_kernel.cache_clear()
    try:
        z = torch.randn(2, 3, 6, 5, requires_grad=True)
        out = shift_bilinear(z, torch.tensor([0.4, -1.2]))
        assert alix_shift_kernel() is None and "no C++ compiler" in caplog.text
        torch.testing.assert_close(out, shift_separable(z, torch.tensor([0.4, -1.2])))
    finally:
        alix_shift_kernel.cache_clear()


def test_alix_shift_is_shared_across_batch_and_within_range():
    torch.manual_seed(0)
    alix = ALIX(shift_init=2.0, shift_max=2.5).train()
    shifts = torch.stack([alix.sample_shift(torch.device("cpu")) for _ in range(2000)])
    assert shifts.abs().max() <= 2.0 and shifts.abs().max() > 1.9
    z = torch.randn(1, 2, 9, 9).expand(4, 2, 9, 9)
    out = alix(z)  # identical inputs give identical outputs: one shift for the whole batch
    assert torch.equal(out[0], out[3])


def test_nd_matches_hand_computation():
    g = torch.ones(2, 1, 3, 3)
    g[:, :, 1, 1] = 2.0  # a spike in the middle; every other pixel is its neighbour
    # centre: its 8 neighbours are 1 → D = 1, mean neighbour² = 1 → log 2.
    # each other pixel: one neighbour is 2, seven are 1 (replicate border) → D = 1/8, mean² = 11/8.
    expected = (math.log(2) + 8 * math.log(1 + 1 / 11)) / 9
    assert normalized_discontinuity(g).item() == pytest.approx(expected, rel=1e-6)
    centre = (math.log(1 + 1 / 4) + 8 * math.log(1 + 1 / 8)) / 9  # the printed ∇ẑ² denominator
    assert normalized_discontinuity(g, "centre").item() == pytest.approx(centre, rel=1e-6)
    assert normalized_discontinuity(torch.ones(1, 2, 4, 4)).item() == pytest.approx(0.0)


def test_alix_hook_captures_nd_of_output_gradient_in_float32():
    torch.manual_seed(0)
    alix = ALIX().train()
    z = torch.randn(4, 3, 6, 6, requires_grad=True)
    out = alix(z, measure=True)
    out.retain_grad()
    (out.sin() * torch.randn_like(out)).sum().backward()
    assert alix.nd.dtype == torch.float32
    assert alix.nd.item() == pytest.approx(normalized_discontinuity(out.grad).item())


@pytest.mark.parametrize("nd,direction", [(0.9, +1), (0.2, -1)])
def test_shift_range_rises_above_target_nd_and_falls_below(nd, direction):
    alix = ALIX(shift_init=1.0, shift_max=2.5)
    opt = torch.optim.SGD([alix.shift_param], lr=0.1)
    before = alix.shift_range.item()
    shift_loss(alix.shift_range, torch.tensor(nd), 0.535).backward()
    opt.step()
    alix.project_()
    assert (alix.shift_range.item() - before) * direction > 0


def test_shift_range_is_clamped():
    alix = ALIX(shift_init=2.4, shift_max=2.5)
    with torch.no_grad():
        alix.shift_param += 5.0
    alix.project_()
    assert alix.shift_range.item() == pytest.approx(2.5)
    with torch.no_grad():
        alix.shift_param -= 9.0
    alix.project_()
    assert alix.shift_range.item() == 0.0


def test_ensemble_members_are_independent_mlps():
    torch.manual_seed(0)
    m = EnsembleMLP(7, 5, 2, 3, ensemble=2)
    x = torch.randn(4, 7)
    out = m(x)  # (E, B, out)
    for e in range(2):
        h = x
        for i, (w, b) in enumerate(zip(m.weights, m.biases, strict=True)):
            h = h @ w[e] + b[e]
            h = F.relu(h) if i < 2 else h
        torch.testing.assert_close(out[e], h)


def test_l2_projection_bounds_every_weight_matrix():
    m = EnsembleMLP(50, 40, 2, 10, ensemble=2)
    with torch.no_grad():
        m.weights[0][1] *= 100  # only member 1 of layer 0 is outside the ball
    small = m.weights[1].detach().clone()
    m.project_l2_(5.0)
    for w in m.weights:
        assert (w.flatten(1).norm(dim=1) <= 5.0 + 1e-4).all()
    assert m.weights[0][1].norm().item() == pytest.approx(5.0, rel=1e-5)
    if small.flatten(1).norm(dim=1).max() < 5.0:
        assert torch.equal(m.weights[1], small)  # inside the ball: untouched


def test_network_shapes_at_paper_size():
    cfg = NetConfig()
    assert cfg.conv_out_shape == (32, 30, 30)  # 140 → 69 → 34 → 32 → 30
    net = CasogNet(NetConfig(downsample=4, hidden=32))
    obs = torch.randint(0, 2, (3, 2, 140, 140), dtype=torch.uint8)
    feat = net.features(net.preprocess(obs, obs), torch.tensor([10, 0, 9]))
    assert feat.shape == (3, net.cfg.feature_dim)
    assert net.policy_logits(feat).shape == (3, 10)
    assert net.q_values(feat).shape == (2, 3, 10)


def test_max_pool_keeps_thin_wire():
    net = CasogNet(NetConfig(downsample=2, hidden=8))
    obs = torch.zeros(1, 2, 140, 140)
    obs[0, 1, 71, 10:100] = 1  # a 1-pixel line
    x = net.preprocess(obs, obs)
    assert x.shape == (1, 4, 70, 70) and x[0, 1].sum() == 45 and set(x.unique().tolist()) == {0.0, 1.0}


def test_unpack_bits_inverts_numpy_packbits():
    rng = np.random.default_rng(0)
    bits = rng.random((5, 140 * 140 + 3)) < 0.4  # length not a multiple of 8
    packed = np.packbits(bits, axis=1)
    out = unpack_bits(torch.from_numpy(packed), bits.shape[1]).numpy()
    np.testing.assert_array_equal(out, bits.astype(np.uint8))


def test_unpack_bits_channels_last_is_unpack_bits_with_the_channel_innermost():
    """The (N, C, n_bytes) planes unpacked into (N, n_bits, C): pixel p of channel c is bit p of plane c."""
    rng = np.random.default_rng(1)
    for c in (4, 3):  # 4: the network's planes, unpacked as int32 words; 3: the general path
        bits = rng.random((3, c, 7 * 9)) < 0.5  # 63 bits: the last byte is padding
        packed = torch.from_numpy(np.packbits(bits, axis=2))
        out = unpack_bits_channels_last(packed, 63)
        assert out.shape == (3, 63, c)
        np.testing.assert_array_equal(out.numpy(), bits.transpose(0, 2, 1).astype(np.uint8))


def test_bf16_conv_path_close_to_float32():
    torch.manual_seed(0)
    net32 = CasogNet(NetConfig(downsample=2, hidden=16, alix=False))
    net16 = CasogNet(NetConfig(downsample=2, hidden=16, alix=False, bf16=True, channels_last=True))
    net16.load_state_dict(net32.state_dict())
    x = (torch.rand(4, 4, 140, 140) > 0.8).float()
    pa = torch.tensor([10, 1, 2, 3])
    f32, f16 = net32.features(net32.prepare(x), pa), net16.features(net16.prepare(x), pa)
    assert f16.dtype == torch.bfloat16  # the heads' hidden layers take bf16 features as they are
    torch.testing.assert_close(f16.float(), f32, atol=0.05, rtol=0.05)
    # The heads' output layers compute in float32: Q and the logits the losses read are float32.
    q32, q16 = net32.q_values(f32), net16.q_values(f16)
    assert q16.dtype == torch.float32 and net16.policy_logits(f16).dtype == torch.float32
    torch.testing.assert_close(q16, q32, atol=0.02, rtol=0.05)
