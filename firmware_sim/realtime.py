"""A process's real-time mode, as a bench PC runs the loop and as firmware runs by nature: the
calling thread under SCHED_FIFO, the memory locked, optionally one CPU. Shared by the board
(`python -m firmware_sim --realtime`) and the daemon (`[loop] realtime`); here because the
board is the lowest room that needs it.

Memory is locked with MCL_ONFAULT besides MCL_CURRENT | MCL_FUTURE: every page the process
has touched stays resident (no page-out of the loop's code, no major fault mid-tick; the
kernel's proactive reclaim paged out a board's code on the test machines and stalled it
100 ms), without pinning the gigabytes that numba and the thread stacks only reserve. The
warm-up before the first tick touches what a tick uses.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import resource

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


class RealtimeError(OSError):
    """The process lacks a privilege the real-time mode needs: the message names it."""


def _limit(which: int) -> str:
    soft, _hard = resource.getrlimit(which)
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)


def lock_memory() -> None:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT), or a RealtimeError naming why not."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
        err = ctypes.get_errno()
        raise RealtimeError(
            err,
            f"realtime: mlockall refused ({errno.errorcode.get(err, err)}): the process needs "
            f"CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK (now {_limit(resource.RLIMIT_MEMLOCK)}; "
            "systemd: LimitMEMLOCK=infinity)",
        )


def enter_realtime(priority: int, cpu: int | None = None) -> None:
    """This thread under SCHED_FIFO at `priority` (1–99), the process's memory locked, and
    with `cpu` the thread pinned to that CPU. Threads it starts later inherit the policy:
    start workers first, or let them leave it (`leave_realtime`)."""
    if not 1 <= priority <= 99:
        raise RealtimeError(errno.EINVAL, f"realtime: priority {priority}: must be 1 to 99")
    if cpu is not None:
        check_cpu(cpu)
        os.sched_setaffinity(0, {cpu})
    lock_memory()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise RealtimeError(
            errno.EPERM,
            f"realtime: SCHED_FIFO at priority {priority} refused: the process needs "
            f"CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} (now {_limit(resource.RLIMIT_RTPRIO)}; "
            f"systemd: LimitRTPRIO={priority})",
        ) from None


def check_cpu(cpu: int) -> None:
    """A RealtimeError unless `cpu` is one this process may run on."""
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise RealtimeError(
            errno.EINVAL, f"realtime: cpu {cpu}: not one of this process's CPUs {allowed}"
        )


def probe_realtime(priority: int, cpu: int | None = None) -> None:
    """What `enter_realtime` needs, proven now (the memory locked from here on; the thread
    back to the normal policy and its CPUs): a RealtimeError names what is missing."""
    if cpu is not None:
        check_cpu(cpu)
    enter_realtime(priority)
    leave_realtime()


def leave_realtime() -> None:
    """The calling thread back to the normal policy (a worker started by a real-time one)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
