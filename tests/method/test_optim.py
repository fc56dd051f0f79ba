"""``spike_clip``: a gradient spike must not freeze Adam (optim.SpikeClip).

Adam divides its step by the root of a slow running mean of squared gradients; one gradient a
thousand times the usual size then shrinks the following steps a thousandfold. The clip bounds
a step's gradient norm by a multiple of the median of the recent ones.
"""

from __future__ import annotations

import pytest
import torch

from geostyle_lab.method.optim import SpikeClip


def _param(grad) -> torch.nn.Parameter:
    p = torch.nn.Parameter(torch.zeros(len(grad), dtype=torch.float64))
    p.grad = torch.tensor(grad, dtype=torch.float64)
    return p


def test_typical_gradients_pass_unchanged():
    clip = SpikeClip(3.0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(100):
        g = (1.0 + 0.3 * torch.rand(4, generator=gen, dtype=torch.float64)).tolist()
        p = _param(g)
        assert clip([p]) == 1.0
        assert torch.equal(p.grad, torch.tensor(g, dtype=torch.float64))
    assert clip.clipped == 0


def test_a_spike_is_clipped_to_the_factor_times_the_median():
    clip = SpikeClip(3.0, window=10)
    for norm in [1.0, 2.0, 1.5, 1.0, 2.0]:
        clip([_param([norm, 0.0])])
    p = _param([0.0, 1000.0])
    scale = clip([p])
    assert float(p.grad.norm()) == pytest.approx(3.0 * 1.5)  # median of 1, 2, 1.5, 1, 2
    assert scale == pytest.approx(4.5 / 1000.0)
    assert clip.norms[-1] == pytest.approx(4.5) and clip.clipped == 1
    assert list(p.grad.tolist())[0] == 0.0  # the direction is kept


def test_the_norm_is_over_all_parameters_together():
    clip = SpikeClip(2.0)
    clip([_param([3.0]), _param([4.0])])  # norm 5
    a, b = _param([30.0]), _param([40.0])
    clip([a, b])
    assert float(torch.cat([a.grad, b.grad]).norm()) == pytest.approx(10.0)


def test_factor_zero_disables_and_the_first_step_is_never_clipped():
    off = SpikeClip(0.0)
    off([_param([1.0])])
    p = _param([1e6])
    assert off([p]) == 1.0 and float(p.grad) == 1e6
    first = SpikeClip(3.0)
    q = _param([1e6])
    assert first([q]) == 1.0 and float(q.grad) == 1e6


def test_state_round_trips():
    clip = SpikeClip(3.0, window=4)
    for n in [1.0, 2.0, 3.0, 4.0, 5.0, 1e3]:
        clip([_param([n])])
    other = SpikeClip(3.0, window=4)
    other.load_state_dict(clip.state_dict())
    assert other.norms == clip.norms[-4:] and other.clipped == clip.clipped == 1
    p, q = _param([100.0]), _param([100.0])
    assert clip([p]) == other([q]) and torch.equal(p.grad, q.grad)


def _adam_steps_after_a_spike(factor: float) -> tuple[float, float]:
    """Adam on a parameter with a constant gradient 1 and one spike of 1000 at step 20: the mean
    step size over steps 40-60, relative to the steps before the spike."""
    p = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
    opt = torch.optim.Adam([p], lr=0.01)
    clip = SpikeClip(factor)
    steps = []
    for i in range(60):
        before = float(p)
        p.grad = torch.full((1,), 1000.0 if i == 20 else 1.0, dtype=torch.float64)
        clip([p])
        opt.step()
        steps.append(abs(float(p) - before))
    return sum(steps[40:60]) / 20, sum(steps[10:20]) / 10


def test_without_the_clip_a_spike_freezes_adam_with_it_adam_goes_on():
    frozen, usual = _adam_steps_after_a_spike(0.0)
    assert frozen < 0.05 * usual  # steps shrunk twenty-fold and more: the optimization stops
    kept, usual = _adam_steps_after_a_spike(3.0)
    assert kept > 0.5 * usual
