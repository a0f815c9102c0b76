"""How many threads the BLAS libraries under numpy and scipy may use in a roadstream process.

roadstream's matrices are small (the filter's 5 x 5, the identification's 6000 x 8 least squares, the
process-noise table's 10 x 10 exponentials), and the process already runs work side by side: the
stage chain on the main thread, vehicle identification on a background worker, Zenoh's own threads.
OpenBLAS's default (a thread per core, spin-waiting between calls) then buys nothing, and on a loaded
machine it costs a great deal. Measured on the 2-core CI machine with
``.venv/bin/python tools/blas_threads_study.py --minutes 10 --load 2`` (two busy processes beside the
replay): a 10 min replay took 22.1 s with the default and 12.6 s with one BLAS thread, the pasckf stage
170.7 vs 13.3 us/sample (its Van Loan table, 1 201 stacked 10 x 10 exponentials, is rebuilt for every
identified car while identification runs beside it). With nothing else running, a 60 min replay
(``--minutes 60``) took 26.1 vs 25.2 s.

:func:`limit_blas_threads` is called once by the command line (``roadstream ...``) before any work.
``ROADSTREAM_BLAS_THREADS`` overrides it: a number of threads, or ``default`` to leave the libraries
as they start. A library user who imports roadstream decides for their own process (threadpoolctl's
``threadpool_limits``).
"""

from __future__ import annotations

import os

from roadstream.core.errors import ConfigError

__all__ = ["DEFAULT_BLAS_THREADS", "ENV", "blas_threads_setting", "limit_blas_threads"]

ENV = "ROADSTREAM_BLAS_THREADS"
DEFAULT_BLAS_THREADS = 1


def blas_threads_setting(environ: dict[str, str] | None = None) -> int | None:
    """The BLAS thread count asked for (None: leave the libraries' default). Bad values name the variable."""
    raw = (os.environ if environ is None else environ).get(ENV, "").strip()
    if not raw:
        return DEFAULT_BLAS_THREADS
    if raw.lower() == "default":
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ConfigError(f"environment: {ENV}={raw!r} is not a number of threads or 'default'") from None
    if not 1 <= n <= 1024:
        raise ConfigError(f"environment: {ENV}={raw!r} must be 1..1024 threads or 'default'")
    return n


def limit_blas_threads(environ: dict[str, str] | None = None) -> int | None:
    """Apply :func:`blas_threads_setting` to every BLAS library loaded now (numpy's and scipy's OpenBLAS).

    Returns the limit applied (None: nothing changed). The limit holds for the rest of the process.
    """
    n = blas_threads_setting(environ)
    if n is None:
        return None
    import numpy  # noqa: F401 - load the BLAS libraries first, so that the limit reaches them
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=n, user_api="blas")
    return n
