"""The array shim's NumPy side: a view kept per live tensor, and its one-value and one-segment fast paths."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import torch

from mani_skill_cataract import arrays
from mani_skill_cataract.arrays import NumpyOps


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


def test_isin_of_one_value_equals_numpys():
    a = np.array([3, 1, 3, 2, 0])
    for values in (np.array([3]), np.array([5]), np.array([1, 3]), np.array([], dtype=np.int64)):
        out = NumpyOps.isin(a, values)
        assert out.dtype == bool and np.array_equal(out, np.isin(a, values))


def test_one_segment_fast_paths_equal_the_general_ones():
    # One env (the CPU's usual case) takes shortcuts in segment_sum and index_max/min; they must agree with the
    # general NumPy path (two segments, one of them empty) and with torch.
    rng = np.random.default_rng(0)
    values = rng.normal(size=(50, 3))
    idx = np.zeros(50, dtype=np.int64)
    for v in (values, values.astype(np.float32)):
        one = NumpyOps.segment_sum(v, idx, 1)
        assert one.dtype == np.float64 and one.shape == (1, 3)
        assert np.allclose(one, NumpyOps.segment_sum(v, idx, 2)[:1], rtol=1e-12, atol=1e-12)
    assert NumpyOps.segment_sum(values[:0], idx[:0], 1).tolist() == [[0.0, 0.0, 0.0]]
    for name, start in (("index_max", -np.inf), ("index_min", np.inf)):
        for v in (values[:, 0], values[:0, 0], np.array([np.nan, 1.0])):
            out = np.full(1, start)
            getattr(NumpyOps, name)(out, idx[: len(v)], v)
            general = np.full(2, start)  # two segments: the general path
            with np.errstate(invalid="ignore"):  # (ufunc.at warns of the NaN that it propagates)
                getattr(NumpyOps, name)(general, idx[: len(v)], v)
            ref = torch.full((1,), start, dtype=torch.float64)
            getattr(arrays.TorchOps, name)(ref, torch.from_numpy(idx[: len(v)]), torch.from_numpy(v))
            assert np.array_equal(out, general[:1], equal_nan=True) and np.array_equal(
                out, ref.numpy(), equal_nan=True
            ), (name, v)
