"""Reading a store over HTTP(S) with bounds: timeouts, bounded retries, same-origin.

fsspec's HTTP filesystem (aiohttp) waits forever on a server that accepts and never
answers, follows redirects to any host, and reads a 5xx or a dropped connection as a
failure of that one request. `http_options` returns storage options whose aiohttp
client

- times out: ``connect`` seconds to connect, ``read`` seconds without a byte while
  waiting for the answer or its body (defaults `DEFAULT_TIMEOUT`: 10 s and 15 s);
- retries a request that failed with a 5xx status, a dropped or refused connection or
  a timeout, ``retries`` times (default 2) after 0.5 s, 1 s, ... (doubling), then
  raises `RemoteError` saying what happened at each try; a request that hangs thus
  fails after at most ``(retries + 1) * read + 1.5`` s, 46.5 s with the defaults;
- refuses any request (a redirect included) to another origin (scheme, host, port)
  than the store's, unless ``redirects="any"``;
- refuses an answer to a byte-range request that is not that range (a server that
  ignores ``Range``, as ``python -m http.server`` does, sends the whole file);
- asks for the bytes as they are (``Accept-Encoding: identity``) and refuses an answer
  sent compressed anyway (``Content-Encoding: gzip``): its length and ranges are not
  the file's.

`e2t.store.Location` uses these options for every HTTP(S) store, so `open_store`,
`e2t info` and `e2t validate` have the same bounds as the training loader.

A ``timeout`` in the caller's ``client_kwargs`` (an ``aiohttp.ClientTimeout``) takes the
place of the default one; a caller's own ``get_client`` is left alone (and none of this
applies). The options pickle (for DataLoader workers).
"""

from __future__ import annotations

import asyncio
import functools
import re
from dataclasses import dataclass
from urllib.parse import urlsplit

from e2t.errors import RemoteError

DEFAULT_TIMEOUT = (10.0, 15.0)
"""Seconds to connect, and without a byte while reading an answer."""
DEFAULT_RETRIES = 2
"""Tries after the first for a 5xx, a dropped connection or a timeout."""
BACKOFF_S = 0.5
"""Wait before the first retry (doubled for each next one)."""


@dataclass(frozen=True)
class HttpPolicy:
    connect: float
    read: float
    retries: int
    backoff: float
    origin: tuple[str, str, int | None] | None  # (scheme, host, port) allowed; None: any

    def worst_case_s(self) -> float:
        """Longest a request to a server that never answers takes to fail."""
        return (self.retries + 1) * self.read + sum(self.backoff * 2**k for k in range(self.retries))


def _origin(url: str) -> tuple[str, str, int | None]:
    u = urlsplit(url)
    port = u.port or {"http": 80, "https": 443}.get(u.scheme)
    return (u.scheme, (u.hostname or "").lower(), port)


def is_http(url: str) -> bool:
    """Whether `url` is an http:// or https:// URL."""
    return str(url).split("://", 1)[0].lower() in ("http", "https")


def http_options(
    url: str,
    storage_options: dict | None = None,
    *,
    timeout: tuple[float, float] | float | None = None,
    retries: int | None = None,
    redirects: str = "same-origin",
) -> dict | None:
    """`storage_options` for reading `url` with the bounds above (unchanged for a URL
    that is not HTTP(S), or when it brings its own ``get_client``)."""
    if not is_http(url):
        return storage_options
    so = dict(storage_options or {})
    if "get_client" in so:
        return so
    if redirects not in ("same-origin", "any"):
        raise ValueError(f"redirects must be 'same-origin' or 'any', got {redirects!r}")
    t = DEFAULT_TIMEOUT if timeout is None else ((float(timeout), float(timeout)) if isinstance(timeout, (int, float)) else tuple(map(float, timeout)))
    if len(t) != 2 or not all(x > 0 for x in t):
        raise ValueError(f"timeout must be seconds > 0, or (connect, read) seconds > 0, got {timeout!r}")
    n = DEFAULT_RETRIES if retries is None else int(retries)
    if n < 0:
        raise ValueError(f"retries must be >= 0, got {retries!r}")
    policy = HttpPolicy(t[0], t[1], n, BACKOFF_S, _origin(url) if redirects == "same-origin" else None)
    so["get_client"] = functools.partial(_client, policy)
    return so


async def _client(policy: HttpPolicy, **kwargs):
    """An aiohttp session with the policy's timeouts and middleware (fsspec calls this
    as ``get_client(loop=..., **client_kwargs)``)."""
    import aiohttp

    timeout = kwargs.pop("timeout", None) or aiohttp.ClientTimeout(total=None, connect=policy.connect, sock_connect=policy.connect, sock_read=policy.read)
    mw = tuple(kwargs.pop("middlewares", ())) + (functools.partial(_middleware, policy),)
    headers = {"Accept-Encoding": "identity", **dict(kwargs.pop("headers", None) or {})}  # a file's bytes, not a compressed answer's
    return aiohttp.ClientSession(timeout=timeout, middlewares=mw, headers=headers, auto_decompress=False, **kwargs)


_RANGE = re.compile(r"bytes=(\d*)-(\d*)$")


def _range_length(header: str | None) -> int | None:
    """Bytes asked for by a single ``Range`` header (None: not a plain single range)."""
    m = _RANGE.match(header or "")
    if not m:
        return None
    a, b = m.groups()
    if a and b:
        return int(b) - int(a) + 1
    if b and not a:
        return int(b)  # suffix: the last b bytes (or the whole file if shorter)
    return None


async def _middleware(policy: HttpPolicy, req, handler):
    import aiohttp

    if policy.origin is not None and _origin(str(req.url)) != policy.origin:
        o = policy.origin
        raise RemoteError(f"{req.url}: refused: another origin than the store's ({o[0]}://{o[1]}:{o[2]}), reached by a redirect; pass redirects='any' to allow it")
    tries = []
    for attempt in range(policy.retries + 1):
        if attempt:
            await asyncio.sleep(policy.backoff * 2 ** (attempt - 1))
        try:
            resp = await handler(req)
        except (aiohttp.ClientConnectionError, asyncio.TimeoutError) as e:  # refused, dropped, timed out
            tries.append(f"{type(e).__name__}{': ' + str(e) if str(e) else ''}")
            continue
        if resp.status >= 500:
            tries.append(f"HTTP {resp.status} {resp.reason or ''}".strip())
            resp.release()
            continue
        if 200 <= resp.status < 300:
            enc = resp.headers.get("Content-Encoding", "identity").strip().lower()
            if enc not in ("", "identity"):
                resp.release()
                raise RemoteError(
                    f"{req.url}: the server sent the answer encoded (Content-Encoding: {enc}) though asked for the bytes as they are "
                    "(Accept-Encoding: identity); its sizes and byte ranges are not the file's: serve the store without compression"
                )
            try:
                body = await resp.read()  # kept by the response: fsspec's read() returns it
            except (aiohttp.ClientPayloadError, aiohttp.ClientConnectionError, asyncio.TimeoutError) as e:
                tries.append(f"{type(e).__name__} reading the body")
                resp.release()
                continue
            want = _range_length(req.headers.get("Range"))
            if want is not None and len(body) != want and not (resp.status == 206 and len(body) < want):
                raise RemoteError(
                    f"{req.url}: the server ignores Range requests (asked for {want} bytes with "
                    f"'Range: {req.headers.get('Range')}', got HTTP {resp.status} with {len(body)} bytes); "
                    "serve the store with a server that honours byte ranges (nginx, any object store)"
                )
        return resp
    raise RemoteError(f"{req.method} {req.url}: failed {len(tries)} times ({'; '.join(tries)}); timeouts {policy.connect:g} s connect, {policy.read:g} s read, {policy.retries} retries")


__all__ = ["DEFAULT_RETRIES", "DEFAULT_TIMEOUT", "HttpPolicy", "RemoteError", "http_options", "is_http"]
