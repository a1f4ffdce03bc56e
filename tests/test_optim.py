import pytest
import torch

from gats_mm.train.optim import optimizer_step, warmup_schedule


def test_schedule_warms_up_then_decays_to_zero():
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    schedule = warmup_schedule(optimizer, warmup=10, steps=100)
    rates = []
    for _ in range(100):
        rates.append(schedule.get_last_lr()[0])
        optimizer.step()
        schedule.step()
    assert rates[0] == pytest.approx(0.1) and max(rates) == pytest.approx(rates[9], rel=1e-2)
    assert schedule.get_last_lr()[0] == pytest.approx(0.0, abs=1e-12)


def test_constant_schedule_warms_up_then_holds_the_peak():
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    schedule = warmup_schedule(optimizer, warmup=4, steps=20, decay="constant")
    rates = []
    for _ in range(20):
        rates.append(schedule.get_last_lr()[0])
        optimizer.step()
        schedule.step()
    assert rates[:4] == pytest.approx([0.25, 0.5, 0.75, 1.0]) and rates[4:] == pytest.approx([1.0] * 16)
    with pytest.raises(ValueError, match="one of"):
        warmup_schedule(optimizer, 4, 20, decay="linear")


def test_a_non_finite_loss_stops_before_touching_the_weights():
    weight = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.Adam([weight], lr=0.1)
    schedule = warmup_schedule(optimizer, warmup=1, steps=10)
    optimizer_step((weight * 2).sum(), optimizer, schedule, at=1)
    before = weight.detach().clone()
    with pytest.raises(FloatingPointError, match="at step 2"):
        optimizer_step((weight * float("nan")).sum(), optimizer, schedule, at=2)
    assert torch.equal(weight.detach(), before)
