"""The tissue step's array shim, NumPy side: a view kept per live tensor, and its one-value and one-segment fast paths."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import torch

from mani_skill_cataract.tissue import arrays
from mani_skill_cataract.tissue.arrays import NumpyOps


def test_a_kept_view_follows_the_tensor_and_never_a_copy_of_it(tmp_path):
    t = torch.zeros(4, dtype=torch.float64)
    view = NumpyOps.view(t)
    assert NumpyOps.view(t) is view and np.shares_memory(view, t.numpy())
    view[1] = 2.0  # writes through, both ways
    t[2] = 3.0
    assert t.tolist() == [0.0, 2.0, 3.0, 0.0] and view.tolist() == t.tolist()
    # Copies and pickles are tensors of their own, viewed afresh; nothing rides along on the tensor (obs and info
    # tensors are saved and loaded by users: torch.load's weights_only refuses unknown objects).
    assert not t.__dict__
    for other in (copy.deepcopy(t), pickle.loads(pickle.dumps(t))):
        assert torch.equal(other, t)
        mine = NumpyOps.view(other)
        assert np.shares_memory(mine, other.numpy()) and not np.shares_memory(mine, view)
        mine[0] = 7.0
        assert other[0].item() == 7.0 and t[0].item() == 0.0
    torch.save(t, tmp_path / "t.pt")
    assert torch.equal(torch.load(tmp_path / "t.pt", weights_only=True), t)
    # A tensor freed takes its view along: a new one at the same id is never handed the old memory.
    for _ in range(200):
        fresh = torch.zeros(4, dtype=torch.float64)
        NumpyOps.view(fresh)[0] = 1.0
        assert fresh[0].item() == 1.0
        del fresh
    assert len(arrays._VIEWS) < 50


def test_the_one_env_fast_path_of_index_max_equals_the_general_one_and_torchs():
    # One env (the CPU's usual case) takes a shortcut: every index is 0. It must agree with the general NumPy path
    # (two segments, one of them empty) and with torch, NaN included.
    idx = np.zeros(50, dtype=np.int64)
    for v in (np.random.default_rng(0).normal(size=50), np.zeros(0), np.array([np.nan, 1.0])):
        out = np.full(1, -np.inf)
        NumpyOps.index_max(out, idx[: len(v)], v)
        general = np.full(2, -np.inf)  # two segments: the general path
        with np.errstate(invalid="ignore"):  # (ufunc.at warns of the NaN that it propagates)
            NumpyOps.index_max(general, idx[: len(v)], v)
        ref = torch.full((1,), -np.inf, dtype=torch.float64)
        arrays.TorchOps.index_max(ref, torch.from_numpy(idx[: len(v)]), torch.from_numpy(v))
        assert np.array_equal(out, general[:1], equal_nan=True) and np.array_equal(out, ref.numpy(), equal_nan=True), v
