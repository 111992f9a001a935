"""Waiting for frames on a stream: semaphore claim, stale-post drain, re-open.

A :class:`Reader` claims one of the stream's in-file semaphores by writing
its PID into ``semReadPID`` (the index its PID already holds, else the
preferred index when free, else the first free one; a slot is free when it
holds -1, 0 or the PID of a dead process). Before its first wait it drains
stale posts, so the first frame it returns is newer than the call.

A reader notices a re-created stream (new inode, checked whenever a wait
slice passes without a post) and re-opens it; ``Reader.wait_for(name)``
waits for a stream that does not exist yet.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .errors import StreamError, StreamFormatError, StreamNotFound, StreamTimeout, TooManyReaders
from .stream import Stream, pid_alive

# (inode, index) pairs claimed by Reader objects of this process, so two
# readers in one process never share a semaphore.
_claimed_here: set = set()

POLL_SLICE_S = 0.1
NO_SEMAPHORE_POLL_S = 0.0005
"""cnt0 polling period of a reader whose re-opened stream had no free semaphore."""


class Reader:
    """Waits for new frames of one stream.

    Parameters
    ----------
    stream : Stream or str
        An open stream, or a stream name to open (in ``directory``).
    preferred : int, optional
        Semaphore index to claim when free.
    directory : path, optional
        Stream directory when ``stream`` is a name.
    spin_s : float
        Seconds to poll cnt0 before blocking on the semaphore (0: block at
        once). Spinning cuts the wake-up latency on a dedicated core, at the
        cost of that core's time.

    Attributes
    ----------
    last_cnt0 : int
        cnt0 of the last frame returned (or seen at claim time).
    missed : int
        Frames skipped by the last :meth:`wait` (written but never returned).
    missed_total : int
        Frames skipped since the reader was made.
    reopened : int
        Times the stream was re-created and re-opened under this reader.
    problem : str or None
        Set while the re-created stream has no free semaphore for this reader
        (every one claimed by a live process): it then polls cnt0 (frames come
        within about 0.5 ms, at some CPU cost) and claims one as soon as it is
        free.
    """

    def __init__(self, stream, preferred: int | None = None, directory=None,
                 spin_s: float = 0.0):
        if isinstance(stream, str):
            stream = Stream.open(stream, directory)
            self._owns_stream = True
        else:
            self._owns_stream = False
        if stream.readonly:   # a reader claims a semaphore and waits on it: both write
            raise StreamError(stream.name, "opened read-only: a Reader needs it read-write")
        self.stream = stream
        self.name = stream.name
        self._directory = stream.path.parent
        self._preferred = preferred
        self._pid = os.getpid()
        self.index = -1
        self.missed = 0
        self.missed_total = 0
        self.reopened = 0
        self.spin_s = float(spin_s)
        self.problem = None      # why this reader is degraded (no semaphore), or None
        self._next_claim = 0.0
        self._claim()
        self.last_cnt0 = self.stream.cnt0

    # ------------------------------------------------------------------ claim
    def _claim(self) -> None:
        s = self.stream
        pids = s.sem_read_pid
        n = len(pids)
        key = s.inode

        def free(i):
            p = int(pids[i])
            return (p in (-1, 0) or not pid_alive(p)) and (key, i) not in _claimed_here

        choice = None
        for i in range(n):  # an index this PID already holds, not used by another reader here
            if int(pids[i]) == self._pid and (key, i) not in _claimed_here:
                choice = i
                break
        if choice is None and self._preferred is not None:
            if not 0 <= self._preferred < n:
                raise StreamError(self.name, f"preferred semaphore {self._preferred} outside "
                                             f"0..{n - 1}")
            if free(self._preferred):
                choice = self._preferred
        if choice is None:
            for i in range(n):
                if free(i):
                    choice = i
                    break
        if choice is None:
            raise TooManyReaders(self.name, f"all {n} semaphores are claimed by live readers "
                                            f"(PIDs {sorted(set(int(p) for p in pids))})")
        pids[choice] = self._pid
        _claimed_here.add((key, choice))
        self.index = choice
        s.sems.drain(choice)

    def _release(self) -> None:
        s = self.stream
        if self.index >= 0 and s is not None and s.sem_read_pid is not None:
            _claimed_here.discard((s.inode, self.index))
            if int(s.sem_read_pid[self.index]) == self._pid:
                s.sem_read_pid[self.index] = -1
        self.index = -1

    # ------------------------------------------------------------------ re-open
    def _reopen(self, deadline: float) -> bool:
        """Map the re-created stream; False when it did not appear by ``deadline``."""
        while True:
            try:
                new = Stream.open(self.name, self._directory)
                break
            except (StreamNotFound, StreamError):
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.005)
        self._release()
        if self._owns_stream:
            self.stream.close()
        self.stream = new
        self._owns_stream = True
        self.last_cnt0 = 0
        self.reopened += 1
        self._try_claim()   # every semaphore taken: read by polling cnt0 until one frees
        return True

    def _try_claim(self) -> bool:
        """Claim a semaphore of the (re-opened) stream; on TooManyReaders note it in
        ``problem`` and return False (:meth:`wait` then polls cnt0 and tries again)."""
        try:
            self._claim()
        except TooManyReaders as exc:
            if self.problem is None:
                self.problem = exc.problem + "; reading it by polling until one is free"
            return False
        self.problem = None
        return True

    # ------------------------------------------------------------------ waiting
    def wait(self, timeout: float = 1.0) -> int:
        """Block until a frame newer than the last one returned; return its cnt0.

        The frame is then in ``reader.stream.data`` (zero-copy; see
        :meth:`read` for an untorn copy). ``missed`` counts frames written but
        skipped since the previous call.

        Raises
        ------
        StreamTimeout
            No new frame within ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        while True:
            if self.index < 0 and time.monotonic() >= self._next_claim \
                    and not self._try_claim():   # degraded (see ``problem``): try again
                self._next_claim = time.monotonic() + POLL_SLICE_S
            s = self.stream
            c = s.cnt0
            if c != self.last_cnt0 and not s.writing:
                self._took(c)
                return c
            if self.spin_s > 0:
                c = self._spin_for_new(self.spin_s)
                if c is not None:
                    self._took(c)
                    return c
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise StreamTimeout(self.name, f"no new frame within {timeout:g} s "
                                               f"(cnt0 = {c})")
            if self.index < 0:                   # no semaphore of the re-created stream
                time.sleep(min(remaining, NO_SEMAPHORE_POLL_S))
                if s.is_stale():
                    self._reopen(deadline)
                continue
            if s.sems.timedwait(self.index, min(remaining, POLL_SLICE_S)):
                c = s.cnt0
                if c == self.last_cnt0:
                    continue  # a stale post of a frame already returned
                if s.writing:
                    self._spin_until_written()
                    c = s.cnt0
                self._took(c)
                return c
            if s.is_stale():
                self._reopen(deadline)

    def _spin_for_new(self, limit_s: float):
        s = self.stream
        cnt = s._cnt0
        wflag = s._write
        last = self.last_cnt0
        end = time.perf_counter() + limit_s
        while time.perf_counter() < end:
            if cnt[0] != last and not wflag[0]:
                return int(cnt[0])
        return None

    def _spin_until_written(self, limit_s: float = 0.01) -> None:
        end = time.monotonic() + limit_s
        while self.stream.writing and time.monotonic() < end:
            pass

    def _took(self, c: int) -> None:
        gap = c - self.last_cnt0 - 1 if c > self.last_cnt0 else 0
        self.missed = gap
        self.missed_total += gap
        self.last_cnt0 = c

    def read(self, timeout: float = 1.0, out: np.ndarray | None = None) -> np.ndarray:
        """Wait for the next frame and return an untorn copy of it."""
        self.wait(timeout)
        arr, c = self.stream.copy_frame(out)
        self.copied(c)
        return arr

    def copied(self, c: int) -> None:
        """Note that the frame copied after :meth:`wait` is ``c`` (``copy_frame``'s
        cnt0): when newer frames arrived in between, the one woken for is skipped and
        the next wait is for a frame newer than ``c`` (not ``c`` again, which a caller
        that copies for itself would otherwise process twice)."""
        if c > self.last_cnt0:
            self.missed += c - self.last_cnt0
            self.missed_total += c - self.last_cnt0
            self.last_cnt0 = c

    def latest(self, out: np.ndarray | None = None) -> np.ndarray:
        """An untorn copy of the current frame, without waiting.

        Re-opens the stream first when it was re-created.
        """
        if self.stream.is_stale():
            self._reopen(time.monotonic())
        arr, c = self.stream.copy_frame(out)
        return arr

    @property
    def data(self) -> np.ndarray:
        """Zero-copy view of the live frame."""
        return self.stream.data

    # ------------------------------------------------------------------ lifetime
    @classmethod
    def wait_for(cls, name: str, timeout: float, directory=None, preferred: int | None = None,
                 poll_s: float = 0.01) -> "Reader":
        """Wait up to ``timeout`` seconds for stream ``name`` to exist, then read it.

        Raises
        ------
        StreamTimeout
            The stream did not appear in time.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                return cls(Stream.open(name, directory), preferred=preferred)._own()
            except (StreamNotFound, StreamFormatError) as exc:
                last = exc  # a file another library is still initialising looks malformed
            if time.monotonic() >= deadline:
                raise StreamTimeout(name, f"stream did not appear within {timeout:g} s "
                                          f"({last.problem})")
            time.sleep(poll_s)

    def _own(self) -> "Reader":
        self._owns_stream = True
        return self

    def close(self) -> None:
        """Release the semaphore (and the mapping when this reader opened it)."""
        self._release()
        if self._owns_stream and self.stream is not None:
            self.stream.close()
        self.stream = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
