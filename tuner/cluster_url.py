"""Dask scheduler addresses (``cluster``, ``run --cluster``): parsed, and
for a cluster reached, before a run writes anything.

A Dask ``Client`` finds a refused or unknown address only after its connect
timeout, and a run would meet it after creating the study and evaluating its
start; one TCP connect here refuses it in a second, with nothing written.
The standard library only, so that reading a study file needs no ``distributed``.
"""

from __future__ import annotations

import socket
from urllib.parse import urlsplit

__all__ = ["CONNECT_TIMEOUT_S", "SCHEMES", "cluster_problem", "unreachable"]

#: The address schemes of Dask's communication layer.
SCHEMES = ("tcp", "tls", "inproc", "ucx")
#: How long :func:`unreachable` waits for the scheduler to accept (seconds):
#: a scheduler on a network answers in milliseconds, a silent host never.
CONNECT_TIMEOUT_S = 5.0


def _host_port(address: str) -> tuple[str, int]:
    """Host and port of ``scheme://host:port`` (ValueError: the reason, one phrase)."""
    rest = address.partition("://")[2]
    if any(c in "/?#@" or c.isspace() or not c.isprintable() for c in rest):
        raise ValueError("only scheme://host:port is an address")
    parts = urlsplit(address)
    try:
        port = parts.port
    except ValueError:   # not a number, or out of 0..65535
        raise ValueError("the port must be a number from 1 to 65535") from None
    if not parts.hostname:
        raise ValueError("no host")
    if port is None or not 1 <= port <= 65535:
        raise ValueError("the port must be a number from 1 to 65535")
    try:   # as the connect will encode it (an empty or 64-character label fails)
        parts.hostname.encode("idna")
    except UnicodeError:
        raise ValueError("the host is not a valid name") from None
    return parts.hostname, port


def cluster_problem(address: object) -> str | None:
    """Why ``address`` is not a Dask scheduler address, one phrase; None if it is.

    ``tcp``, ``tls`` and ``ucx`` addresses are ``scheme://host:port`` with a
    port from 1 to 65535; ``inproc://`` names a scheduler in this process.
    """
    if not isinstance(address, str):
        return f"must be a text address such as tcp://HOST:8786, got {type(address).__name__}"
    shown = repr(address if len(address) <= 80 else address[:77] + "...")
    scheme, found, rest = address.partition("://")
    if not found or scheme not in SCHEMES:
        return (f"{shown} is not a Dask scheduler address: use "
                f"{'/'.join(SCHEMES)}://HOST:PORT, e.g. tcp://HOST:8786")
    if scheme == "inproc":
        return None if rest.strip() else f"{shown}: no address after inproc://"
    try:
        _host_port(address)
    except ValueError as exc:
        return f"{shown}: {exc} (e.g. tcp://HOST:8786)"
    return None


def unreachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> str | None:
    """Why nothing accepts a connection at the valid ``address``; None if
    something does (or it cannot be tried: ``inproc`` is in-process, ``ucx``
    connects through its own transports)."""
    scheme = address.partition("://")[0]
    if scheme not in ("tcp", "tls"):
        return None
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except socket.timeout:
        return f"no answer within {timeout:g} s"
    except OSError as exc:   # refused, unknown host, no route
        return exc.strerror or str(exc) or type(exc).__name__
