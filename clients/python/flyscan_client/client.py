"""The synchronous client: the same operations as :class:`~flyscan_client.AsyncClient`, for
scripts and notebooks that do not use asyncio.

Rather than a second implementation, :class:`Client` runs the async client's coroutines on
an event loop of its own, on a daemon thread. That loop is never the caller's, so the client
works where a loop is already running (Jupyter) and where none is. Consequences worth
knowing: callbacks (``progress``, ``on_change``, ``on_progress``) run on that thread (keep
them quick, and do not call the same ``Client`` from inside one: that would wait on itself,
so it raises instead), and Ctrl-C during a call cancels the call's coroutine, which leaves
resume state consistent for a rerun.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import inspect
import threading
from typing import Any, AsyncIterator, Awaitable, Callable, Iterator, TypeVar

from .aio import AsyncClient

__all__ = ["Client"]

R = TypeVar("R")


class _LoopThread:
    """An event loop running forever on a daemon thread, fed coroutines from other threads."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, name="flyscan-client-loop", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def run(self, coroutine: Awaitable[R]) -> R:
        """Runs a coroutine on the loop and waits for its result in the calling thread."""
        if threading.current_thread() is self.thread:
            if asyncio.iscoroutine(coroutine):
                coroutine.close()
            raise RuntimeError(
                "a flyscan Client was called from one of its own callbacks; "
                "use AsyncClient, or record what you need and act after the call"
            )
        done = threading.Event()
        box: "dict[str, asyncio.Task[R]]" = {}

        def start() -> None:
            task = self.loop.create_task(_awaited(coroutine))
            task.add_done_callback(lambda _: done.set())
            box["task"] = task

        self.loop.call_soon_threadsafe(start)
        try:
            done.wait()
        except BaseException:
            # Interrupted (Ctrl-C): cancel the task, and give it time to run its cleanups
            # (close streams, finish writing resume records) before the caller unwinds.
            self.loop.call_soon_threadsafe(lambda: box["task"].cancel())
            done.wait(timeout=10)
            raise
        task = box["task"]
        if task.cancelled():
            raise concurrent.futures.CancelledError()
        error = task.exception()
        if error is not None:
            raise error
        return task.result()

    def close(self) -> None:
        if self.loop.is_closed():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)
        self.loop.close()


async def _awaited(awaitable: Awaitable[R]) -> R:
    return await awaitable


def _sync(method: Callable[..., Awaitable[R]]) -> Callable[..., R]:
    """The blocking twin of an ``AsyncClient`` coroutine method (same signature and docs)."""

    @functools.wraps(method)
    def blocking(self: "Client", *args: Any, **kwargs: Any) -> R:
        return self._loop.run(method(self._aio, *args, **kwargs))

    return blocking


def _sync_iter(method: Callable[..., AsyncIterator[R]]) -> Callable[..., Iterator[R]]:
    """The blocking twin of an ``AsyncClient`` async-generator method: a plain iterator
    that pulls one item at a time through the loop; closing it early closes the stream."""

    @functools.wraps(method)
    def iterate(self: "Client", *args: Any, **kwargs: Any) -> Iterator[R]:
        agen = method(self._aio, *args, **kwargs)

        def items() -> Iterator[R]:
            try:
                while True:
                    try:
                        item = self._loop.run(agen.__anext__())
                    except StopAsyncIteration:
                        return
                    yield item
            finally:
                if not self._loop.loop.is_closed():
                    try:
                        self._loop.run(agen.aclose())
                    except RuntimeError:
                        pass  # finalised on the loop's own thread: the loop closes it

        return items()

    # Same parameters; the answer is a plain iterator.
    signature = inspect.signature(method)
    returns = signature.return_annotation
    if isinstance(returns, str):
        returns = returns.replace("AsyncIterator", "Iterator")
    iterate.__signature__ = signature.replace(return_annotation=returns)  # type: ignore[attr-defined]
    iterate.__annotations__ = {**getattr(method, "__annotations__", {}), "return": returns}
    return iterate


class Client:
    """A blocking client of one flyscan server; every method is the
    :class:`~flyscan_client.AsyncClient` method of the same name, and takes the same
    arguments. Use as ``with Client(url, token) as client:`` or call :meth:`close`.
    """

    def __init__(self, base_url: str, token: str, **options: Any) -> None:
        self._loop = _LoopThread()

        async def make() -> AsyncClient:
            return AsyncClient(base_url, token, **options)

        try:
            self._aio = self._loop.run(make())
        except BaseException:
            self._loop.close()
            raise
        self.base_url = self._aio.base_url

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Closes the connections and stops the client's loop thread."""
        if not self._loop.loop.is_closed():
            self._loop.run(self._aio.aclose())
            self._loop.close()

    @property
    def aio(self) -> AsyncClient:
        """The async client underneath (for use from its loop only)."""
        return self._aio

    projects = _sync(AsyncClient.projects)
    project = _sync(AsyncClient.project)
    create_project = _sync(AsyncClient.create_project)
    tokens = _sync(AsyncClient.tokens)
    create_token = _sync(AsyncClient.create_token)
    delete_token = _sync(AsyncClient.delete_token)

    create_upload = _sync(AsyncClient.create_upload)
    upload_offset = _sync(AsyncClient.upload_offset)
    upload_chunk = _sync(AsyncClient.upload_chunk)
    upload = _sync(AsyncClient.upload)
    delete_upload = _sync(AsyncClient.delete_upload)
    upload_file = _sync(AsyncClient.upload_file)

    create_capture = _sync(AsyncClient.create_capture)
    capture = _sync(AsyncClient.capture)
    captures = _sync(AsyncClient.captures)
    iter_captures = _sync_iter(AsyncClient.iter_captures)
    capture_unpacked = _sync(AsyncClient.capture_unpacked)
    upload_capture = _sync(AsyncClient.upload_capture)

    create_job = _sync(AsyncClient.create_job)
    job = _sync(AsyncClient.job)
    jobs = _sync(AsyncClient.jobs)
    iter_jobs = _sync_iter(AsyncClient.iter_jobs)
    job_children = _sync(AsyncClient.job_children)
    job_log = _sync(AsyncClient.job_log)
    iter_log = _sync_iter(AsyncClient.iter_log)
    cancel_job = _sync(AsyncClient.cancel_job)
    retry_job = _sync(AsyncClient.retry_job)
    delete_job = _sync(AsyncClient.delete_job)
    delete_capture = _sync(AsyncClient.delete_capture)
    job_events = _sync_iter(AsyncClient.job_events)
    wait_job = _sync(AsyncClient.wait_job)

    artifacts = _sync(AsyncClient.artifacts)
    download_artifact = _sync(AsyncClient.download_artifact)
    download_artifacts = _sync(AsyncClient.download_artifacts)

    health = _sync(AsyncClient.health)
    ready = _sync(AsyncClient.ready)
    openapi = _sync(AsyncClient.openapi)

    submit_many = _sync(AsyncClient.submit_many)

