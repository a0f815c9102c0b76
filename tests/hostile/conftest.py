"""Fixtures of the hostile-input tests: a throwaway PKI (openssl CLI) and an endless test graph."""

from __future__ import annotations

from pathlib import Path

import pytest

from hostile import Pki, make_pki, openssl_available

NAMES = ["aggregator", "car1", "car2", "operator", "intruder", "viewer", "fleet-ingest"]


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """CA + certificates for aggregator, car1, car2, operator, intruder, viewer, fleet-ingest (CN = name)."""
    if not openssl_available():
        pytest.skip("the openssl CLI is needed to make test certificates")
    return make_pki(tmp_path_factory.mktemp("pki"), NAMES)


@pytest.fixture(scope="session")
def rogue_pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """Another CA's certificate for CN operator: right name, wrong issuer."""
    if not openssl_available():
        pytest.skip("the openssl CLI is needed to make test certificates")
    return make_pki(tmp_path_factory.mktemp("rogue"), ["operator"], ca_name="rogue-ca")


@pytest.fixture
def marker(tmp_path: Path) -> Path:
    """A file that hostile plugin code creates when it runs (it must not exist afterwards)."""
    return tmp_path / "PWNED"

