"""The tissue step's one array-backend boundary: its batched step spelled once for torch and NumPy.

Everything else in the package is torch. The tissue's step is the exception because it is the one place where a
second backend pays (``benchmarks/array_backends.py``): a step of one environment is about a hundred small array
operations, and on the CPU a torch call costs about twice a NumPy one (5.0 against 2.4 us over the benchmark's
mix). On the CPU the default step is compiled (:mod:`~mani_skill_cataract.tissue.kernel`, on NumPy views
of the model's torch tensors: ``Tensor.numpy()`` shares the memory, so the state stays in torch tensors, which
everything else reads): 0.06-0.07 ms a step on reference-surgeon episodes, against 1.3-1.5 ms for the batched step
in torch. The batched step runs on torch on CUDA, batched over thousands of environments, and on NumPy views on the
CPU on request (``backend="numpy"``, a check of the compiled one). Only the operations whose names or signatures
differ between the two are here; operators (``+``, ``@``, ``&``, ``<<``, indexing) are shared. ``array-api-compat``
would give both one namespace, at about 9 % more per call, but it has no scatter operations (``index_add``,
``scatter_reduce``), which the step's counts, stress and indentation need.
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
    cat, stack, where, floor, sin, arccos, maximum, minimum, unique, amin, amax = (
        torch.cat,
        torch.stack,
        torch.where,
        torch.floor,
        torch.sin,
        torch.acos,
        torch.maximum,
        torch.minimum,
        torch.unique,
        torch.amin,
        torch.amax,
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
    def searchsorted(a: torch.Tensor, v: torch.Tensor, right: bool = False) -> torch.Tensor:
        return torch.searchsorted(a, v, right=right)

    @staticmethod
    def index_max(out: torch.Tensor, idx: torch.Tensor, values: torch.Tensor) -> None:
        """``out[idx] = max(out[idx], values)`` in place, over repeated indices too."""
        out.scatter_reduce_(0, idx, values, "amax")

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
    """``out[idx] = ufunc(out[idx], values)`` in place over repeated indices (``np.maximum``: the deepest indentation)."""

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
    cat, stack, where, floor, sin, arccos, maximum, minimum, amin, amax = (
        np.concatenate,
        np.stack,
        np.where,
        np.floor,
        np.sin,
        np.arccos,
        np.maximum,
        np.minimum,
        np.amin,
        np.amax,
    )
    index_max = staticmethod(_index_reduce(np.maximum))

    @staticmethod
    def searchsorted(a: np.ndarray, v: np.ndarray, right: bool = False) -> np.ndarray:
        return np.searchsorted(a, v, side="right" if right else "left")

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


def ops_for(backend: str):
    """The array operations of a backend's batched step (the compiled step's state is NumPy views as well)."""
    return TorchOps if backend == "torch" else NumpyOps


def state_rows(x, dtype: torch.dtype, device) -> torch.Tensor:
    """State values as (B, D) rows of ``dtype`` on ``device``: replay passes one env's state unbatched (D,), and a
    flat state vector holds integers as float32 (exactly: rounded back)."""
    x = torch.as_tensor(x, device=device)
    x = x[None] if x.dim() == 1 else x
    return torch.round(x.to(torch.float64)).to(dtype) if x.is_floating_point() else x.to(dtype)
