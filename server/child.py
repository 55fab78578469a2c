"""The service's child processes (the stitching worker, the alignment, the demo renderer), one
way: spawned (never forked: a forked child would inherit the event loop's threads and locks),
spoken to through a pipe in typed messages (dataclasses), with the pixels in shared memory that
the service process owns, checked for health, stopped and restarted.

A child's ``main(channel, *args)`` sets itself up, calls ``channel.ready()`` (or :class:`Failed`
naming why it cannot serve) and then answers messages until :class:`Stop` or the pipe closes;
:func:`serve` is that loop.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: How long a child has to finish after :class:`Stop` before it is killed.
STOP_TIMEOUT_S = 2.0
#: Held while a child is spawned: a child inherits the environment of that moment, and one
#: child's variables (:class:`ChildProcess` ``env``) must not leak into another's.
_SPAWN_LOCK = threading.Lock()


@dataclass(frozen=True)
class Ready:
    """child -> service: set up, serving."""

    pid: int


@dataclass(frozen=True)
class Failed:
    """child -> service: it cannot serve (the reason); it ends after sending this."""

    error: str


@dataclass(frozen=True)
class Stop:
    """service -> child: end."""


class ChildFailed(RuntimeError):
    """A child that would not start, died or did not answer in time."""


class ChildTimeout(ChildFailed):
    """A child that is alive but did not start or answer in time."""


def reason(exc: BaseException) -> str:
    """An exception as a message can carry it: its type and its text."""
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class Channel:
    """One end of the pipe; sending is thread-safe (a child's load thread and its main loop
    both send; so do the service's threads)."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._send_lock = threading.Lock()

    def send(self, message: Any) -> None:
        with self._send_lock:
            self.conn.send(message)

    def ready(self) -> None:
        """The child's word that it is set up."""
        self.send(Ready(os.getpid()))

    def poll(self, timeout: float = 0.0) -> bool:
        return self.conn.poll(timeout)

    def recv(self) -> Any:
        return self.conn.recv()

    def close(self) -> None:
        self.conn.close()


def serve(channel: Channel, handle: Callable[[Any], Any]) -> None:
    """The child's loop: each message to ``handle``, its answer (unless None) sent back."""
    while True:
        try:
            message = channel.recv()
        except (EOFError, OSError):
            return
        if isinstance(message, Stop):
            return
        answer = handle(message)
        if answer is not None:
            channel.send(answer)


def _entry(
    main: Callable[..., None],
    conn: Connection,
    log_level: int,
    nice: int,
    idle: bool,
    args: tuple,
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C is the service's to handle
    if nice:
        os.nice(nice)
    if idle and hasattr(os, "SCHED_IDLE"):
        # Before any thread starts: threads inherit their creator's policy.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    name = mp.current_process().name
    logging.basicConfig(level=log_level, format=f"{name} %(levelname)s %(message)s")
    with contextlib.suppress(KeyboardInterrupt):
        main(Channel(conn), *args)


@contextlib.contextmanager
def _environment(env: dict[str, str]) -> Iterator[None]:
    """``env`` in this process's environment while a child is spawned (it is read at the
    child's start, before any import: OpenBLAS sizes its thread pool as numpy loads it)."""
    with _SPAWN_LOCK:
        saved = {key: os.environ.get(key) for key in env}
        os.environ.update(env)
        try:
            yield
        finally:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value


class ChildProcess:
    """One child running ``main`` (a module-level function: it is pickled to the child).
    ``start`` blocks until the child is ready: call it from a thread, not the event loop.
    ``nice`` lowers the child's priority by that much; ``idle`` runs it under Linux's
    ``SCHED_IDLE`` policy (a core only when no other thread wants it); ``env`` adds to its
    environment."""

    def __init__(
        self,
        main: Callable[..., None],
        name: str,
        nice: int = 0,
        idle: bool = False,
        env: dict[str, str] | None = None,
    ) -> None:
        self.main = main
        self.name = name
        self.nice = nice
        self.idle = idle
        self.env = dict(env or {})
        self._ctx = mp.get_context("spawn")
        self._proc: mp.process.BaseProcess | None = None
        self._channel: Channel | None = None
        self.pid: int | None = None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.exitcode

    def start(
        self,
        *args: Any,
        timeout: float = 60.0,
        on_message: Callable[[Any], None] | None = None,
        cancelled: Callable[[], bool] = lambda: False,
    ) -> None:
        """Spawn the child (stopping the one before) and wait for its :class:`Ready`;
        messages it sends before that go to ``on_message``. :class:`ChildFailed` when it
        says it cannot serve, dies, takes over ``timeout`` or ``cancelled()`` turns true."""
        self.stop()
        parent, child = self._ctx.Pipe(duplex=True)
        level = logging.getLogger().getEffectiveLevel()
        proc = self._ctx.Process(
            target=_entry,
            args=(self.main, child, level, self.nice, self.idle, args),
            name=self.name,
            daemon=True,
        )
        with _environment(self.env):
            proc.start()
        child.close()
        self._proc, self._channel = proc, Channel(parent)
        try:
            ready = self._wait_ready(timeout, on_message, cancelled)
        except BaseException:
            self.kill()
            raise
        self.pid = ready.pid

    def _wait_ready(
        self,
        timeout: float,
        on_message: Callable[[Any], None] | None,
        cancelled: Callable[[], bool],
    ) -> Ready:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not cancelled():
            if not self.poll(0.2):
                if not self.alive:
                    raise ChildFailed(f"{self.name} exited (code {self.exitcode})")
                continue
            message = self.recv()
            if isinstance(message, Ready):
                return message
            if isinstance(message, Failed):
                raise ChildFailed(message.error)
            if on_message is not None:
                on_message(message)
        raise ChildTimeout(f"{self.name} did not start within {timeout:.0f} s")

    def _live_channel(self) -> Channel:
        if self._channel is None:
            raise ChildFailed(f"{self.name} is not running")
        return self._channel

    def send(self, message: Any) -> None:
        """To the child; OSError (BrokenPipeError) when it has gone."""
        self._live_channel().send(message)

    def poll(self, timeout: float = 0.0) -> bool:
        try:
            return self._live_channel().poll(timeout)
        except (EOFError, OSError):
            raise ChildFailed(f"{self.name} has gone (code {self.exitcode})") from None

    def recv(self) -> Any:
        """The child's next message; :class:`ChildFailed` when it has gone."""
        try:
            return self._live_channel().recv()
        except (EOFError, OSError):
            raise ChildFailed(f"{self.name} has gone (code {self.exitcode})") from None

    def call(self, message: Any, timeout: float | None = None) -> Any:
        """Send ``message`` and wait for the answer (at most ``timeout`` s)."""
        try:
            self.send(message)
        except OSError:
            raise ChildFailed(f"{self.name} has gone (code {self.exitcode})") from None
        if timeout is not None and not self.poll(timeout):
            raise ChildTimeout(f"{self.name} did not answer within {timeout:.0f} s")
        return self.recv()

    def stop(self) -> None:
        """Ask the child to end; killed when it has not within ``STOP_TIMEOUT_S``."""
        if self._channel is not None:
            with contextlib.suppress(Exception):
                self._channel.send(Stop())
        if self._proc is not None:
            self._proc.join(timeout=STOP_TIMEOUT_S)
        self.kill()

    def kill(self) -> None:
        proc, channel = self._proc, self._channel
        self._proc = self._channel = None
        if proc is not None and proc.is_alive():
            proc.kill()
            proc.join(timeout=STOP_TIMEOUT_S)
        if channel is not None:
            with contextlib.suppress(Exception):
                channel.close()


class SharedBlock:
    """Shared memory that the service process creates and unlinks; its children
    :func:`attach` to it by ``name``."""

    def __init__(self, size: int) -> None:
        self._shm = SharedMemory(create=True, size=size)
        self.name = self._shm.name

    @property
    def buf(self) -> memoryview:
        return self._shm.buf  # type: ignore[return-value]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._shm.close()
        with contextlib.suppress(Exception):
            self._shm.unlink()


def attach(name: str) -> SharedMemory:
    """In a child: the service's block ``name``. The child shares the service's resource
    tracker (it was spawned from it), where attaching re-registers the name: a no-op."""
    return SharedMemory(name=name)


def detach(shm: SharedMemory) -> None:
    """In a child: let go of a block (views of it still held keep it mapped)."""
    with contextlib.suppress(BufferError, OSError):
        shm.close()


def array(buf: memoryview, offset: int, shape: tuple[int, ...]) -> np.ndarray:
    """A uint8 array of ``shape`` over ``buf`` from ``offset`` (no copy)."""
    return np.frombuffer(buf, np.uint8, int(np.prod(shape)), offset).reshape(shape)
