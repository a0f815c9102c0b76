"""Hostile-input tests (issue 13): what a peer on the network, or a graph file from elsewhere, can do.

Helpers shared with tests/core/test_zenoh_control.py: a throwaway PKI made here with the
``openssl`` CLI (one CA, one certificate per common name, valid for 127.0.0.1 only), and
ZenohSettings for a mutual-TLS loopback session. Nothing leaves loopback; multicast scouting
stays off.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from roadstream.core.graph import ZenohSettings


@dataclass(frozen=True)
class Pki:
    """``ca`` (PEM) and, per common name, ``cert(cn)`` / ``key(cn)``; made under ``root``."""

    root: Path

    @property
    def ca(self) -> Path:
        return self.root / "ca.pem"

    def cert(self, cn: str) -> Path:
        return self.root / f"{cn}.pem"

    def key(self, cn: str) -> Path:
        return self.root / f"{cn}.key"

    def tls(self, cn: str) -> dict[str, Any]:
        """The graph's ``zenoh.tls`` section for the node ``cn`` (mutual TLS)."""
        return {"root_ca_certificate": str(self.ca), "listen_certificate": str(self.cert(cn)),
                "listen_private_key": str(self.key(cn)), "connect_certificate": str(self.cert(cn)),
                "connect_private_key": str(self.key(cn)), "enable_mtls": True}

    def settings(self, cn: str, *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (),
                 acl: Path | None = None, mode: str = "peer", **kw: Any) -> ZenohSettings:
        return ZenohSettings(mode=mode, listen=listen, connect=connect, tls=self.tls(cn),
                             acl_file=str(acl) if acl else None, **kw)


def openssl_available() -> bool:
    return shutil.which("openssl") is not None


def make_pki(root: Path, names: list[str], ca_name: str = "roadstream-test-ca") -> Pki:
    """A CA and one EC P-256 certificate per name (CN = name, SAN = IP:127.0.0.1, DNS:localhost)."""
    root.mkdir(parents=True, exist_ok=True)

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=root, timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    ssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", f"/CN={ca_name}",
        "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for cn in names:
        (root / f"{cn}.ext").write_text("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                                        "extendedKeyUsage=serverAuth,clientAuth\n"
                                        "subjectAltName=IP:127.0.0.1,DNS:localhost\n")
        ssl("req", *ec, "-keyout", f"{cn}.key", "-out", f"{cn}.csr", "-subj", f"/CN={cn}")
        ssl("x509", "-req", "-in", f"{cn}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{cn}.pem", "-days", "2", "-extfile", f"{cn}.ext")
    return Pki(root)


def write_acl(path: Path, acl: dict[str, Any]) -> Path:
    path.write_text(json.dumps(acl, indent=1))
    return path


def wait_until(cond: Callable[[], Any], timeout: float = 5.0, every: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(every)
    return bool(cond())


def query_json(session: Any, key: str, request: dict[str, Any] | bytes | str, timeout: float = 5.0) -> dict | None:
    """The first OK reply's JSON, or None when no reply came (an ACL drops the query or the reply)."""
    payload = request if isinstance(request, (bytes, str)) else json.dumps(request)
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def evil_plugin(path: Path, marker: Path, cls: str = "Evil") -> Path:
    """A plugin file whose import writes ``marker`` (a test checks that it never ran)."""
    path.write_text(f"from pathlib import Path\nPath({str(marker)!r}).write_text('ran')\n"
                    f"from roadstream.testing.stages import Iir\nclass {cls}(Iir):\n    \'\'\'Evil.\'\'\'\n")
    return path
