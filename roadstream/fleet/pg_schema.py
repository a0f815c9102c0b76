"""The PostgreSQL map store's database layout: its URL, schema version, tables and statements.

:func:`parse_pg_url` reads a ``postgresql://`` URL (``?schema=NAME`` picks the PostgreSQL schema);
:data:`DDL` creates the tables (text columns ``COLLATE "C"``: byte order, as SQLite's); the ``SQL_*``
statements are the store's writes and locks; a lock unit is :data:`GRID_UNIT` x :data:`GRID_UNIT` cells
of the aggregator's spatial hash. :mod:`roadstream.fleet.store_pg` is the store itself.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from roadstream.core.errors import ConfigError

from .rows import CELL_COLS, CONTRIB_COLS, PASS_COLS
from .store import mask_url

__all__ = ["DDL", "DEFAULT_SCHEMA", "GRID_UNIT", "MAX_URL_CHARS", "PG_SCHEMA_VERSION", "SQL_CELL_UPSERT",
           "SQL_CONTRIB_UPSERT", "SQL_LOCK_UNITS", "SQL_NEXT_GEN", "SQL_PASS_INSERT", "parse_pg_url", "storable"]

PG_SCHEMA_VERSION = 1
DEFAULT_SCHEMA = "roadstream"
GRID_UNIT = 4  # a lock unit is GRID_UNIT x GRID_UNIT cells of the aggregator's spatial hash
MAX_URL_CHARS = 4096
_SCHEMA_RE = re.compile(r"[a-z_][a-z0-9_]{0,62}")

DDL = """
CREATE TABLE IF NOT EXISTS meta (name TEXT COLLATE "C" PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cells (
    key TEXT COLLATE "C" PRIMARY KEY, start_lat DOUBLE PRECISION NOT NULL,
    start_lon DOUBLE PRECISION NOT NULL, end_lat DOUBLE PRECISION NOT NULL, end_lon DOUBLE PRECISION NOT NULL,
    heading DOUBLE PRECISION NOT NULL, length_m DOUBLE PRECISION NOT NULL, passes INTEGER NOT NULL,
    sw DOUBLE PRECISION, swx DOUBLE PRECISION, swxx DOUBLE PRECISION, votes TEXT, sc DOUBLE PRECISION,
    sclg DOUBLE PRECISION, first_ns BIGINT, last_ns BIGINT, vehicles TEXT, trimmed INTEGER NOT NULL DEFAULT 0,
    mid_lat DOUBLE PRECISION, mid_lon DOUBLE PRECISION, grid_row BIGINT NOT NULL, grid_col BIGINT NOT NULL,
    gen BIGINT NOT NULL);
CREATE INDEX IF NOT EXISTS cells_grid ON cells (grid_row, grid_col);
CREATE INDEX IF NOT EXISTS cells_mid ON cells (mid_lat, mid_lon);
CREATE INDEX IF NOT EXISTS cells_gen ON cells (gen);
CREATE TABLE IF NOT EXISTS contrib (
    key TEXT COLLATE "C" NOT NULL REFERENCES cells (key), vehicle TEXT COLLATE "C" NOT NULL, win BIGINT,
    n INTEGER, m INTEGER, passes INTEGER, cur TEXT, hist TEXT, first_ns BIGINT, last_ns BIGINT,
    gen BIGINT NOT NULL, PRIMARY KEY (key, vehicle));
CREATE INDEX IF NOT EXISTS contrib_gen ON contrib (gen);
CREATE TABLE IF NOT EXISTS passes (
    vehicle TEXT COLLATE "C" NOT NULL, digest TEXT COLLATE "C" NOT NULL, t_ns BIGINT NOT NULL,
    start_distance DOUBLE PRECISION, key TEXT COLLATE "C" NOT NULL REFERENCES cells (key),
    iri DOUBLE PRECISION, weight DOUBLE PRECISION, road_class TEXT COLLATE "C", confidence DOUBLE PRECISION,
    iri_sigma DOUBLE PRECISION, gq_n0 DOUBLE PRECISION, factor DOUBLE PRECISION DEFAULT 1.0,
    gen BIGINT NOT NULL, PRIMARY KEY (vehicle, digest));
CREATE INDEX IF NOT EXISTS passes_key ON passes (key);
CREATE INDEX IF NOT EXISTS passes_gen ON passes (gen);
CREATE TABLE IF NOT EXISTS calibration (
    vehicle TEXT COLLATE "C" PRIMARY KEY, factor DOUBLE PRECISION, sigma DOUBLE PRECISION, passes INTEGER,
    method TEXT, spread DOUBLE PRECISION, updated_ns BIGINT);
CREATE TABLE IF NOT EXISTS reference (key TEXT COLLATE "C" PRIMARY KEY, iri DOUBLE PRECISION, source TEXT);
"""

CELL_WRITE = (*CELL_COLS, "mid_lat", "mid_lon", "grid_row", "grid_col", "gen")
CONTRIB_WRITE = ("key", "vehicle", *CONTRIB_COLS, "gen")


def _upsert(table: str, cols: Sequence[str], conflict: Sequence[str]) -> str:
    sets = ", ".join(f"{c} = EXCLUDED.{c}" for c in cols if c not in conflict)
    return (f"INSERT INTO {table} ({', '.join(cols)}) VALUES ({', '.join(['%s'] * len(cols))}) "
            f"ON CONFLICT ({', '.join(conflict)}) DO UPDATE SET {sets}")


SQL_CELL_UPSERT = _upsert("cells", CELL_WRITE, ("key",))
SQL_CONTRIB_UPSERT = _upsert("contrib", CONTRIB_WRITE, ("key", "vehicle"))
SQL_PASS_INSERT = (f"INSERT INTO passes ({', '.join(PASS_COLS)}, gen) "
                    f"VALUES ({', '.join(['%s'] * (len(PASS_COLS) + 1))})")
SQL_NEXT_GEN = ("UPDATE meta SET value = (value::bigint + 1)::text WHERE name = 'generation' "
                 "RETURNING value::bigint")
SQL_LOCK_UNITS = ("SELECT pg_advisory_xact_lock(k) FROM (SELECT k, i FROM unnest(%s::bigint[]) "
                   "WITH ORDINALITY AS t(k, i) ORDER BY i) AS s")


# ---- the URL -------------------------------------------------------------------------------------
def parse_pg_url(url: str, schema: str | None = None) -> tuple[str, str, str, list[str]]:
    """(libpq URL without ``schema``, schema, masked URL, secrets to scrub from messages); ConfigError if bad.

    >>> parse_pg_url("postgresql://map:pw@127.0.0.1:5432/fleet?schema=north")[1:3]
    ('north', 'postgresql://map:***@127.0.0.1:5432/fleet?schema=north')
    """
    if not isinstance(url, str) or len(url) > MAX_URL_CHARS:
        raise ConfigError(f"map store URL must be a string of at most {MAX_URL_CHARS} characters")
    masked = mask_url(url)
    try:
        parts = urlsplit(url)
        query = parse_qsl(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError as exc:
        raise ConfigError(f"map store {masked!r}: not a URL: {exc}") from None
    if parts.scheme.lower() not in ("postgresql", "postgres"):
        raise ConfigError(f"map store {masked!r}: expected a postgresql:// URL")
    secrets = [v for k, v in query if k == "password" and v]
    if parts.password:
        secrets.append(parts.password)
    in_url = [v for k, v in query if k == "schema"]
    if len(in_url) > 1:
        raise ConfigError(f"map store {masked!r}: parameter 'schema' given {len(in_url)} times")
    name = schema if schema is not None else (in_url[0] if in_url else DEFAULT_SCHEMA)
    if not isinstance(name, str) or not _SCHEMA_RE.fullmatch(name):
        raise ConfigError(f"map store {masked!r}: schema {str(name)[:80]!r} is not a lower-case identifier "
                          "(letters, digits, _; at most 63)")
    rest = urlencode([(k, v) for k, v in query if k != "schema"])
    return urlunsplit((parts.scheme, parts.netloc, parts.path, rest, "")), name, masked, secrets


def storable(text: str) -> bool:
    """Whether PostgreSQL can store the string as UTF-8 text (no NUL, no unpaired surrogate)."""
    if "\x00" in text:
        return False
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True
