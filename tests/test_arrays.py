"""The array shim's NumPy side: views kept on tensors, and the one-value fast path of isin."""
from __future__ import annotations

import copy
import pickle

import numpy as np
import torch

from mani_skill_cataract.arrays import NumpyOps


def test_a_kept_view_follows_the_tensor_and_never_a_copy_of_it():
    t = torch.zeros(4, dtype=torch.float64)
    view = NumpyOps.view(t)
    assert NumpyOps.view(t) is view and np.shares_memory(view, t.numpy())
    view[1] = 2.0  # writes through, both ways
    t[2] = 3.0
    assert t.tolist() == [0.0, 2.0, 3.0, 0.0] and view.tolist() == t.tolist()
    # A copy or a pickle carries the kept array along (a copy of the old memory): the view is made anew.
    for other in (copy.deepcopy(t), pickle.loads(pickle.dumps(t))):
        assert torch.equal(other, t)
        mine = NumpyOps.view(other)
        assert np.shares_memory(mine, other.numpy()) and not np.shares_memory(mine, view)
        mine[0] = 7.0
        assert other[0].item() == 7.0 and t[0].item() == 0.0


def test_isin_of_one_value_equals_numpys():
    a = np.array([3, 1, 3, 2, 0])
    for values in (np.array([3]), np.array([5]), np.array([1, 3]), np.array([], dtype=np.int64)):
        out = NumpyOps.isin(a, values)
        assert out.dtype == bool and np.array_equal(out, np.isin(a, values))
