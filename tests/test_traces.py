"""The task behaves as recorded (``tests/traces.py``): rewards, obs, info and env states of every traced episode.

Integers, flags and the tissue's removed voxels must match exactly; floats to 1e-5 (relative) and 1e-7 m (absolute),
which leaves the last bits of a different CPU's compiled code room and catches any change of behaviour.
"""

from __future__ import annotations

import numpy as np
import pytest
from traces import CASES, TRACE_DIR, record


@pytest.mark.parametrize("case", list(CASES))
def test_the_task_replays_its_recorded_trace(case):
    path = TRACE_DIR / f"{case}.npz"
    expected = dict(np.load(path))
    got = record(case)
    assert sorted(got) == sorted(expected), set(got) ^ set(expected)
    for key, want in expected.items():
        have = got[key]
        assert have.shape == want.shape and have.dtype == want.dtype, (key, have.shape, want.shape)
        if np.issubdtype(want.dtype, np.floating):
            np.testing.assert_allclose(have, want, rtol=1e-5, atol=1e-7, err_msg=key)
        else:
            np.testing.assert_array_equal(have, want, err_msg=key)
