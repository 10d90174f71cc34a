import torch

from ira.optim import FlatAdam


def test_flat_adam_matches_torch_adam():
    torch.manual_seed(0)
    p_ref = torch.randn(50, requires_grad=True)
    flat = p_ref.detach().clone()
    ref = torch.optim.Adam([p_ref], lr=3e-4)
    ours = FlatAdam(flat, lr=3e-4)
    for _ in range(100):
        g = torch.randn(50)
        p_ref.grad = g.clone()
        ref.step()
        ours.step(g)
    assert torch.allclose(flat, p_ref.detach(), rtol=0, atol=1e-6)
    state = ours.state_dict()
    other = FlatAdam(flat.clone(), lr=3e-4)
    other.load_state_dict(state)
    assert other.steps == 100 and torch.equal(other.exp_avg_sq, ours.exp_avg_sq)
