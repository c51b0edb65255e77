"""Global-batch decomposition and the sharding samplers."""

import pytest
import torch

from geosem.train.batching import EvalSampler, TrainSampler, resolve_batch, valid_per_device


def test_decomposition_derives_accumulation():
    plan = resolve_batch(24, 3, 2)
    assert (plan.per_device, plan.processes, plan.accumulation) == (3, 2, 4)
    assert resolve_batch(24, 0, 8).per_device == 3
    assert "24 = 3 per device x 2 process(es) x 4" in plan.describe()


def test_uneven_shards_split_the_global_batch_exactly():
    sixteen = resolve_batch(24, 0, 16)
    assert [sixteen.shard(r) for r in range(16)] == [2] * 8 + [1] * 8 and sixteen.accumulation == 1
    five = resolve_batch(24, 0, 5)
    assert [five.shard(r) for r in range(5)] == [5, 5, 5, 5, 4]
    assert [five.offset(r) for r in range(5)] == [0, 5, 10, 15, 20]
    assert "5 per device on 4 and 4 on 1 of the 5 process(es)" in five.describe()
    for w in range(1, 25):  # every world size up to the global batch
        plan = resolve_batch(24, 0, w)
        assert sum(plan.shard(r) for r in range(w)) == 24 and min(plan.shard(r) for r in range(w)) >= 1


def test_per_device_batch_caps_the_shard_and_adds_accumulation():
    plan = resolve_batch(24, 5, 2)  # 3 micro-steps of 8: 4 + 4 per process
    assert (plan.per_device, plan.accumulation, plan.micro_batch) == (4, 3, 8)
    plan = resolve_batch(24, 2, 5)  # 1 x 24 and 2 x 12 exceed 2 per process; 3 micro-steps of 8 fit
    assert plan.accumulation == 3 and [plan.shard(r) for r in range(5)] == [2, 2, 2, 1, 1]


def test_impossible_splits_list_the_valid_choices():
    with pytest.raises(ValueError, match=r"global_batch=24 cannot be split over 32 processes.*at most 24 "
                                         r"processes.*at least 32"):
        resolve_batch(24, 0, 32)
    with pytest.raises(ValueError, match=r"per_device_batch=1 cannot split train.global_batch=24 over 16 "
                                         r"processes.*valid: 0 \(automatic, no accumulation\) or 2\.\.24"):
        resolve_batch(24, 1, 16)
    assert valid_per_device(24, 16) == list(range(2, 25))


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


@pytest.mark.parametrize("world", [2, 3, 5, 7])
def test_uneven_shards_cover_each_step_once(world):
    n, g = 60, 12
    one = _indices(n, resolve_batch(g, 0, 1), 0)
    plan = resolve_batch(g, 0, world)
    shards = [_indices(n, plan, r) for r in range(world)]
    assert [len(s) for s in shards] == [5 * plan.shard(r) for r in range(world)]
    for step in range(n // g):
        got = [x for r, s in enumerate(shards) for x in s[step * plan.shard(r):(step + 1) * plan.shard(r)]]
        assert got == one[step * g:(step + 1) * g]  # in order: rank r holds the r-th chunk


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
