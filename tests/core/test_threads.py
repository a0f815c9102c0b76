"""roadstream/core/threads.py: one BLAS thread per roadstream process unless ROADSTREAM_BLAS_THREADS says
otherwise; a bad value is a clear error that names the variable and its value."""

from __future__ import annotations

import subprocess
import sys

import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from roadstream.core.errors import ConfigError
from roadstream.core.threads import ENV, blas_threads_setting, limit_blas_threads


def test_setting_parses_the_variable() -> None:
    assert blas_threads_setting({}) == 1
    assert blas_threads_setting({ENV: " 3 "}) == 3
    assert blas_threads_setting({ENV: "default"}) is None
    for bad in ("two", "0", "-1", "1e9"):
        with pytest.raises(ConfigError, match=f"{ENV}='{bad}'"):
            blas_threads_setting({ENV: bad})


def test_limit_reaches_numpys_blas() -> None:
    before = {d["prefix"]: d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"}
    try:
        assert limit_blas_threads({ENV: "1"}) == 1
        blas = [d for d in threadpool_info() if d["user_api"] == "blas"]
        assert blas and all(d["num_threads"] == 1 for d in blas)
        assert limit_blas_threads({ENV: "default"}) is None
        assert all(d["num_threads"] == 1 for d in threadpool_info() if d["user_api"] == "blas")
    finally:
        for n in set(before.values()):
            threadpool_limits(limits=n, user_api="blas")


def test_cli_rejects_a_bad_value_with_exit_2() -> None:
    proc = subprocess.run([sys.executable, "-m", "roadstream", "graph", "config/replay.yaml"],
                          capture_output=True, text=True, env={"PATH": "", ENV: "many"}, check=False)
    assert proc.returncode == 2, proc.stderr
    assert f"{ENV}='many'" in proc.stderr
