"""FG^2's attention dropout draws each sample's mask from that sample's seed (geosem.losses.reduce
.sample_draws), so a sample drops the same units whatever shard or batch position holds it."""

import pytest
import torch

from geosem.losses.reduce import sample_draws
from geosem.models.cross_attention import FG2Block, SampleDropout


def test_a_sample_drops_the_same_units_in_any_batch():
    drop = SampleDropout(0.5).train()
    x = torch.randn(4, 10, 6)
    seeds = torch.tensor([11, 22, 33, 44])
    with sample_draws(seeds):
        full, second_op = drop(x), drop(x)
    with sample_draws(seeds[[2, 0]]):  # another shard, another order
        part = drop(x[[2, 0]])
    assert torch.equal(part, full[[2, 0]])
    assert not torch.equal(full, second_op)  # the second op of a forward draws a new mask
    assert ((full == 0) | torch.isclose(full, 2 * x)).all()  # kept units scaled by 1 / (1 - p)
    kept = (full != 0).float().mean()
    assert 0.3 < float(kept) < 0.7


def test_outside_sample_draws_it_is_torch_dropout():
    drop = SampleDropout(0.5)
    x = torch.randn(3, 8)
    torch.manual_seed(0)
    a = drop.train()(x)
    torch.manual_seed(0)
    assert torch.equal(a, torch.nn.functional.dropout(x, 0.5, True))
    assert torch.equal(drop.eval()(x), x)
    with pytest.raises(ValueError, match="batch of 3 samples, but sample_draws holds 2 seeds"):
        with sample_draws(torch.tensor([1, 2])):
            drop.train()(x)


def test_fg2_block_uses_it():
    assert isinstance(FG2Block(8, 2, 2, 16, 0.1).drop, SampleDropout)
