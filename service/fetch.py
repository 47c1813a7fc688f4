"""Server-side image URL fetching, off by default (``allow_image_urls``; DESIGN section 4, SSRF).

When it is on, a URL is fetched only from a public address:

1. the host is resolved here (``getaddrinfo``: ``localhost``, ``127.1``, ``2130706433``, ``[::1]``
   all resolve to loopback) and *every* address must be public: loopback, private, link-local,
   multicast, reserved, unspecified and shared ranges are refused, IPv4 and IPv6, including
   IPv4-mapped (``::ffff:127.0.0.1``), 6to4 and NAT64 forms of them;
2. the connection goes to the address that was checked (the Host header and TLS SNI carry the
   name), so a DNS answer cannot change between the check and the connect;
3. one deadline covers resolve, connect, headers and every byte of the body (a server that
   trickles bytes cannot hold a request past it); no redirects; a byte cap;
4. every failure is the same 400, so the errors cannot map which local ports are open.
"""

from __future__ import annotations

import asyncio
import ipaddress
import socket
from collections.abc import Callable
from urllib.parse import urlsplit, urlunsplit

import httpx

from service.errors import ProblemError

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
FETCH_FAILED = "could not fetch the image URL"
_NAT64 = ipaddress.ip_network("64:ff9b::/96")


def public_address(address: IPAddress) -> bool:
    """True only for a globally routable unicast address (mapped / embedded IPv4 unwrapped)."""
    if isinstance(address, ipaddress.IPv6Address):
        if address.ipv4_mapped is not None:  # the socket connects to the IPv4 address
            return public_address(address.ipv4_mapped)
        embedded = address.sixtofour
        if embedded is None and address in _NAT64:
            embedded = ipaddress.IPv4Address(int(address) & 0xFFFFFFFF)
        if embedded is not None and not public_address(embedded):
            return False
    return address.is_global and not (
        address.is_multicast or address.is_reserved or address.is_unspecified
    )


def _failed() -> ProblemError:
    return ProblemError(400, detail=FETCH_FAILED)


async def _resolve(host: str, port: int) -> list[IPAddress]:
    loop = asyncio.get_running_loop()
    infos = await loop.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return [ipaddress.ip_address(info[4][0].split("%")[0]) for info in infos]


async def fetch_image(
    url: str,
    *,
    max_bytes: int,
    timeout_s: float,
    allowed: Callable[[IPAddress], bool] = public_address,
) -> bytes:
    """The body of ``GET url``; 400 ``FETCH_FAILED`` for anything but a 200 from an allowed
    address within ``timeout_s`` in all, 413 past ``max_bytes``."""
    try:
        async with asyncio.timeout(timeout_s):
            return await _fetch(url, max_bytes, allowed)
    except (TimeoutError, OSError, ValueError, httpx.HTTPError, UnicodeError):
        raise _failed() from None


async def _fetch(url: str, max_bytes: int, allowed: Callable[[IPAddress], bool]) -> bytes:
    parts = urlsplit(url)
    host = parts.hostname
    if parts.scheme not in ("http", "https") or not host or parts.username or parts.password:
        raise _failed()
    port = parts.port or (443 if parts.scheme == "https" else 80)
    addresses = await _resolve(host, port)
    if not addresses or not all(allowed(address) for address in addresses):
        raise _failed()
    address = addresses[0]
    literal = f"[{address}]" if address.version == 6 else str(address)
    pinned = urlunsplit((parts.scheme, f"{literal}:{port}", parts.path or "/", parts.query, ""))
    host_header = host if parts.port is None else f"{host}:{parts.port}"
    async with (
        httpx.AsyncClient(follow_redirects=False, trust_env=False) as client,
        client.stream(
            "GET", pinned, headers={"Host": host_header}, extensions={"sni_hostname": host}
        ) as response,
    ):
        if response.status_code != 200:
            raise _failed()
        chunks, size = [], 0
        async for chunk in response.aiter_bytes():
            size += len(chunk)
            if size > max_bytes:
                raise ProblemError(413, detail=f"the image at the URL is over {max_bytes} bytes")
            chunks.append(chunk)
        return b"".join(chunks)
