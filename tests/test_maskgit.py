import math

import pytest
import torch

from gats_mm.core.maskgit import cosine_schedule, decode, guided_logits, mask_tokens, masked_weight, maskgit_loss

MASK = 16  # codes 0..15, [MASK] = 16


def test_cosine_schedule_runs_from_all_to_none():
    ratios = torch.linspace(0, 1, 11)
    values = cosine_schedule(ratios)
    assert values[0] == 1 and values[-1] < 1e-6 and (values[1:] < values[:-1]).all()


def test_mask_tokens_follows_the_schedule_and_is_seeded():
    codes = torch.randint(0, MASK, (64, 20), generator=torch.Generator().manual_seed(0))
    inputs, mask = mask_tokens(codes, MASK, torch.Generator().manual_seed(1))
    assert torch.equal(inputs[mask], torch.full_like(inputs[mask], MASK))
    assert torch.equal(inputs[~mask], codes[~mask])
    assert (mask.sum(1) >= 1).all() and mask.float().mean() > 0.5  # E[cos(pi r / 2)] = 2 / pi
    again, mask_again = mask_tokens(codes, MASK, torch.Generator().manual_seed(1))
    assert torch.equal(again, inputs) and torch.equal(mask_again, mask)


def test_loss_counts_masked_positions_only():
    g = torch.Generator().manual_seed(0)
    logits, targets = torch.randn(2, 5, MASK, generator=g), torch.randint(0, MASK, (2, 5), generator=g)
    mask = torch.tensor([[True, False, False, True, False], [False, True, False, False, False]])
    changed = logits.clone()
    changed[~mask] = torch.randn_like(changed[~mask])
    assert maskgit_loss(logits, targets, mask) == maskgit_loss(changed, targets, mask)
    expected = torch.nn.functional.cross_entropy(logits[mask], targets[mask])
    assert torch.allclose(maskgit_loss(logits, targets, mask), expected)
    with pytest.raises(ValueError, match="at least one masked"):
        maskgit_loss(logits, targets, torch.zeros_like(mask))


def test_a_weighted_loss_is_the_weighted_mean_over_masked_positions():
    g = torch.Generator().manual_seed(0)
    logits, targets = torch.randn(3, 6, MASK, generator=g), torch.randint(0, MASK, (3, 6), generator=g)
    mask = torch.rand(3, 6, generator=g) < 0.6
    mask[0, 0] = True
    assert torch.allclose(
        maskgit_loss(logits, targets, mask, weight=torch.ones(MASK)), maskgit_loss(logits, targets, mask)
    )
    weight = torch.ones(MASK)
    weight[targets[mask][0]] = 5.0  # one code of the masked ones weighs five
    nll = torch.nn.functional.cross_entropy(logits[mask], targets[mask], reduction="none")
    w = weight[targets[mask]]
    expected = (w * nll).sum() / w.sum()
    assert torch.allclose(maskgit_loss(logits, targets, mask, weight=weight), expected)
    total = maskgit_loss(logits, targets, mask, reduction="sum", weight=weight)
    assert torch.allclose(total / masked_weight(targets, mask, weight), expected)
    assert masked_weight(targets, mask) == mask.sum()


def test_guidance_in_the_papers_form():
    conditional, unconditional = torch.tensor([2.0, 0.0]), torch.tensor([1.0, 1.0])
    assert torch.equal(guided_logits(conditional, unconditional, 0.0), conditional)
    assert torch.equal(guided_logits(conditional, unconditional, 3.0), torch.tensor([5.0, -3.0]))


@pytest.mark.parametrize("iterations", [1, 4, 8])
def test_decode_recovers_what_a_sure_model_predicts_on_the_schedule(iterations):
    target = torch.randint(0, MASK, (3, 24), generator=torch.Generator().manual_seed(0))
    seen = []

    def predict(tokens):
        seen.append(int((tokens == MASK).sum(1)[0]))
        assert ((tokens == target) | (tokens == MASK)).all()  # decided tokens are never changed
        logits = torch.full((*tokens.shape, MASK + 1), -10.0)
        logits.scatter_(-1, target[..., None], 10.0)
        logits[..., MASK] = 50.0  # a model that prefers [MASK] is never sampled from there
        return logits

    codes = decode(predict, 3, 24, MASK, iterations=iterations, generator=torch.Generator().manual_seed(0))
    assert torch.equal(codes, target)
    expected = [24] + [math.floor(24 * math.cos(math.pi / 2 * t / iterations)) for t in range(1, iterations)]
    assert seen == expected  # one predict call per iteration, masked counts on the cosine schedule


def test_decode_is_seeded():
    def predict(tokens):
        return torch.zeros(*tokens.shape, MASK)  # uniform over the codes

    first = decode(predict, 2, 10, MASK, generator=torch.Generator().manual_seed(3))
    second = decode(predict, 2, 10, MASK, generator=torch.Generator().manual_seed(3))
    assert torch.equal(first, second) and (first < MASK).all()
    with pytest.raises(ValueError, match="iterations"):
        decode(predict, 2, 10, MASK, iterations=0)


def test_a_colder_sampling_temperature_sharpens_the_codes_and_zero_takes_the_likeliest():
    likeliest = torch.arange(10) % MASK
    logits = torch.zeros(10, MASK)
    logits[torch.arange(10), likeliest] = 1.0  # e / (e + 15): the likeliest code a sixth of the time

    def predict(tokens):
        return logits.expand(*tokens.shape, MASK)

    def hits(temperature):
        codes = decode(predict, 200, 10, MASK, generator=torch.Generator().manual_seed(0), temperature=temperature)
        return (codes == likeliest).float().mean()

    assert hits(1.0) < 0.3 < 0.9 < hits(0.1) and hits(0.0) == 1.0
    with pytest.raises(ValueError, match="temperature"):
        decode(predict, 2, 10, MASK, temperature=-1.0)
