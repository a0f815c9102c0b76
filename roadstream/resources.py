"""The files that ship inside the package: default graphs, vehicle files, the DBC, models, schemas.

They are read with :mod:`importlib.resources`, so an installed wheel needs no repository files.
In a checkout, ``roadstream/config`` links to the repository's ``config/`` folder: one copy of each
file, the one the README's commands use.

A packaged graph (``roadstream run live``, the default graph of ``roadstream replay``) names its
outputs relative to its own folder, as the repository's graphs do (``../out/demo.mcap`` is
``<repo>/out/demo.mcap``). Installed, that folder is inside site-packages, so :func:`rebase_outputs`
takes such paths relative to the current directory instead: ``out/demo.mcap`` there, the same place
as in a checkout run from the repository root.
"""

from __future__ import annotations

from dataclasses import replace
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["config_dir", "packaged_graph", "packaged_graphs", "rebase_outputs"]

_PATH_KEYS = ("path", "file", "dir")


def config_dir() -> Path:
    """The packaged config folder (graphs, vehicle files, the DBC, security examples), resolved."""
    return Path(str(resources.files("roadstream") / "config")).resolve()


def packaged_graphs() -> list[str]:
    """The names of the packaged graphs (``live``, ``replay``, ...)."""
    return sorted(p.stem for p in config_dir().glob("*.yaml") if not p.stem.startswith("vehicle"))


def packaged_graph(name: str | Path) -> Path | None:
    """The packaged graph called ``name`` (``live`` or ``live.yaml``), when ``name`` is not a file of its own."""
    text = str(name)
    if Path(text).exists() or "/" in text or "\\" in text:
        return None
    stem = text[:-5] if text.endswith(".yaml") else text
    if stem not in packaged_graphs():
        return None
    return config_dir() / f"{stem}.yaml"


def _rebase(value: Any, cfg: Path, root: Path, cwd: Path) -> Any:
    if not isinstance(value, str) or not value or Path(value).is_absolute():
        return value
    target = (cfg / value).resolve()
    if target.is_relative_to(cfg):
        return value  # an input next to the graph (vehicle.yaml, a DBC)
    try:
        return str(cwd / target.relative_to(root))
    except ValueError:
        return value


def rebase_outputs(spec: Any, cwd: Path | None = None) -> Any:
    """``spec`` (a packaged graph's GraphSpec) with its relative paths that leave the config folder
    taken from ``cwd`` (default: the current directory) instead of from the package."""
    cfg = config_dir()
    root = cfg.parent
    here = (cwd or Path.cwd()).resolve()
    stages = []
    for s in spec.stages:
        params = {k: (_rebase(v, cfg, root, here) if k.endswith(_PATH_KEYS) else v) for k, v in s.params.items()}
        stages.append(replace(s, params=params) if params != s.params else s)
    return replace(spec, stages=tuple(stages))
