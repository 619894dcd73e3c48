"""tanh through sigmoid: the same function and derivative as torch's to float rounding."""

from __future__ import annotations

import torch

from cimorl.modules.activations import Tanh, tanh


def test_values_and_gradients_are_torch_tanh_to_float_rounding():
    x = torch.cat(
        [torch.linspace(-30, 30, 100_001), torch.tensor([0.0, float("inf"), -float("inf")])]
    )
    y = tanh(x)
    torch.testing.assert_close(y, torch.tanh(x), rtol=0, atol=3e-7)
    assert y[-2] == 1 and y[-1] == -1 and y.abs().max() <= 1  # saturates, stays in [-1, 1]
    assert torch.isnan(tanh(torch.full((5000,), float("nan")))).all()
    leaf = torch.randn(8, 1000, requires_grad=True)
    (grad,) = torch.autograd.grad(tanh(leaf).square().sum(), leaf)
    (ref,) = torch.autograd.grad(torch.tanh(leaf).square().sum(), leaf)
    torch.testing.assert_close(grad, ref, rtol=0, atol=2e-6)
    # second derivatives too (a gradient penalty or a Jacobian's gradient)
    (g,) = torch.autograd.grad(tanh(leaf).sum(), leaf, create_graph=True)
    (g_ref,) = torch.autograd.grad(torch.tanh(leaf).sum(), leaf, create_graph=True)
    (gg,) = torch.autograd.grad(g.sum(), leaf)
    (gg_ref,) = torch.autograd.grad(g_ref.sum(), leaf)
    torch.testing.assert_close(gg, gg_ref, rtol=0, atol=2e-6)


def test_function_transforms_and_the_inputs_left_to_torch():
    xs = torch.randn(3, 5000)
    torch.testing.assert_close(torch.vmap(tanh)(xs), torch.tanh(xs), rtol=0, atol=3e-7)
    jac = torch.func.jacrev(lambda v: tanh(v.expand(5000)).sum())(torch.tensor(0.3))
    torch.testing.assert_close(
        jac, 5000 * (1 - torch.tanh(torch.tensor(0.3)) ** 2), rtol=1e-5, atol=0
    )
    # small, double and non-float32 inputs are torch's own tanh, bit for bit
    small = torch.randn(100)
    assert torch.equal(tanh(small), torch.tanh(small))
    double = torch.randn(5000, dtype=torch.float64)
    assert torch.equal(tanh(double), torch.tanh(double))
    assert isinstance(Tanh(), torch.nn.Tanh)
    big = torch.randn(5000)
    assert torch.equal(Tanh()(big), tanh(big))


def test_torch_compile_traces_torch_tanh(monkeypatch):
    big = torch.randn(5000)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    assert torch.equal(tanh(big), torch.tanh(big))  # inductor fuses its own
