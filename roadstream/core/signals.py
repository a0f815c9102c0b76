"""SIGINT/SIGTERM handling for a running graph (``roadstream run``, ``replay``): a graceful stop first."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from typing import TYPE_CHECKING, Any, Iterator

if TYPE_CHECKING:
    from .runtime import Runtime

__all__ = ["install_signal_handlers"]


@contextlib.contextmanager
def install_signal_handlers(runtime: "Runtime") -> Iterator[None]:
    """SIGINT/SIGTERM -> ``runtime.stop("signal")`` (graceful: drain, flush, close); a second one is fatal."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, frame: Any) -> None:
        # stop first; then say so with os.write, not print: the handler may interrupt the main
        # thread inside a write to the same buffered stderr (a reentrant call there raises)
        runtime.stop("signal")
        for sig, prev in previous.items():
            signal.signal(sig, prev)
        try:
            os.write(2, f"\nroadstream: {signal.Signals(signum).name}: stopping (drain, flush, close); "
                        f"again to abort\n".encode())
        except OSError:
            pass

    for sig in previous:
        signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, prev in previous.items():
            signal.signal(sig, prev)

