"""Global-batch decomposition and the sharding samplers."""

import pytest
import torch

from geosem.train.batching import EvalSampler, TrainSampler, resolve_batch


def test_decomposition_derives_accumulation():
    plan = resolve_batch(24, 3, 2)
    assert (plan.per_device, plan.processes, plan.accumulation) == (3, 2, 4)
    assert resolve_batch(24, 0, 8).per_device == 3
    assert "24 = 3 per device x 2 process(es) x 4" in plan.describe()


def test_decomposition_errors_name_the_numbers():
    with pytest.raises(ValueError, match=r"global_batch=24 is not a multiple of .*per_device_batch=5 x 2"):
        resolve_batch(24, 5, 2)
    with pytest.raises(ValueError, match=r"global_batch=24 is not divisible by the 5 processes"):
        resolve_batch(24, 0, 5)


def _indices(n, plan, rank, epoch=0, start=0):
    s = TrainSampler(n, plan, rank, seed=0)
    s.set_epoch(epoch, start)
    return list(s)


def test_shards_are_disjoint_and_union_matches_one_process():
    n = 50
    one = _indices(n, resolve_batch(8, 8, 1), 0)
    two = [_indices(n, resolve_batch(8, 2, 2), r) for r in range(2)]
    assert not set(two[0]) & set(two[1])
    assert len(one) == 6 * 8  # 50 // 8 steps, the last incomplete global batch dropped
    for step in range(6):  # every step uses the same 8 samples whatever the decomposition
        per_rank = [set(t[step * 4:(step + 1) * 4]) for t in two]
        assert per_rank[0] | per_rank[1] == set(one[step * 8:(step + 1) * 8])


def test_epochs_reshuffle_and_resume_position():
    plan = resolve_batch(4, 4, 1)
    assert _indices(20, plan, 0, epoch=0) != _indices(20, plan, 0, epoch=1)
    assert _indices(20, plan, 0, epoch=1, start=2) == _indices(20, plan, 0, epoch=1)[8:]


def test_eval_sampler_covers_each_index_with_padding():
    shards = [list(EvalSampler(7, 3, r)) for r in range(3)]
    assert all(len(s) == 3 for s in shards)
    assert set(sum(shards, [])) == set(range(7))
    with pytest.raises(ValueError, match="fewer than one global batch"):
        TrainSampler(3, resolve_batch(4, 4, 1), 0, 0)
    assert torch.equal(torch.tensor(shards[0]), torch.tensor([0, 3, 6]))
