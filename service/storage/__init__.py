"""Service storage: SQLAlchemy tables and engine (``db``, ``models``) and the blob store."""

from service.storage.blobs import BlobStore, TooLarge
from service.storage.db import make_engine, make_sessionmaker, migrate

__all__ = ["BlobStore", "TooLarge", "make_engine", "make_sessionmaker", "migrate"]
