"""The Content-Security-Policy of the proxied viewer's page: scripts only viser's own bundle, by hash.

viser (1.1) ships its client as one HTML file: a small inline loader script whose ``data-p`` attribute
holds the bundle (the CSS, then the JS) zstd-compressed and base-88-encoded. The loader instantiates a
zstd decoder (WebAssembly), decompresses the bundle and inserts the JS as an inline ``<script
type="module">``. Nothing is loaded from a URL, so ``script-src 'self'`` would allow nothing of it and
``'unsafe-inline'`` would allow everything an attacker manages to inject. The policy names instead the
SHA-256 of each script the page really runs — the loader as served and the bundle as the loader will
insert it (decompressed here, exactly as the browser will) — and ``'wasm-unsafe-eval'`` for the
decoder. No ``'unsafe-inline'``, no ``'unsafe-eval'``: an injected ``<script>``, an ``onerror=``
attribute, a ``javascript:`` URL or an ``<iframe srcdoc>`` (which inherits the policy) runs nothing.

The rest: the websocket back to the service (``connect-src 'self'``); viser's client worker, which
Vite inlines as a ``blob:`` URL (``worker-src blob:``); the inline styles of the bundle and of Mantine
(``style-src 'unsafe-inline'``: styles do not run code); images and fonts from the page itself or
``data:``/``blob:``; nothing framed, no form posted anywhere, no ``<base>``.

A page this module cannot take apart (a viser upgrade that changed the format) gets the hashes of the
scripts it can see and no more: the viewer then shows nothing instead of running unlisted code, and
``tests/backend/test_viewer_hardening.py`` fails on the upgrade.
"""

from __future__ import annotations

import base64
import hashlib
import logging
import re
import threading
from collections import OrderedDict

log = logging.getLogger("casog.viewer.csp")

B88_ALPHABET = "".join(ch for ch in map(chr, range(0x21, 0x7F)) if ch not in "\"&<>'`")
"""The loader's base-88 alphabet (vite-plugin-compress-html in viser's client)."""
MAX_BUNDLE_BYTES = 64 * 1024 * 1024
"""The decompressed bundle is refused past this (viser 1.1's is about 3 MB)."""

POLICY = ("default-src 'none'; script-src {scripts} 'wasm-unsafe-eval'; worker-src blob:; connect-src 'self' data:; "
          "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
          "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
"""The page's policy; ``{scripts}``: the hash sources of its scripts."""
OTHER = "default-src 'none'; object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
"""Everything else under ``/viewer/`` (errors, redirects, anything viser serves besides its page): no
script at all."""

_SCRIPT = re.compile(r"<script\b([^>]*)>(.*?)</script\s*>", re.S | re.I)
_ATTR = re.compile(r"""([\w:-]+)\s*=\s*"([^"]*)\"""")


def _hash_source(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode("utf-8")).digest()).decode() + "'"


def from_base88(text: str) -> bytes:
    """The loader's decoding: 5 characters → 4 bytes big-endian; a final group of k characters → k-1 bytes."""
    import numpy as np

    lut = np.full(128, -1, dtype=np.int64)
    lut[np.frombuffer(B88_ALPHABET.encode(), dtype=np.uint8)] = np.arange(88)
    raw = np.frombuffer(text.encode("ascii"), dtype=np.uint8)
    if raw.size and (raw.max() >= 128 or (lut[raw] < 0).any()):
        raise ValueError("not base-88")
    digits = lut[raw]
    n, r = divmod(len(digits), 5)
    groups = digits[: n * 5].reshape(n, 5)
    v = np.zeros(n, dtype=np.uint64)
    for k in range(5):
        v = v * np.uint64(88) + groups[:, k].astype(np.uint64)
    out = (v & np.uint64(0xFFFFFFFF)).astype(">u4").tobytes()
    if r:
        tail = 0
        for d in digits[n * 5:]:
            tail = tail * 88 + int(d)
        out += (tail % (1 << (8 * (r - 1)))).to_bytes(r - 1, "big") if r > 1 else b""
    return out


def _bundle_script(attrs: dict[str, str]) -> str | None:
    """The JS the loader will insert, as the browser's ``TextDecoder`` makes it; None without a bundle."""
    import zstandard

    if "data-p" not in attrs:
        return None
    ss, cs = int(attrs.get("data-ss", "0")), int(attrs.get("data-cs", "0"))
    if cs <= 0:
        return None
    if ss < 0 or ss + cs > MAX_BUNDLE_BYTES:
        raise ValueError(f"a bundle of {ss + cs} bytes")
    payload = zstandard.ZstdDecompressor().decompress(from_base88(attrs["data-p"]), max_output_size=ss + cs)
    code = payload[ss: ss + cs].decode("utf-8", errors="replace")
    return code[1:] if code.startswith("\ufeff") else code  # TextDecoder drops a byte-order mark


def script_hashes(html: str) -> list[str]:
    """The hash sources of every script the page runs: each inline script as written, and the bundle
    each loader inserts. A loader whose bundle cannot be decoded contributes its own hash only."""
    hashes: list[str] = []
    for m in _SCRIPT.finditer(html):
        attrs = {k.lower(): v for k, v in _ATTR.findall(m.group(1))}
        if "src" in attrs:
            continue  # viser loads none; a policy without 'self' keeps one from running
        hashes.append(_hash_source(m.group(2)))
        try:
            code = _bundle_script(attrs)
        except Exception:  # noqa: BLE001 - the policy then allows less, never more
            log.error("the replay viewer's page has a script bundle this service cannot decode: its code "
                      "will not run (a viser upgrade? see backend/viewer/csp.py)", exc_info=True)
            continue
        if code is not None:
            hashes.append(_hash_source(code))
    return list(dict.fromkeys(hashes))


def page_policy(html: str) -> str:
    """The policy for this page (``script-src 'none'`` when it has no script)."""
    hashes = script_hashes(html)
    return POLICY.format(scripts=" ".join(hashes) if hashes else "'none'")


_cache: OrderedDict[bytes, str] = OrderedDict()
_cache_lock = threading.Lock()


def policy_for_body(body: bytes, encoding: str | None) -> str:
    """:func:`page_policy` of a page as the upstream sent it (``encoding``: its Content-Encoding), kept
    for the last few distinct pages (the page is the same for every tab: it is decoded once)."""
    import gzip

    digest = hashlib.sha256(body).digest()
    with _cache_lock:
        if digest in _cache:
            _cache.move_to_end(digest)
            return _cache[digest]
    try:
        raw = gzip.decompress(body) if (encoding or "").lower() == "gzip" else body
        policy = page_policy(raw.decode("utf-8", errors="replace"))
    except (OSError, EOFError, ValueError):
        log.error("the replay viewer's page could not be read for its policy: no script allowed", exc_info=True)
        policy = POLICY.format(scripts="'none'")
    with _cache_lock:
        _cache[digest] = policy
        while len(_cache) > 4:
            _cache.popitem(last=False)
    return policy
