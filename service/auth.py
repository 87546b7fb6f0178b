"""Bearer API keys with roles ``admin``, ``engineer``, ``controller`` and ``cell``
(docs/design.md §7).

Keys are random tokens (``lfd_<43 url-safe chars>``); the database holds only their sha256.
A request names its key in ``Authorization: Bearer <key>``. Roles:

- ``admin``: everything;
- ``engineer``: datasets, models, reports, calibrations (and sessions);
- ``controller``: sessions only (and reading calibrations);
- ``cell``: what a cell bridge's ``--service`` mode calls, nothing else: a model's status,
  artifact and feedforward (``GET /v1/models/{id}``, ``…/artifact``, ``…/feedforward``)
  and uploading pass logs (``POST /v1/datasets`` of kind ``pass-log`` only). A bridge
  opens no correction sessions: those are the ``controller``'s.

Known keys are cached in memory by hash (a key created by ``lfd-deburr keys create`` while
the server runs is found in the database on first use), so the per-cycle path never
touches the database. Revoked keys are a set of hashes in memory too: a key revoked through
this server (``DELETE /v1/keys/{id}``) is refused at once, on every route and on open
WebSocket streams; one revoked by ``lfd-deburr keys revoke`` (another process, writing the
database) once :meth:`KeyRing.refresh_revoked` runs (every ``key_refresh_s``, 1 s by
default). ``last_used`` is written at most once a minute per key.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from service.problems import Problem
from service.storage.models import ApiKey

__all__ = [
    "ROLES",
    "Principal",
    "KeyRing",
    "hash_key",
    "new_key",
    "create_key",
    "revoke_key",
    "require",
    "bootstrap_admin",
    "LAST_USED_EVERY_S",
]

ROLES = ("admin", "engineer", "controller", "cell")
#: the dataset kinds a ``cell`` key may upload (a bridge's pass logs)
CELL_UPLOAD_KINDS = ("pass-log",)
#: ``api_keys.last_used`` is written at most this often per key (s)
LAST_USED_EVERY_S = 60.0


def hash_key(key: str) -> str:
    """sha256 (hex) of a key's UTF-8 text: what the database stores."""
    return hashlib.sha256(key.encode("utf-8", "surrogatepass")).hexdigest()


def new_key() -> str:
    """A fresh random key (256 bits)."""
    return "lfd_" + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's id, its hash and role."""

    key_id: str
    key_hash: str
    role: str


def create_key(
    db: Session, role: str, name: str = "", key: str | None = None
) -> tuple[str, ApiKey]:
    """Store a new key (hashed) and return (the key text, its row).

    Parameters
    ----------
    db : Session
        Open database session; committed here.
    role : str
        ``admin``, ``engineer``, ``controller`` or ``cell``.
    name : str
        A label for people.
    key : str, optional
        Use this key text (e.g. ``LFD_ADMIN_KEY``) instead of a random one.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    from sqlalchemy.exc import IntegrityError

    key = key or new_key()
    digest = hash_key(key)
    row = db.scalar(select(ApiKey).where(ApiKey.key_hash == digest))
    if row is None:
        row = ApiKey(id="key_" + secrets.token_hex(8), key_hash=digest, role=role, name=name)
        db.add(row)
        try:
            db.commit()
        except IntegrityError:
            # another process stored the same key meanwhile (instances starting together
            # with one LFD_ADMIN_KEY): theirs is the row, and the key is registered
            db.rollback()
            row = db.scalar(select(ApiKey).where(ApiKey.key_hash == digest))
            if row is None:  # not our key's unique constraint: a real error
                raise
    return key, row


def revoke_key(db: Session, key_id: str) -> ApiKey | None:
    """Mark key ``key_id`` revoked (idempotent); its row, or None if there is no such key.

    Parameters
    ----------
    db : Session
        Open database session; committed here.
    key_id : str
        The key's id (``key_...``), as ``lfd-deburr keys list`` shows it.
    """
    row = db.get(ApiKey, key_id)
    if row is None:
        return None
    if not row.revoked:
        row.revoked = True
        db.commit()
    return row


def bootstrap_admin(db_factory: sessionmaker, admin_key: str | None, key_file: Path) -> Path | None:
    """Make sure an admin key exists.

    With ``admin_key`` (``LFD_ADMIN_KEY``) that key is registered as an admin key. Without
    it, and when the database holds no admin key yet, a random one is created and written
    to ``key_file`` with mode 0600; its path is returned (``serve`` prints it).
    """
    with db_factory() as db:
        if admin_key:
            create_key(db, "admin", "LFD_ADMIN_KEY", key=admin_key)
            return None
        if db.scalar(select(ApiKey).where(ApiKey.role == "admin", ApiKey.revoked.is_(False))):
            return key_file if key_file.is_file() else None
        key, _ = create_key(db, "admin", "bootstrap")
    key_file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(key + "\n")
    os.chmod(key_file, 0o600)
    return key_file


class KeyRing:
    """Key hash → :class:`Principal`, cached; misses are looked up in the database.

    :attr:`revoked` holds the hashes of revoked keys: checking it is a set lookup, cheap
    enough for the per-message path of a stream.
    """

    def __init__(self, db_factory: sessionmaker):
        self._db_factory = db_factory
        self._cache: dict[str, Principal] = {}
        self._lock = threading.Lock()
        #: hashes of keys revoked (as far as this process knows)
        self.revoked: set[str] = set()
        self._touched: dict[str, float] = {}  # key id -> monotonic s of the last write

    def lookup_hash(self, digest: str) -> Principal | None:
        """The principal for a key hash, or None if unknown or revoked."""
        if digest in self.revoked:
            return None
        hit = self._cache.get(digest)
        if hit is not None:
            self._touch(hit.key_id)
            return hit
        with self._db_factory() as db:
            row = db.scalar(select(ApiKey).where(ApiKey.key_hash == digest))
        if row is None:
            return None
        if row.revoked:
            with self._lock:
                self.revoked.add(digest)
            return None
        principal = Principal(row.id, digest, row.role)
        with self._lock:
            self._cache[digest] = principal
        self._touch(row.id)
        return principal

    def lookup(self, key: str) -> Principal | None:
        """The principal for a key's text."""
        return self.lookup_hash(hash_key(key))

    def _touch(self, key_id: str) -> None:
        """Write ``last_used`` if this key's last write is over a minute old."""
        now = time.monotonic()
        with self._lock:
            last = self._touched.get(key_id)
            if last is not None and now - last < LAST_USED_EVERY_S:
                return
            self._touched[key_id] = now
        from service.storage.models import utcnow

        try:
            with self._db_factory() as db:
                db.execute(update(ApiKey).where(ApiKey.id == key_id).values(last_used=utcnow()))
                db.commit()
        except Exception:  # bookkeeping only: never fail a request for it
            with self._lock:
                self._touched.pop(key_id, None)

    def revoke(self, key_id: str) -> ApiKey | None:
        """Revoke key ``key_id`` in the database and here (refused from now on); its row."""
        with self._db_factory() as db:
            row = revoke_key(db, key_id)
        if row is not None:
            self._forget(row.key_hash)
        return row

    def _forget(self, digest: str) -> None:
        with self._lock:
            self.revoked.add(digest)
            self._cache.pop(digest, None)

    def refresh_revoked(self) -> set[str]:
        """Read the revoked keys from the database (another process, e.g. ``lfd-deburr keys
        revoke``, may have revoked some); returns the hashes newly revoked."""
        with self._db_factory() as db:
            hashes = set(db.scalars(select(ApiKey.key_hash).where(ApiKey.revoked.is_(True))))
        new = hashes - self.revoked
        for digest in new:
            self._forget(digest)
        return new


def bearer_key(header: str | None) -> str | None:
    """The key in an ``Authorization: Bearer <key>`` header value, or None."""
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="lfd-deburr"'}


def authenticate(request: Request) -> Principal:
    """The caller of ``request``; 401 problem when the key is missing or unknown."""
    key = bearer_key(request.headers.get("authorization"))
    if key is None:
        raise Problem(
            401, "missing 'Authorization: Bearer <key>' header", "Authorization", headers=_CHALLENGE
        )
    principal = request.app.state.keys.lookup(key)
    if principal is None:
        raise Problem(401, "unknown or revoked API key", "Authorization", headers=_CHALLENGE)
    return principal


def require(*roles: str):
    """A FastAPI dependency admitting callers with one of ``roles`` (admin always).

    Examples
    --------
    >>> @router.get("/v1/datasets")                                    # doctest: +SKIP
    ... def list_datasets(who: Principal = Depends(require("engineer"))): ...
    """
    allowed = frozenset(roles) | {"admin"}

    def dependency(request: Request) -> Principal:
        principal = authenticate(request)
        if principal.role not in allowed:
            raise Problem(
                403,
                f"a {principal.role!r} key may not do this; needs one of {sorted(allowed)}",
                "Authorization",
            )
        return principal

    return dependency
