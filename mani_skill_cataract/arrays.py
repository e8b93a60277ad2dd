"""Array operations spelled once for two backends, torch and NumPy: the tissue model's batched step and the
task's per-step bookkeeping (info, reward, technique rules, the wound's measures) use them.

A step of one environment is about a hundred small array operations. On the CPU each costs about 7 us as a torch call
and about 1.5 us in NumPy; the CPU's default is the compiled step (:mod:`~mani_skill_cataract.tissue.kernel`), and
the batched step runs there on NumPy views of the model's torch tensors (``Tensor.numpy()`` shares the memory: the
state stays in torch tensors, which the env, the state dict and the wound code read). On CUDA the same code runs on
torch, batched over thousands of environments. Only the operations whose names or signatures differ between the two
are here; operators (``+``, ``@``, ``&``, ``<<``, indexing) are shared.
"""

from __future__ import annotations

import functools
import weakref

import numpy as np
import torch

# The step's backends: compiled (numba) and batched NumPy on the CPU, batched torch anywhere.
BACKENDS = ("numba", "numpy", "torch")


class TorchOps:
    """Torch on the tensors' own device."""

    name = "torch"
    float32, float64, int64 = torch.float32, torch.float64, torch.int64
    cat, stack, where, floor, sqrt, sin, arccos, arctan2, rad2deg, remainder, maximum, minimum, unique, amin, amax = (
        torch.cat,
        torch.stack,
        torch.where,
        torch.floor,
        torch.sqrt,
        torch.sin,
        torch.acos,
        torch.atan2,
        torch.rad2deg,
        torch.remainder,
        torch.maximum,
        torch.minimum,
        torch.unique,
        torch.amin,
        torch.amax,
    )
    bincount, isin, isnan, nan_to_num, eigh = (
        torch.bincount,
        torch.isin,
        torch.isnan,
        torch.nan_to_num,
        torch.linalg.eigh,
    )

    @staticmethod
    def view(t: torch.Tensor) -> torch.Tensor:
        """This backend's array of a torch tensor (the tensor itself)."""
        return t

    @staticmethod
    def tensor(a: torch.Tensor) -> torch.Tensor:
        """A torch tensor of this backend's array (the array itself)."""
        return a

    @staticmethod
    def copy(a: torch.Tensor) -> torch.Tensor:
        """A C-contiguous copy (``contiguous()`` would return a transposed row vector itself, not a copy)."""
        return a.clone(memory_format=torch.contiguous_format)

    @staticmethod
    def to_numpy(a: torch.Tensor) -> np.ndarray:
        return a.cpu().numpy()

    @staticmethod
    def zeros(shape, dtype, like: torch.Tensor) -> torch.Tensor:
        """Zeros of ``shape`` and ``dtype`` on the device of ``like``."""
        return torch.zeros(shape, dtype=dtype, device=like.device)

    @staticmethod
    def eye(n: int, dtype, like: torch.Tensor) -> torch.Tensor:
        return torch.eye(n, dtype=dtype, device=like.device)

    @staticmethod
    def searchsorted(a: torch.Tensor, v: torch.Tensor, right: bool = False) -> torch.Tensor:
        return torch.searchsorted(a, v, right=right)

    @staticmethod
    def argsort_stable(a: torch.Tensor) -> torch.Tensor:
        return torch.argsort(a, stable=True)

    @staticmethod
    def segment_sum(values: torch.Tensor, idx: torch.Tensor, n: int) -> torch.Tensor:
        """(n, ...) sums of the rows of ``values`` (N, ...) by their segment ``idx`` (N,) in [0, n)."""
        out = torch.zeros((n,) + tuple(values.shape[1:]), dtype=values.dtype, device=values.device)
        return out.index_add_(0, idx, values)

    @staticmethod
    def segment_gram(d: torch.Tensor, idx: torch.Tensor, n: int) -> torch.Tensor:
        """(n, K, K) sums of the outer products of the rows of ``d`` (N, K) by their segment ``idx`` (N,)."""
        return TorchOps.segment_sum(d[:, :, None] * d[:, None, :], idx, n)

    @staticmethod
    def index_max(out: torch.Tensor, idx: torch.Tensor, values: torch.Tensor) -> None:
        """``out[idx] = max(out[idx], values)`` in place, over repeated indices too."""
        out.scatter_reduce_(0, idx, values, "amax")

    @staticmethod
    def index_min(out: torch.Tensor, idx: torch.Tensor, values: torch.Tensor) -> None:
        out.scatter_reduce_(0, idx, values, "amin")

    @staticmethod
    def astype(a: torch.Tensor, dtype) -> torch.Tensor:
        return a.to(dtype)

    @staticmethod
    def norm(a: torch.Tensor) -> torch.Tensor:
        """Euclidean norm over the last axis."""
        return torch.linalg.vector_norm(a, dim=-1)

    @staticmethod
    def full(n: int, value, like: torch.Tensor) -> torch.Tensor:
        """(n,) of ``value``, with the dtype and device of ``like``."""
        return torch.full((n,), value, dtype=like.dtype, device=like.device)

    @staticmethod
    def clip(a: torch.Tensor, lo=None, hi=None) -> torch.Tensor:
        return a.clamp(lo, hi)

    @staticmethod
    def take(a: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Rows ``idx`` of ``a`` (1-D integer indices)."""
        return a.index_select(0, idx)

    @staticmethod
    def flatnonzero(a: torch.Tensor) -> torch.Tensor:
        return a.reshape(-1).nonzero().squeeze(1)

    @staticmethod
    def index_add(flat: torch.Tensor, idx: torch.Tensor, values: torch.Tensor) -> None:
        """``flat[idx] += values`` in place, repeated indices accumulating."""
        flat.index_add_(0, idx, values)


# NumpyOps.view's views, by the id of their tensor: (weak reference, data pointer, ndarray). Kept off the tensors
# themselves, which go out in obs and info (pickled, torch.save'd); an entry goes when its tensor does (the
# ndarray's base is an alias of the storage, not the tensor), before the id can be reused.
_VIEWS: dict[int, tuple] = {}


def _forget_view(key: int, _ref, views: dict = _VIEWS) -> None:
    views.pop(key, None)  # (bound early: a callback at interpreter exit may find the module's globals gone)


def _index_reduce(ufunc):
    """``out[idx] = ufunc(out[idx], values)`` in place over repeated indices, for ``np.maximum`` or ``np.minimum``."""

    def reduce_at(out: np.ndarray, idx: np.ndarray, values: np.ndarray) -> None:
        if len(out) == 1 and len(values):  # one env: every index is 0 (ufunc.at costs several reductions)
            out[0] = ufunc(out[0], ufunc.reduce(values))
        else:
            ufunc.at(out, idx, values)

    return reduce_at


class NumpyOps:
    """NumPy on views of CPU tensors."""

    name = "numpy"
    float32, float64, int64 = np.float32, np.float64, np.int64
    cat, stack, where, floor, sqrt, sin, arccos, arctan2, rad2deg, remainder, maximum, minimum, amin, amax = (
        np.concatenate,
        np.stack,
        np.where,
        np.floor,
        np.sqrt,
        np.sin,
        np.arccos,
        np.arctan2,
        np.rad2deg,
        np.remainder,
        np.maximum,
        np.minimum,
        np.amin,
        np.amax,
    )
    bincount, isnan, nan_to_num, eigh = np.bincount, np.isnan, np.nan_to_num, np.linalg.eigh

    @staticmethod
    def isin(a: np.ndarray, values: np.ndarray) -> np.ndarray:
        # One value (one CPU env): a comparison, a twentieth of np.isin's cost
        return a == values[0] if len(values) == 1 else np.isin(a, values)

    index_max, index_min = staticmethod(_index_reduce(np.maximum)), staticmethod(_index_reduce(np.minimum))

    @staticmethod
    def segment_sum(values: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
        """(n, ...) sums (float64) of the rows of ``values`` (N, ...) by their segment ``idx`` (N,) in [0, n): a
        weighted bincount per column (np.add.at on rows of thousands of voxels costs several times more)."""
        if n == 1:  # one env (the CPU's usual case): every row is segment 0
            return values.sum(0, dtype=np.float64, keepdims=True)
        columns = values.reshape(len(values), int(np.prod(values.shape[1:])))  # (-1 cannot size an empty one)
        sums = [np.bincount(idx, weights=columns[:, j], minlength=n) for j in range(columns.shape[1])]
        return np.stack(sums, 1).reshape((n,) + values.shape[1:])

    @staticmethod
    def segment_gram(d: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
        """(n, K, K) sums of the outer products of the rows of ``d`` (N, K) by their segment ``idx`` (N,): one
        product d_s^T d_s per segment (on the CPU the env measures one at a time), not N outer products."""
        out = np.zeros((n, d.shape[1], d.shape[1]))
        for s in range(n):
            rows = d if n == 1 else d[idx == s]
            out[s] = rows.T @ rows
        return out

    @staticmethod
    def to_numpy(a: np.ndarray) -> np.ndarray:
        return a

    @staticmethod
    def zeros(shape, dtype, like: np.ndarray) -> np.ndarray:
        return np.zeros(shape, dtype)

    @staticmethod
    def eye(n: int, dtype, like: np.ndarray) -> np.ndarray:
        return np.eye(n, dtype=dtype)

    @staticmethod
    def searchsorted(a: np.ndarray, v: np.ndarray, right: bool = False) -> np.ndarray:
        return np.searchsorted(a, v, side="right" if right else "left")

    @staticmethod
    def argsort_stable(a: np.ndarray) -> np.ndarray:
        return np.argsort(a, kind="stable")

    @staticmethod
    def copy(a: np.ndarray) -> np.ndarray:
        """A C-contiguous copy (``np.ascontiguousarray`` would return a transposed row vector itself)."""
        return a.copy(order="C")

    @staticmethod
    def unique(a: np.ndarray) -> np.ndarray:
        """Sorted distinct values (np.unique's hashing costs more than a sort on the few hundred values here)."""
        a = np.sort(a)
        return a[np.concatenate((a[:1] == a[:1], a[1:] != a[:-1]))]  # (the first, if any, and each change)

    @staticmethod
    def view(t: torch.Tensor) -> np.ndarray:
        """The tensor's memory as an ndarray, made once per live tensor: the task views the same state tensors
        dozens of times a step, and ``Tensor.numpy()`` costs several times this lookup."""
        kept = _VIEWS.get(id(t))
        if kept is None or kept[0]() is not t or kept[1] != t.data_ptr():
            kept = _VIEWS[id(t)] = (weakref.ref(t, functools.partial(_forget_view, id(t))), t.data_ptr(), t.numpy())
        return kept[2]

    @staticmethod
    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a)

    @staticmethod
    def astype(a: np.ndarray, dtype) -> np.ndarray:
        return a.astype(dtype, copy=False)

    @staticmethod
    def norm(a: np.ndarray) -> np.ndarray:
        return np.sqrt((a * a).sum(-1))

    @staticmethod
    def full(n: int, value, like: np.ndarray) -> np.ndarray:
        return np.full(n, value, like.dtype)

    @staticmethod
    def clip(a: np.ndarray, lo=None, hi=None) -> np.ndarray:
        # np.minimum / np.maximum: np.clip costs several times more on small arrays
        if lo is not None:
            a = np.maximum(a, lo)
        return a if hi is None else np.minimum(a, hi)

    @staticmethod
    def take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
        return a[idx]

    flatnonzero = staticmethod(np.flatnonzero)
    index_add = staticmethod(np.add.at)


def resolve_backend(device: torch.device, backend: str | None = None) -> str:
    """The step's backend for tensors on ``device``: ``backend``, or by default the compiled step on the CPU and
    torch elsewhere; ValueError for a name that is not one or cannot run there."""
    if backend is None:
        backend = "numba" if device.type == "cpu" else "torch"
    if backend not in BACKENDS:
        raise ValueError(
            f"backend={backend!r} is not accepted; use one of {BACKENDS} or None (numba on the CPU, torch elsewhere)"
        )
    if backend != "torch" and device.type != "cpu":
        raise ValueError(f"backend={backend!r} needs tensors on the CPU, not on {device}; use backend='torch' or None")
    return backend


def ops_of(a):
    """The operations of an array's kind: NumPy for NumPy arrays (and scalars), torch for tensors."""
    return NumpyOps if isinstance(a, (np.ndarray, np.generic)) else TorchOps


def ops_for_device(device: torch.device):
    """The array operations for tensors on ``device``: NumPy views on the CPU (a fifth of torch's per-call cost),
    torch elsewhere."""
    return NumpyOps if device.type == "cpu" else TorchOps


def ops_for(backend: str):
    """The array operations of a backend's batched step (the compiled step's state is NumPy views as well)."""
    return TorchOps if backend == "torch" else NumpyOps


def state_rows(x, dtype: torch.dtype, device) -> torch.Tensor:
    """State values as (B, D) rows of ``dtype`` on ``device``: replay passes one env's state unbatched (D,), and a
    flat state vector holds integers as float32 (exactly: rounded back)."""
    x = torch.as_tensor(x, device=device)
    x = x[None] if x.dim() == 1 else x
    return torch.round(x.to(torch.float64)).to(dtype) if x.is_floating_point() else x.to(dtype)
