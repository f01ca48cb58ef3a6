"""Typed wrappers around numba so that mypy --strict sees through the decorators."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt
from numba.experimental import jitclass as _jitclass  # type: ignore[attr-defined]

F = TypeVar("F", bound=Callable[..., Any])
T = TypeVar("T")


def njit(func: F) -> F:
    """Compile a hot function of plain numbers and arrays (cached on disk, releases the GIL)."""
    return cast(F, numba.njit(cache=True, nogil=True, error_model="numpy")(func))


def njit_inline(func: F) -> F:
    """`njit` for a small helper written into each of its callers' code: a helper called
    with constants is otherwise compiled once per distinct constant (numba types them as
    literals), ~0.08 s a time at every cold start."""
    return cast(F, numba.njit(inline="always", nogil=True, error_model="numpy")(func))


def njit_parallel(func: F) -> F:
    """`njit` with its `prange` loops spread over the cores."""
    return cast(F, numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)(func))


prange = numba.prange


def njit_generic(func: F) -> F:
    """Compile a function specialised per policy class (not cached: the on-disk index would
    pickle every jitclass type it ever saw, and fail to load where one is not importable)."""
    return cast(F, numba.njit(cache=False, nogil=True)(func))


def jitclass(spec: list[tuple[str, Any]]) -> Callable[[type[T]], type[T]]:
    """Compile a small stateful class (the switching policies)."""
    return cast(Callable[[type[T]], type[T]], _jitclass(spec))


float64 = numba.float64
int64 = numba.int64
boolean = numba.boolean


def as_plane(a: npt.NDArray[Any], shape: tuple[int, ...]) -> npt.NDArray[Any]:
    """`a` broadcast to `shape` as the 2-D array a kernel loops over: a read-only view
    when shape has ≤ 2 dimensions (no copy), else a contiguous copy (n, shape[-1])."""
    view = np.broadcast_to(a, shape)
    if len(shape) <= 2:
        return view.reshape((1,) * (2 - len(shape)) + shape)
    return np.ascontiguousarray(view).reshape(-1, shape[-1])
