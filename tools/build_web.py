#!/usr/bin/env python3
"""Vendor the web map's browser library: Leaflet from the npm registry, pinned by web/package-lock.json.

    python tools/build_web.py            # npm ci --ignore-scripts in web/, copy Leaflet's dist
    python tools/build_web.py --check    # only verify the vendored copy matches the lock (exit 1 if not)

Copies ``web/node_modules/leaflet/dist/{leaflet.js, leaflet.css, images/*.png}`` and Leaflet's
LICENSE (BSD-2-Clause: the notice travels with the copy) to
``roadstream/fleet/web/static/vendor/leaflet/``, plus ``MANIFEST.json`` (version, integrity of
the lock, sha256 of each copied file). That folder is build output (git-ignored): the page is
served without any CDN at run time. ``npm ci`` installs exactly the lock's versions and
checks their integrity hashes; ``--ignore-scripts`` runs no package install script.
Needs node/npm (Debian: ``apt-get install -y npm``) and the npm registry once.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "web"
VENDOR = ROOT / "roadstream" / "fleet" / "web" / "static" / "vendor" / "leaflet"
FILES = ("leaflet.js", "leaflet.css")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def locked_leaflet(web: Path = WEB) -> dict[str, str]:
    """Leaflet's version and integrity from web/package-lock.json (checking package.json pins it exactly)."""
    pkg = json.loads((web / "package.json").read_text())
    lock = json.loads((web / "package-lock.json").read_text())
    wanted = pkg.get("dependencies", {}).get("leaflet", "")
    if not wanted or not wanted[0].isdigit():
        raise SystemExit(
            f'build_web: web/package.json must pin leaflet exactly (e.g. "1.9.4"), got {wanted!r}'
        )
    entry = lock.get("packages", {}).get("node_modules/leaflet")
    if not entry or entry.get("version") != wanted:
        raise SystemExit(
            f"build_web: web/package-lock.json has leaflet {entry and entry.get('version')!r}, "
            f"package.json pins {wanted!r}: run `npm install --ignore-scripts` in web/ and commit the lock"
        )
    return {"version": entry["version"], "integrity": entry.get("integrity", "")}


def npm_ci(web: Path = WEB, npm: str = "npm") -> None:
    exe = shutil.which(npm)
    if exe is None:
        raise SystemExit(
            f"build_web: {npm!r} not found: install node and npm (Debian: apt-get install -y npm)"
        )
    cmd = [exe, "ci", "--ignore-scripts", "--no-audit", "--no-fund"]
    print("build_web:", " ".join(cmd), "in", web, flush=True)
    proc = subprocess.run(cmd, cwd=web, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"build_web: npm ci failed (exit {proc.returncode})")


def copy_dist(web: Path = WEB, dest: Path = VENDOR) -> dict[str, object]:
    """Copy Leaflet's dist into ``dest`` (replacing it) and write its MANIFEST.json; returns the manifest."""
    locked = locked_leaflet(web)
    mod = web / "node_modules" / "leaflet"
    installed = json.loads((mod / "package.json").read_text()).get("version")
    if installed != locked["version"]:
        raise SystemExit(
            f"build_web: web/node_modules has leaflet {installed!r}, the lock {locked['version']!r}: "
            "run without --no-install"
        )
    dist = mod / "dist"
    sources = [dist / f for f in FILES] + sorted((dist / "images").glob("*.png")) + [mod / "LICENSE"]
    missing = [str(s) for s in sources if not s.is_file()]
    if missing:
        raise SystemExit(f"build_web: missing in the leaflet package: {', '.join(missing)}")
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "images").mkdir(parents=True)
    files = {}
    for src in sources:
        rel = src.relative_to(dist) if src.is_relative_to(dist) else Path("LICENSE.txt")
        shutil.copyfile(src, tmp / rel)
        files[rel.as_posix()] = _sha256(tmp / rel)
    manifest: dict[str, object] = {"package": "leaflet", **locked, "files": files}
    (tmp / "MANIFEST.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)
    return manifest


def check(web: Path = WEB, dest: Path = VENDOR) -> list[str]:
    """Problems with the vendored copy (empty: it is the locked version, every file intact)."""
    locked = locked_leaflet(web)
    mf = dest / "MANIFEST.json"
    if not mf.is_file():
        return [f"{dest} is not built (run python tools/build_web.py)"]
    manifest = json.loads(mf.read_text())
    problems = []
    if manifest.get("version") != locked["version"]:
        problems.append(f"vendored leaflet {manifest.get('version')!r}, the lock pins {locked['version']!r}")
    for rel, digest in dict(manifest.get("files", {})).items():
        f = dest / rel
        if not f.is_file():
            problems.append(f"{rel}: missing")
        elif _sha256(f) != digest:
            problems.append(f"{rel}: changed since the build")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="verify the vendored copy, build nothing")
    ap.add_argument(
        "--no-install", action="store_true", help="copy from web/node_modules as it is (no npm ci)"
    )
    ap.add_argument("--npm", default="npm", help="the npm executable (default: npm on PATH)")
    args = ap.parse_args(argv)
    if args.check:
        problems = check()
        for p in problems:
            print(f"build_web: {p}", file=sys.stderr)
        if not problems:
            print(f"build_web: {VENDOR.relative_to(ROOT)} is leaflet {locked_leaflet()['version']}, intact")
        return 1 if problems else 0
    if not args.no_install:
        npm_ci(npm=args.npm)
    manifest = copy_dist()
    print(
        f"build_web: leaflet {manifest['version']} -> {VENDOR.relative_to(ROOT)} "
        f"({len(manifest['files'])} files)"  # type: ignore[arg-type]
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
