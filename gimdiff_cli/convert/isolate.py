"""Native calls in a forked child, so that a crash in a C library is an exception, not the end
of the command.

xatlas (0.0.11, the unwrapper behind faces without UVs) dies with SIGSEGV in its worker threads
on some closed smooth surfaces: an exact icosphere of 81,920 faces does every time here, and
users of TRELLIS and stable-dreamfusion report the same on large generated meshes. Run in the
command's own process, that is a "Segmentation fault" and exit code 139 with nothing said about
the file. `call_in_child` runs such a call in a forked child on Linux and raises ChildCrashed
when a signal ends it, so the caller can try another way; Ctrl-C (or any exception) in the
parent stops the child at once, so a long native call no longer ignores it until it returns.
"""

from __future__ import annotations

import io
import os
import signal
import sys
import time
import warnings
from typing import Callable

import numpy as np

# A child writes one status byte, then the number of its arrays (4 bytes) and the arrays
# (np.save, no pickles), or its error's text.
_OK, _ERROR = b"K", b"E"
_READ_CHUNK = 1 << 20


class ChildCrashed(RuntimeError):
    """The child process ended without an answer: `how` says how ("signal SIGSEGV")."""

    def __init__(self, how: str):
        super().__init__(how)
        self.how = how


class ChildFailed(RuntimeError):
    """The call raised an exception in the child (its type and message as text)."""


def isolation_available() -> bool:
    """True where calls run in a child (Linux, where fork is safe and cheap)."""
    return sys.platform.startswith("linux")


def call_in_child(fn: Callable[..., tuple[np.ndarray, ...]], *args) -> tuple[np.ndarray, ...]:
    """fn(*args), which returns a tuple of numpy arrays, computed in a forked child on Linux
    (in this process elsewhere). Raises ChildCrashed when the child dies without answering
    (a signal, the out-of-memory killer) and ChildFailed when fn raises there."""
    if not isolation_available():
        return fn(*args)
    read_fd, write_fd = os.pipe()
    # Ctrl-C is held back until the parent is inside the try that reads the answer, so that no
    # interrupt can land between the fork and the cleanup that kills the child.
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        with warnings.catch_warnings():
            # Python 3.12+ warns about forking a process with threads (numpy's BLAS pool has
            # some): the child only runs the native call and writes to a pipe, taking no lock
            # they may hold.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
    except BaseException:  # no child (out of processes or memory): undo, and say so
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        os.close(read_fd)
        os.close(write_fd)
        raise
    if pid == 0:  # the child: never return into the parent's stack, never run its atexit hooks
        os.close(read_fd)
        _child(fn, args, write_fd, held)
    answer = bytearray()
    try:
        os.close(write_fd)
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        while chunk := os.read(read_fd, _READ_CHUNK):  # a signal handler (Ctrl-C) raises here
            answer += chunk
        _, status = os.waitpid(pid, 0)
        pid = None
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        os.close(read_fd)
        if pid is not None:  # interrupted: the child must not outlive the call
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
    if answer[:1] == _OK and os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0:
        count = int.from_bytes(answer[1:5], "little")
        data = io.BytesIO(bytes(answer[5:]))
        return tuple(np.load(data, allow_pickle=False) for _ in range(count))
    if os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGINT:
        raise KeyboardInterrupt  # Ctrl-C reached the child first: the parent stops too
    if answer[:1] == _ERROR:
        raise ChildFailed(bytes(answer[1:]).decode("utf-8", "replace"))
    raise ChildCrashed(_how(status))


def cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (a native call's child counts
    where the work it did would have counted in this process)."""
    t = os.times()
    return time.process_time() + t.children_user + t.children_system


def die_with_parent() -> None:
    """On Linux, have the kernel kill this process when its parent dies (a hung native call
    must not outlive a killed command)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _child(fn, args, write_fd: int, mask: set) -> None:
    code = 0
    try:
        if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # (a batch worker ignores it)
            signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C ends the child even inside C code
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        die_with_parent()
        out = fn(*args)
        buf = io.BytesIO()
        buf.write(_OK + len(out).to_bytes(4, "little"))
        for array in out:
            np.save(buf, np.asarray(array), allow_pickle=False)
        payload = buf.getvalue()
    except BaseException as e:  # noqa: BLE001 - everything goes back to the parent as text
        payload, code = _ERROR + f"{type(e).__name__}: {e}".encode(), 1
    try:
        view = memoryview(payload)
        while view:
            view = view[os.write(write_fd, view):]
    finally:
        os._exit(code)


def signal_text(number: int) -> str:
    """"signal SIGSEGV" for 11; a real-time signal, which has no name, by its number."""
    try:
        return f"signal {signal.Signals(number).name}"
    except ValueError:
        return f"signal {number}"


def _how(status: int) -> str:
    if os.WIFSIGNALED(status):
        return signal_text(os.WTERMSIG(status))
    return f"exit code {os.WEXITSTATUS(status)} without an answer"
