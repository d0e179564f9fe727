"""The meta-policy's own GATv2 layer against torch-geometric's ``GATv2Conv``."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from kix_cli.knowledge.gatv2 import GATv2Layer, add_pool, reference_gatv2


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize(("in_channels", "edge_dim"), [(11, 4), (64, 5)])
def test_a_seed_builds_the_parameters_gatv2conv_would(
    seed: int, in_channels: int, edge_dim: int
) -> None:
    """Same names, shapes and values, and torch's generator left where GATv2Conv
    leaves it: a seeded run builds the same meta-policy either way."""
    from torch_geometric.nn import GATv2Conv

    torch.manual_seed(seed)
    reference = GATv2Conv(in_channels, 16, heads=4, edge_dim=edge_dim, share_weights=True)
    after_reference = torch.rand(3)
    torch.manual_seed(seed)
    ours = GATv2Layer(in_channels, 16, heads=4, edge_dim=edge_dim)
    after_ours = torch.rand(3)
    expected, got = reference.state_dict(), ours.state_dict()
    assert list(got) == list(expected)
    for name, value in expected.items():
        assert torch.equal(got[name], value), name
    assert torch.equal(after_ours, after_reference)


def test_a_gatv2conv_state_dict_loads_strictly() -> None:
    """Checkpoints written while the meta-policy held GATv2Conv layers load as they are."""
    from torch_geometric.nn import GATv2Conv

    reference = GATv2Conv(8, 16, heads=4, edge_dim=4, share_weights=True)
    ours = GATv2Layer(8, 16, heads=4, edge_dim=4)
    ours.load_state_dict(reference.state_dict(), strict=True)
    assert ours.lin_r is ours.lin_l
    assert torch.equal(ours.lin_l.weight, reference.lin_l.weight)


def test_the_reference_forward_is_gatv2conv_and_leaves_the_generator_alone() -> None:
    from torch_geometric.nn import GATv2Conv

    torch.manual_seed(3)
    conv = GATv2Conv(6, 16, heads=4, edge_dim=4, share_weights=True)
    layer = GATv2Layer(6, 16, heads=4, edge_dim=4)
    layer.load_state_dict(conv.state_dict())
    x = torch.randn(7, 6)
    edge_index = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 0], [1, 2, 3, 4, 5, 6, 0, 0]])
    edge_attr = torch.eye(4)[torch.tensor([0, 1, 2, 3, 0, 1, 2, 3])]
    state = torch.random.get_rng_state()
    got = reference_gatv2(layer, x, edge_index, edge_attr)
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.testing.assert_close(got, conv(x, edge_index, edge_attr), rtol=0, atol=0)
    got.sum().backward()
    assert layer.att.grad is not None and layer.lin_l.weight.grad is not None


def test_add_pool_is_global_add_pool() -> None:
    from torch_geometric.nn import global_add_pool

    torch.manual_seed(0)
    h = torch.randn(20, 64)
    batch = torch.tensor(sorted(torch.randint(0, 6, (20,)).tolist()))
    torch.testing.assert_close(
        add_pool(h, batch, size=7), global_add_pool(h, batch, size=7), rtol=0, atol=0
    )


def test_building_and_running_an_agent_does_not_import_torch_geometric() -> None:
    """torch-geometric's import costs seconds of every command's start-up."""
    code = (
        "import sys\n"
        "import kix_cli.knowledge.metapolicy, kix_cli.knowledge.metapolicy_numpy\n"
        "import kix_cli.learning.kix, kix_cli.agent, kix_cli.api\n"
        "print('torch_geometric' in sys.modules)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "False"


def test_compiled_gatv2_gradient_is_the_derivative() -> None:
    """The kernels' hand-written backward against finite differences in float64
    (``gradcheck``), for every input with a gradient: the layer's input and
    ``lin_l`` (through torch's ``Linear``), ``lin_edge``, ``att`` and the bias. The
    edges include a target with several sources, self-loops with mean attributes and
    negative messages, so both branches of the leaky ReLU and the softmax's Jacobian
    count. Then the layer's output and gradients against torch's fused layer."""
    from kix_cli.knowledge.gatv2_kernels import _GATv2Attention, compiled_gatv2
    from kix_cli.knowledge.metapolicy import _with_mean_self_loops, fused_gatv2

    torch.manual_seed(3)
    layer = GATv2Layer(5, 3, heads=2, edge_dim=4).double()
    with torch.no_grad():
        for p in layer.parameters():
            p.mul_(3.0)
    edge_index = torch.tensor([[0, 0, 0, 1, 2, 3, 4, 1], [1, 2, 3, 2, 1, 0, 0, 4]])
    edge_attr = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 3, 0, 1, 2, 3]), 4).double()
    src, dst, attr = _with_mean_self_loops(5, edge_index, edge_attr)
    x = torch.randn(5, 5, dtype=torch.float64, requires_grad=True)
    lin_l, lin_edge = layer.lin_l, layer.lin_edge
    parameters = (lin_l.weight, lin_l.bias, lin_edge.weight, layer.att, layer.bias)

    def attention(x, weight, bias, edge_weight, att, out_bias):
        h = torch.nn.functional.linear(x, weight, bias)
        return _GATv2Attention.apply(h, edge_weight, att, out_bias, attr, src, dst, 0.2, 2)

    inputs = (x, *(p.detach().clone().requires_grad_() for p in parameters))
    out = attention(*inputs)
    assert (out < 0).any() and (out > 0).any()
    assert torch.autograd.gradcheck(attention, inputs, eps=1e-6, atol=1e-6)

    grads = []
    for layer_fn in (fused_gatv2, compiled_gatv2):
        layer.zero_grad()
        x.grad = None
        out = layer_fn(layer, x, src, dst, attr)
        (out * torch.linspace(-1, 2, 6)).sum().backward()
        grads.append([out.detach(), x.grad.clone(), *(p.grad.clone() for p in parameters)])
    for reference, compiled in zip(*grads):
        torch.testing.assert_close(compiled, reference, rtol=1e-10, atol=1e-10)
