"""Deterministic seeds derived from the global seed and a key, independent of run order."""

from __future__ import annotations

import hashlib


def derive_seed(seed: int, *keys: str) -> int:
    """A 63-bit integer seed from ``seed`` and string keys (processor name, prim path...)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(str(int(seed)).encode())
    for key in keys:
        h.update(b"\0" + str(key).encode())
    return int.from_bytes(h.digest(), "little") >> 1
