"""cdp_core.optim.Adam: the updates of torch.optim.Adam bit for bit (fused and single-tensor),
torch's state_dict layout both ways, and no torch._dynamo import (its reason to exist)."""
import io
import os
import subprocess
import sys

import pytest
import torch

from cdp_core.optim import Adam


def net(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.ReLU(), torch.nn.Linear(16, 2))


def saved_and_loaded(state):
    """As a checkpoint carries it: through torch.save and torch.load(weights_only=True)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def train(model, opt, steps, seed=1, skip_bias_every=3):
    gen = torch.Generator().manual_seed(seed)
    for step in range(steps):
        x = torch.randn(32, 5, generator=gen)
        loss = model(x).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if step % skip_bias_every == 0:  # a parameter without a gradient is left alone
            model[2].bias.grad = None
        opt.step()


@pytest.mark.parametrize("fused", [True, False])
def test_its_updates_are_torch_adams_bit_for_bit(fused):
    ours, theirs = net(), net()
    train(ours, Adam(ours.parameters(), lr=3e-3, fused=fused), 40)
    train(theirs, torch.optim.Adam(theirs.parameters(), lr=3e-3, fused=fused), 40)
    for a, b in zip(ours.parameters(), theirs.parameters()):
        assert torch.equal(a, b)
    assert not torch.equal(ours[0].weight, net()[0].weight)  # it did train


@pytest.mark.parametrize("fused", [True, False])
def test_a_state_dict_of_either_resumes_the_other_exactly(fused):
    reference = net()
    ref_opt = torch.optim.Adam(reference.parameters(), lr=1e-3, fused=fused)
    train(reference, ref_opt, 20)

    ours = net()
    ours.load_state_dict(reference.state_dict())
    our_opt = Adam(ours.parameters(), lr=0.5, fused=fused)
    our_opt.load_state_dict(saved_and_loaded(ref_opt.state_dict()))
    assert our_opt.lr == 1e-3  # the group's rate comes back, as torch's does
    train(reference, ref_opt, 15, seed=2)
    train(ours, our_opt, 15, seed=2)
    for a, b in zip(ours.parameters(), reference.parameters()):
        assert torch.equal(a, b)

    back = net()
    back.load_state_dict(ours.state_dict())
    back_opt = torch.optim.Adam(back.parameters(), lr=0.5, fused=fused)
    back_opt.load_state_dict(saved_and_loaded(our_opt.state_dict()))
    train(back, back_opt, 10, seed=3)
    train(ours, our_opt, 10, seed=3)
    for a, b in zip(ours.parameters(), back.parameters()):
        assert torch.equal(a, b)


def test_a_state_of_other_shapes_is_refused_and_changes_nothing():
    model = net()
    opt = Adam(model.parameters(), lr=1e-3, fused=True)
    train(model, opt, 3)
    before = {i: {k: v.clone() for k, v in s.items()} for i, s in opt.state.items()}
    other = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    other_opt = Adam(other.parameters(), lr=1e-2, fused=True)
    train(other, other_opt, 3)
    with pytest.raises(ValueError, match="shape"):
        opt.load_state_dict(other_opt.state_dict())
    fewer = Adam(list(other.parameters())[:2], lr=1e-2)
    with pytest.raises(ValueError, match="parameters"):
        opt.load_state_dict(fewer.state_dict())
    assert opt.lr == 1e-3
    for i, s in opt.state.items():
        for k, v in s.items():
            assert torch.equal(v, before[i][k])


def test_building_and_stepping_it_does_not_import_torch_dynamo():
    code = ("import sys, torch; from cdp_core.optim import Adam; m = torch.nn.Linear(2, 2); "
            "o = Adam(m.parameters(), 1e-3, fused=True); m(torch.ones(1, 2)).sum().backward(); "
            "o.step(); o.zero_grad(); o.load_state_dict(o.state_dict()); "
            "print('torch._dynamo' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}  # this checkout's cdp_core
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    assert out.stdout.strip() == "False"
