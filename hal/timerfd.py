"""Linux timerfd and timer slack through ctypes (Python has os.timerfd_* only from 3.13).

A timerfd armed at an absolute CLOCK_MONOTONIC time becomes readable when the kernel's
high-resolution timer fires; the asyncio loop sees that through epoll at once, where its own
timers round epoll's timeout up to whole milliseconds. The process's timer slack (50 µs by
default) lets the kernel fire any timer that much late to batch wake-ups: `set_timer_slack`
takes it down.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys

CLOCK_MONOTONIC = 1
TFD_NONBLOCK = 0o4000
TFD_CLOEXEC = 0o2000000
TFD_TIMER_ABSTIME = 1
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def available() -> bool:
    return sys.platform.startswith("linux")


class Timerfd:
    """One-shot absolute timer on CLOCK_MONOTONIC (the clock of time.monotonic_ns)."""

    def __init__(self) -> None:
        if not available():
            raise OSError("timerfd needs Linux")
        self._libc = _libc()
        self._settime = self._libc.timerfd_settime
        self._settime.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.c_void_p,
        ]
        fd = self._libc.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create: {os.strerror(err)}")
        self.fd: int = fd
        self._spec = _Itimerspec()

    def arm_at(self, monotonic_ns: int, interval_ns: int = 0) -> None:
        """Fire at this CLOCK_MONOTONIC time (now, if it is past), then every interval_ns
        (0: once)."""
        t = max(monotonic_ns, 1)  # 0 would disarm
        self._spec.it_value.tv_sec, self._spec.it_value.tv_nsec = divmod(t, 1_000_000_000)
        sec, nsec = divmod(max(interval_ns, 0), 1_000_000_000)
        self._spec.it_interval.tv_sec, self._spec.it_interval.tv_nsec = sec, nsec
        if self._settime(self.fd, TFD_TIMER_ABSTIME, ctypes.byref(self._spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")

    def clear(self) -> None:
        with contextlib.suppress(BlockingIOError):  # nothing to read: it had not fired
            os.read(self.fd, 8)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def set_timer_slack(ns: int) -> int:
    """Set this thread's timer slack (ns; the main thread's is inherited by new threads);
    returns the previous value. No-op (returns -1) off Linux."""
    if not available():
        return -1
    libc = _libc()
    libc.prctl.restype = ctypes.c_int
    before = int(libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))
    if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(max(ns, 1)), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_TIMERSLACK): {os.strerror(err)}")
    return before
