"""``scheme://HOST[:PORT]`` endpoints of the plant-floor faces (``--mqtt``, ``--opcua``):
one parser, so both refuse the same mistakes with the same words."""

from __future__ import annotations

from urllib.parse import urlsplit

__all__ = ["parse_endpoint"]


def parse_endpoint(
    url: str, name: str, ports: dict[str, int], usage: str, credentials: str
) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of ``url``.

    Parameters
    ----------
    url : str
        ``scheme://HOST[:PORT]``, nothing else (no credentials, path or query).
    name : str
        The option or variable the URL came from (named in every error).
    ports : dict
        Scheme -> default port; the schemes accepted.
    usage : str
        How a right URL looks (``"mqtt://HOST:PORT"``), said when it has a path or query.
    credentials : str
        What to say when the URL carries a user or password (where they go instead).

    Raises
    ------
    ValueError
        Naming ``name`` and what is wrong.
    """
    parts = urlsplit(url)
    if parts.scheme not in ports:
        shown = " or ".join(f"{s}://HOST:PORT" for s in ports)
        raise ValueError(f"{name}: {url!r} is not an {shown} URL")
    if parts.username is not None or parts.password is not None:
        raise ValueError(f"{name}: {credentials}")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"{name}: {url!r} has a path or query; give {usage} only")
    if not parts.hostname:
        raise ValueError(f"{name}: {url!r} names no host")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"{name}: {url!r} has a port that is not 1 .. 65535") from None
    if port == 0:
        raise ValueError(f"{name}: {url!r} has port 0")
    return parts.scheme, parts.hostname, port or ports[parts.scheme]
