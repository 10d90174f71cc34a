"""The batched critic ensemble and flat parameters against plain layers and hand values."""

import numpy as np
import torch
from torch import nn

from ira.networks import Actor, EnsembleCritic, flat_grad, flatten_parameters_


def test_critic_hand_computed():
    c = EnsembleCritic(1, 1, num_members=1, hidden=(2,))
    with torch.no_grad():
        c.weights[0].copy_(torch.tensor([[[1.0, -1.0], [2.0, 0.0]]]))
        c.biases[0].copy_(torch.tensor([[[0.0, 0.5]]]))
        c.weights[1].copy_(torch.tensor([[[1.0], [2.0]]]))
        c.biases[1].copy_(torch.tensor([[[0.1]]]))
    q, phi = c.features(torch.tensor([[1.0]]), torch.tensor([[0.5]]))
    # x W1 + b1 = [2, -0.5] -> relu [2, 0] -> q = 2 + 0.1
    assert torch.allclose(phi, torch.tensor([[[2.0, 0.0]]]))
    assert torch.allclose(q, torch.tensor([[2.1]]))


def test_ensemble_equals_separate_mlps():
    torch.manual_seed(0)
    c = EnsembleCritic(5, 3, num_members=2, hidden=(8, 8))
    obs, act = torch.randn(7, 5), torch.rand(7, 3) * 2 - 1
    q, phi = c.features(obs, act)
    for e in range(2):
        x = torch.cat([obs, act], 1)
        h = torch.relu(x @ c.weights[0][e] + c.biases[0][e])
        h = torch.relu(h @ c.weights[1][e] + c.biases[1][e])
        assert torch.allclose(phi[e], h, atol=1e-6)
        assert torch.allclose(q[e], (h @ c.weights[2][e] + c.biases[2][e]).squeeze(-1), atol=1e-6)
    assert torch.allclose(c.q1(obs, act), q[0], atol=1e-6)
    # per-member inputs [E, N, A]
    acts = torch.stack([act, -act])
    q2 = c(obs, acts)
    assert torch.allclose(q2[1], c(obs, -act)[1], atol=1e-6)


def test_init_matches_nn_linear_bounds():
    c = EnsembleCritic(10, 6, 2, (256, 256))
    bound = 1 / 16.0
    assert c.weights[0].abs().max() <= 1 / 4.0 and c.weights[1].abs().max() <= bound
    assert c.weights[1].abs().max() > 0.9 * bound
    a = Actor(17, 6)
    assert a.layers[1].weight.abs().max() <= bound


def test_flatten_parameters_shares_storage_and_grads():
    torch.manual_seed(0)
    net = Actor(4, 2, (3,))
    before = [p.detach().clone() for p in net.parameters()]
    x = torch.randn(5, 4)
    y0 = net(x)
    flat = flatten_parameters_(net)
    assert flat.numel() == sum(b.numel() for b in before)
    assert torch.allclose(net(x), y0)
    with torch.no_grad():
        flat.add_(1.0)
    assert all(torch.allclose(p, b + 1) for p, b in zip(net.parameters(), before))
    params = list(net.parameters())
    g = flat_grad(net(x).sum(), params)
    ref = nn.utils.parameters_to_vector(torch.autograd.grad(net(x).sum(), params))
    assert torch.allclose(g, ref)


def test_act_one_is_forward_and_follows_the_live_parameters():
    torch.manual_seed(0)
    net = Actor(17, 6)
    obs = torch.randn(17)

    def check():
        ref = net(obs.unsqueeze(0))[0].detach().numpy()
        got = net.act_one(obs.numpy())
        assert got.dtype == np.float32 and got.shape == (6,)
        # fp32 sums of 256 products in another order: a few units of 2^-24 per term.
        np.testing.assert_allclose(got, ref, rtol=0, atol=256 * 2.0**-24 * 8)

    check()
    flat = flatten_parameters_(net)  # re-binds every parameter: the views must follow
    check()
    with torch.no_grad():
        flat.mul_(1.5)  # an in-place optimizer step is seen without a rebuild
    check()
    assert not np.allclose(net.act_one(np.zeros(17, np.float32)),
                           Actor(17, 6).act_one(np.zeros(17, np.float32)))


def test_gaussian_act_one_is_the_torch_sample():
    from ira.networks import SquashedGaussianActor

    torch.manual_seed(1)
    net = SquashedGaussianActor(17, 6, log_std_min=-5.0, log_std_max=0.5)
    with torch.no_grad():
        net.layers[-1].bias[6:] = torch.linspace(-9.0, 3.0, 6)  # both clamp bounds are hit
    obs, eps = torch.randn(17), torch.randn(6)
    mean, log_std = (t[0] for t in net.distribution(obs.unsqueeze(0)))
    tol = 256 * 2.0**-24 * 8
    np.testing.assert_allclose(net.act_one(obs.numpy()), torch.tanh(mean).detach().numpy(),
                               rtol=0, atol=tol)
    sample = torch.tanh(mean + torch.exp(log_std) * eps).detach().numpy()
    got = net.act_one(obs.numpy(), eps.numpy())
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, sample, rtol=0, atol=tol)


def test_tanh_mlp_forward_one_is_forward():
    from ira.networks import TanhMLP

    torch.manual_seed(2)
    net = TanhMLP(17, 6, (64, 64), out_gain=1.0)
    x = torch.randn(17)
    ref = net(x.unsqueeze(0))[0].detach().numpy()
    np.testing.assert_allclose(net.forward_one(x.numpy()), ref, rtol=0, atol=64 * 2.0**-24 * 8)
