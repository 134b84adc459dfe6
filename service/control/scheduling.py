"""Process-wide tuning of the controller process: garbage collector, switch interval, CPU, memory.

Called once by the controller process's entry point (``xymount controller``, which ``serve``
starts), after every module the cycle needs has been imported and before the cycle starts.  The
API process is not tuned: it stays an ordinary process, so that nothing it does (a fit, a burst
of HTTP requests) can take the CPU from the cycle.

Each step that needs a privilege (SCHED_FIFO and a negative nice value need root or
CAP_SYS_NICE, ``mlockall`` needs CAP_IPC_LOCK or a large enough ``ulimit -l``) is tried, and
when refused the process logs a warning and carries on with ordinary scheduling: a controller
that refuses to start is worse than one that runs with more jitter.  :func:`tune_process` returns what it achieved, which the
controller reports in its status (``process`` section).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import platform
import signal
import sys

log = logging.getLogger(__name__)

#: How long another thread may hold the interpreter before the event loop gets it back.
SWITCH_INTERVAL_S = 0.001
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def use_realtime_scheduling(priority: int) -> bool:
    """Put every thread of this process under SCHED_FIFO at ``priority``.

    On a busy machine the kernel may otherwise give the core to another process for several
    milliseconds, which a 100 Hz cycle sees as a late tick.  All threads, not only the event
    loop's: a real-time loop waiting for the interpreter lock held by an ordinary thread that
    the kernel has set aside would be worse off than before (priority inversion).  Threads
    started later inherit the policy; child processes do not (SCHED_RESET_ON_FORK).
    """
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    threads = _threads()
    try:
        for tid in threads:
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(priority))
            except ProcessLookupError:  # the thread ended meanwhile
                continue
    except (AttributeError, OSError) as exc:
        log.warning("cannot use real-time scheduling (SCHED_FIFO priority %d): %s; running with ordinary "
                    "scheduling (run as root or grant CAP_SYS_NICE)", priority, exc)
        for tid in threads:  # never leave some threads real-time and others not
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except (AttributeError, OSError):
                pass
        return False
    log.info("the controller's threads run under SCHED_FIFO at priority %d", priority)
    return True


def usable_cpus() -> set[int] | None:
    """The CPUs this process may run on (its affinity mask), or None where the OS cannot say."""
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def controller_cpu(setting, usable: set[int] | None = None) -> int | None:
    """The CPU ``cycle.cpu`` asks for: a number as it is, None as None, and ``"auto"`` the
    highest-numbered CPU this process may use when it may use two or more (None on one).

    The API process and the controller (its child, with the same mask) both call this, so the
    analysis workers know which CPU to stay off without being told.  The highest number because
    many systems send device interrupts to CPU 0 first.
    """
    if setting != "auto":
        return setting
    usable = usable_cpus() if usable is None else usable
    if not usable or len(usable) < 2:
        return None
    return max(usable)


def analysis_cpus(setting, cycle_setting, usable: set[int] | None = None) -> set[int] | None:
    """The CPUs ``api.analysis_cpus`` gives the analysis workers, None for any CPU.

    ``"auto"``: every CPU this process may use but the controller's (``cycle.cpu``, resolved as
    :func:`controller_cpu` does), when at least one is left; otherwise None.  The API process
    cannot know whether the controller will be granted real-time scheduling (under which
    ``"auto"`` leaves it unpinned), so the workers keep off that CPU either way; a real-time
    controller preempts them wherever they run.
    """
    if setting is None:
        return None
    if setting != "auto":
        return set(setting)
    usable = usable_cpus() if usable is None else usable
    cpu = controller_cpu(cycle_setting, usable)
    if cpu is None or not usable or cpu not in usable:
        return None
    return (usable - {cpu}) or None


def keep_to_cpus(cpus: set[int] | frozenset[int], what: str) -> bool:
    """Run every thread of this process on ``cpus`` only; warn and carry on if refused."""
    try:
        for tid in _threads():
            try:
                os.sched_setaffinity(tid, cpus)
            except ProcessLookupError:
                continue
    except (AttributeError, OSError) as exc:
        log.warning("cannot keep the %s to %s: %s; it runs on any CPU", what, _cpu_list(cpus), exc)
        return False
    log.info("the %s runs on %s", what, _cpu_list(cpus))
    return True


def _cpu_list(cpus) -> str:
    return ("CPU " if len(cpus) == 1 else "CPUs ") + ", ".join(str(c) for c in sorted(cpus))


_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "armv7l": 380, "i686": 351, "ppc64le": 355, "riscv64": 274}
_SCHED_ATTR_SIZE = 48  # SCHED_ATTR_SIZE_VER0: size, policy, flags, nice, priority, runtime, deadline, period


def request_short_slice(slice_us: float) -> bool:
    """Ask the kernel's fair scheduler (EEVDF, Linux 6.6 and later) for a short time slice.

    A task with a shorter slice gets an earlier virtual deadline, so when its timer wakes it the
    kernel runs it ahead of the tasks that used their longer slices, instead of after them: the
    wake-up latency of a 100 Hz cycle beside busy processes falls from milliseconds towards
    the slice.  The process's share of the CPU (its weight, its nice value) does not change, so
    this needs no privilege; it is ``sched_setattr`` with SCHED_OTHER and ``sched_runtime`` set
    to the slice (0.1 to 100 ms).  Kernels before 6.12 take it and ignore it.
    """
    number = _SYS_SCHED_SETATTR.get(platform.machine())
    if number is None:
        log.warning("cannot request a short scheduler slice on %s: the system call number is not known",
                    platform.machine())
        return False
    slice_ns = int(round(slice_us * 1000))

    class SchedAttr(ctypes.Structure):
        _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32), ("sched_flags", ctypes.c_uint64),
                    ("sched_nice", ctypes.c_int32), ("sched_priority", ctypes.c_uint32),
                    ("sched_runtime", ctypes.c_uint64), ("sched_deadline", ctypes.c_uint64),
                    ("sched_period", ctypes.c_uint64)]

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        failed = []
        for tid in _threads():
            attr = SchedAttr(size=_SCHED_ATTR_SIZE, sched_policy=os.SCHED_OTHER, sched_nice=nice,
                             sched_runtime=slice_ns)
            if libc.syscall(number, tid, ctypes.byref(attr), 0) != 0:
                errno = ctypes.get_errno()
                if errno != 3:  # ESRCH: the thread ended meanwhile
                    failed.append(os.strerror(errno))
    except (OSError, AttributeError) as exc:
        failed = [str(exc)]
    if failed:
        log.warning("cannot request a %g us scheduler slice (sched_setattr: %s); the cycle wakes with the "
                    "default slice", slice_us, failed[0])
        return False
    log.info("the controller asks the scheduler for %g us slices", slice_us)
    return True


_held_latency_fds: list[int] = []  # open for the life of the process: closing one drops its request


def hold_cpu_wakeup_latency(latency_us: int) -> bool:
    """Ask the kernel (PM QoS, ``/dev/cpu_dma_latency``) to keep every CPU able to wake within this.

    An idle CPU goes into a sleep state it takes time to leave; in a virtual machine an idle
    virtual CPU is halted, and the host must schedule it again before the cycle's timer can run.
    Both show up as late ticks on a quiet machine (measured here: p99 1-3 ms with nothing
    running, 0.2 ms with the request held).  With 0 the CPUs poll instead of sleeping, so they
    use power (a virtual machine's CPUs stay busy on the host): meant for a computer that runs the
    mount.  The request lasts while the file stays open, i.e. for the life of the process.  Needs
    root (or write access to the device); refused, it warns.
    """
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        log.warning("cannot hold the CPU wake-up latency at %d us (/dev/cpu_dma_latency: %s); idle CPUs may "
                    "sleep deeply and wake the cycle late (run as root or grant write access)", latency_us,
                    exc.strerror or exc)
        return False
    try:
        os.write(fd, int(latency_us).to_bytes(4, sys.byteorder, signed=True))
    except OSError as exc:
        os.close(fd)
        log.warning("cannot hold the CPU wake-up latency at %d us: %s", latency_us, exc.strerror or exc)
        return False
    _held_latency_fds.append(fd)
    log.info("the CPUs are held to a wake-up latency of %d us while the controller runs", latency_us)
    return True


def lock_memory() -> bool:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page of the controller is ever swapped out.

    A page fault to swap costs milliseconds; locked, the cycle never waits for the disk.  Needs
    CAP_IPC_LOCK or a memlock limit (``ulimit -l``) above the process size; refused, it warns.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        result = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        log.warning("cannot lock the controller's memory (mlockall unavailable: %s)", exc)
        return False
    if result != 0:
        errno = ctypes.get_errno()
        log.warning("cannot lock the controller's memory (mlockall: %s); pages may be swapped out "
                    "(grant CAP_IPC_LOCK or raise 'ulimit -l')", os.strerror(errno))
        return False
    log.info("the controller's memory is locked (mlockall)")
    return True


#: How ``serve`` starts the controller and the simulated drive: each in a process group of its
#: own (the terminal's Ctrl-C reaches ``serve`` only, which stops them in order), but in the
#: caller's session.  A new session (``setsid``) would also mean a new scheduler autogroup on
#: Linux (CONFIG_SCHED_AUTOGROUP, on in most distributions): the fair scheduler first shares a
#: CPU between groups, and a woken controller's short slice then counts only inside its own
#: group, so a busy API thread on that CPU is not preempted for it.  Measured on 2 cores (status
#: floods and fits, bench/cycle.py scenario c): the controller in its own session waited up to
#: 3.4 ms behind an API analysis thread, with the other CPU idle; lateness p99 2.7 ms in its own
#: session, 0.8 ms in the caller's.
CHILD_PROCESS_OPTIONS = {"process_group": 0}


def keep_running_in_the_background() -> None:
    """Ignore SIGTTOU, so that the process is never stopped for writing to the terminal.

    The controller and the simulated drive share the terminal of the ``serve`` that started them
    but are not its foreground process group; with ``stty tostop`` the kernel would stop a
    background process at its first log line on the terminal.  Ignored, the write goes through.
    """
    signal.signal(signal.SIGTTOU, signal.SIG_IGN)


def raise_priority(nice: int) -> bool:
    """Set every thread of this process to the nice value ``nice`` (below 0: a larger share).

    Under ordinary scheduling the weight decides whether a woken controller preempts a busy
    process on its CPU at once or only at the next scheduler tick (4 ms at HZ 250).  The fair
    scheduler (EEVDF) runs the woken task first only when it is *eligible* (it has not run more
    than its share lately) and its virtual deadline is the earlier one; the controller runs a
    few hundred microseconds, sleeps for the drive's reply and wakes again, so at nice 0 beside
    one busy process it is often not yet eligible, or the busy process's slice ends first but
    is noticed only at the tick.  At nice -10 the controller's weight is nine times a nice-0
    process's, its virtual time runs nine times slower, and it is eligible again almost at
    once.  It uses the same few percent of a core as before: a weight only matters while the
    task wants the CPU.  A value below the current one needs CAP_SYS_NICE, root, or a nice
    limit that allows it (``RLIMIT_NICE`` of 20 - nice: ``ulimit -e 30`` for -10, or ``nice -10``
    in limits.conf); refused, the process warns and keeps its nice value.  Threads started
    later inherit it from the thread that starts them.
    """
    for tid in _threads():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)  # per thread on Linux
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except OSError as exc:
            log.warning("cannot run the controller at nice %d (%s); it stays at nice %d, and beside busy "
                        "processes a tick may wait for the scheduler's next tick (grant CAP_SYS_NICE, raise the "
                        "nice limit, e.g. 'ulimit -e 30' for -10, or run as root)", nice, exc.strerror or exc,
                        os.getpriority(os.PRIO_PROCESS, 0))
            return False  # refused for the first thread, so for all: the privilege is the process's
    log.info("the controller runs at nice %d", nice)
    return True


def lower_priority(nice: int) -> int:
    """Raise the nice value of every thread of this process to ``nice`` (never lower it).

    Used by the API process, after it has started the controller and the drive (children would
    inherit it): when the cycle and the API want the same CPU, the fair scheduler then gives the
    cycle the larger share and picks it first.  Raising a nice value needs no privilege.  Threads
    started later inherit it from the thread that starts them.  Returns the nice value now.
    """
    for tid in _threads():
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) < nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)  # per thread on Linux
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except OSError as exc:  # pragma: no cover - raising a nice value is always allowed
            log.warning("cannot set nice %d on thread %d: %s", nice, tid, exc)
    return os.getpriority(os.PRIO_PROCESS, 0)


def limit_blas_threads(threads: int) -> int | None:
    """Let the linear algebra library numpy uses (OpenBLAS, MKL, BLIS) run at most ``threads`` threads.

    Left alone, OpenBLAS starts one thread per core and, after each call, keeps them spinning
    for a while waiting for more work.  On a small controller machine that takes every core:
    measured on 2 cores, five 20,000-point fits took 1.07 s of CPU time (0.54 s of wall time)
    with the default two threads and 0.32 s of both with one.  Returns the limit set, or None
    when no such library is loaded (or threadpoolctl cannot reach it), which is logged and
    otherwise harmless.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a declared dependency
        log.warning("threadpoolctl is not installed: the linear algebra library keeps its own thread count")
        return None
    try:
        threadpool_limits(limits=threads, user_api="blas")
    except Exception as exc:  # noqa: BLE001 - a library it cannot drive must not stop the process
        log.warning("cannot limit the linear algebra library to %d threads: %s", threads, exc)
        return None
    return threads


def tune_process(cycle_config) -> dict:
    """Tune this process for the cycle, as ``cycle_config`` asks; returns what was achieved.

    * ``gc.freeze()``: everything imported by now lives as long as the process; moving it out of
      the collector's reach keeps full collections, which would otherwise scan it all, short.
    * switch interval 1 ms: another thread (there are few) hands the interpreter back quickly.
    * ``cycle.lock_memory``: mlockall; ``cycle.slice_us``: a short fair-scheduler slice;
      ``cycle.cpu_wakeup_latency_us``: hold the CPUs' wake-up latency (PM QoS);
      ``cycle.realtime_priority``: SCHED_FIFO at that priority.
    * ``cycle.nice``: under ordinary scheduling, that nice value (:func:`raise_priority`).
    * ``cycle.cpu``: pin to that CPU; ``"auto"`` (:func:`controller_cpu`) only under ordinary
      scheduling, where it keeps the analysis workers off the controller's CPU.
    * the linear algebra library runs on one thread (:func:`limit_blas_threads`).
    """
    # The cycle's numerics are a few small vectors: threads would only spin beside it (and under
    # SCHED_FIFO a spinning BLAS thread would hold a core against everything else).
    limit_blas_threads(1)
    gc.collect()
    gc.freeze()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    achieved = {"gc_frozen": True, "switch_interval_s": SWITCH_INTERVAL_S, "cpu": None,
                "realtime_priority": 0, "memory_locked": False}
    if getattr(cycle_config, "lock_memory", False):
        achieved["memory_locked"] = lock_memory()
    latency_us = getattr(cycle_config, "cpu_wakeup_latency_us", None)
    achieved["cpu_wakeup_latency_us"] = (latency_us if latency_us is not None and hold_cpu_wakeup_latency(latency_us)
                                         else None)
    slice_us = getattr(cycle_config, "slice_us", None)
    achieved["slice_us"] = slice_us if slice_us and request_short_slice(slice_us) else None
    priority = getattr(cycle_config, "realtime_priority", 0)
    if priority and use_realtime_scheduling(priority):  # after the slice: sched_setattr sets SCHED_OTHER
        achieved["realtime_priority"] = priority
    nice = getattr(cycle_config, "nice", None)
    # Under SCHED_FIFO a nice value does nothing; refused real time, it is the fallback.
    if nice is not None and not achieved["realtime_priority"]:
        raise_priority(nice)
    achieved["nice"] = os.getpriority(os.PRIO_PROCESS, 0)  # what the kernel has, granted or not
    setting = getattr(cycle_config, "cpu", None)
    # Under SCHED_FIFO the controller preempts any ordinary process the moment its timer fires,
    # so no CPU needs to be kept for it, and unpinned the kernel can run it on whichever CPU is
    # free first when one is held (by the host, or by kernel code that does not yield).
    cpu = None if setting == "auto" and achieved["realtime_priority"] else controller_cpu(setting)
    if cpu is not None and keep_to_cpus({cpu}, "controller"):
        achieved["cpu"] = cpu
    return achieved


def _threads() -> list[int]:
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        return [0]
