"""Unnamed process-shared POSIX semaphores living inside a mapped stream file.

ImageStreamIO keeps its semaphores as ``sem_t`` objects inside the stream file
itself, so every process that maps the file shares them. posix_ipc only offers
named semaphores, so these wrappers call glibc directly through ctypes (a
ctypes call into a CDLL releases the GIL while it blocks).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import time

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_sem_init = _libc.sem_init
_sem_init.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint]
_sem_init.restype = ctypes.c_int
_sem_post = _libc.sem_post
_sem_post.argtypes = [ctypes.c_void_p]
_sem_post.restype = ctypes.c_int
_sem_trywait = _libc.sem_trywait
_sem_trywait.argtypes = [ctypes.c_void_p]
_sem_trywait.restype = ctypes.c_int
_sem_timedwait = _libc.sem_timedwait
_sem_timedwait.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Timespec)]
_sem_timedwait.restype = ctypes.c_int
_sem_getvalue = _libc.sem_getvalue
_sem_getvalue.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)]
_sem_getvalue.restype = ctypes.c_int
_sem_destroy = _libc.sem_destroy
_sem_destroy.argtypes = [ctypes.c_void_p]
_sem_destroy.restype = ctypes.c_int


def _raise_errno(what: str):
    err = ctypes.get_errno()
    raise OSError(err, f"{what}: {os.strerror(err)}")


def sem_init(addr: int, value: int = 0) -> None:
    """Initialise a process-shared semaphore at ``addr`` with ``value``."""
    if _sem_init(addr, 1, value) != 0:
        _raise_errno("sem_init")


def sem_destroy(addr: int) -> None:
    _sem_destroy(addr)


class SemaphoreSet:
    """The ``n`` consecutive ``sem_t`` of one stream file.

    Parameters
    ----------
    base : int
        Address of the first semaphore in the caller's mapping.
    n : int
        Number of semaphores.
    stride : int
        Bytes between consecutive semaphores (32 on glibc x86-64).
    """

    def __init__(self, base: int, n: int, stride: int = 32):
        self.addrs = [base + i * stride for i in range(n)]
        self._value = ctypes.c_int(0)
        self._value_ref = ctypes.byref(self._value)
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)

    def post(self, i: int) -> None:
        _sem_post(self.addrs[i])

    def value(self, i: int) -> int:
        _sem_getvalue(self.addrs[i], self._value_ref)
        return self._value.value

    def post_below(self, ceiling: int) -> None:
        """Post every semaphore whose value is below ``ceiling`` (writer rule)."""
        getvalue = _sem_getvalue
        post = _sem_post
        ref = self._value_ref
        val = self._value
        for addr in self.addrs:
            getvalue(addr, ref)
            if val.value < ceiling:
                post(addr)

    def trywait(self, i: int) -> bool:
        """Take one post without blocking; False when there was none."""
        return _sem_trywait(self.addrs[i]) == 0

    def drain(self, i: int, limit: int = 1 << 20) -> int:
        """Take the pending posts, at most ``limit`` (a corrupt file's semaphore may hold
        2^31, minutes of draining); return how many were taken."""
        n = 0
        addr = self.addrs[i]
        while n < limit and _sem_trywait(addr) == 0:
            n += 1
        return n

    def timedwait(self, i: int, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` seconds for a post on semaphore ``i``.

        Returns True when a post was taken, False on timeout. Interrupted
        waits (EINTR) are resumed until the absolute deadline.
        """
        deadline_ns = time.clock_gettime_ns(time.CLOCK_REALTIME) + int(timeout_s * 1e9)
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        addr = self.addrs[i]
        while True:
            if _sem_timedwait(addr, self._ts_ref) == 0:
                return True
            err = ctypes.get_errno()
            if err == errno.ETIMEDOUT:
                return False
            if err != errno.EINTR:
                raise OSError(err, f"sem_timedwait: {os.strerror(err)}")
