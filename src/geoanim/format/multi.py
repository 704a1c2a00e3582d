"""The multi-animation ``.geoanim`` container (version 2.0): N named animations, each a complete
version-1 or version-3 container (``docs/format-v1.md``, "Version 2.0: several animations").

A file with one animation is written as a single container; this layout is used only for two
or more.  Each entry is checked as a file of its own (magic, version, lengths, CRC, sections)
when it is decoded."""

from __future__ import annotations

import struct
import zlib

from ..errors import FormatError, GeoanimError
from .contents import HEADER_SIZE, MAGIC, MAX_RAW, TRAILER_SIZE

__all__ = ["MULTI_VERSION", "MAX_ANIMATIONS", "is_multi", "pack_multi", "unpack_multi"]

MULTI_VERSION = (2, 0)
MAX_ANIMATIONS = 65535


def is_multi(data: bytes) -> bool:
    """Whether ``data`` is a version-2 (multi-animation) container."""
    return (len(data) >= 12 and data.startswith(MAGIC)
            and struct.unpack_from("<H", data, 8)[0] == MULTI_VERSION[0])


def pack_multi(entries) -> bytes:
    """``entries``: ``[(name, container bytes)]`` (2 or more) -> one version-2 file."""
    if not 2 <= len(entries) <= MAX_ANIMATIONS:
        raise GeoanimError(f"a multi-animation container holds 2 to {MAX_ANIMATIONS} animations")
    body = [struct.pack("<I", len(entries))]
    for name, blob in entries:
        nm = name.encode("utf-8")
        if len(nm) > 0xFFFF:
            raise GeoanimError("animation name longer than 65535 bytes")
        body.append(struct.pack("<H", len(nm)) + nm + struct.pack("<Q", len(blob)) + bytes(blob))
    payload = b"".join(body)
    header = MAGIC + struct.pack("<HHB3xQQ", MULTI_VERSION[0], MULTI_VERSION[1], 0,
                                 len(payload), len(payload))
    out = header + payload
    return out + struct.pack("<I", zlib.crc32(out) & 0xFFFFFFFF)


def unpack_multi(data: bytes, path: str | None = None) -> list:
    """``[(name, container bytes)]`` of a version-2 file; every length is checked before use."""
    try:
        return _unpack(bytes(data))
    except GeoanimError as e:
        raise e.with_path(path) if path else e


def _unpack(data: bytes) -> list:
    if len(data) < HEADER_SIZE + TRAILER_SIZE or not data.startswith(MAGIC):
        raise FormatError("truncated .geoanim container")
    major, minor, method, stored, raw = struct.unpack("<HHB3xQQ", data[8:HEADER_SIZE])
    if (major, minor) != MULTI_VERSION:
        raise FormatError(f"unsupported .geoanim version {major}.{minor}")
    expect = HEADER_SIZE + stored + TRAILER_SIZE
    if expect != len(data):
        raise FormatError(f"truncated .geoanim container: header announces {expect} bytes, "
                          f"the file has {len(data)}" if expect > len(data) else
                          f".geoanim container has {len(data) - expect} bytes after its end")
    if zlib.crc32(data[:-4]) & 0xFFFFFFFF != struct.unpack("<I", data[-4:])[0]:
        raise FormatError("corrupted .geoanim container (checksum mismatch)")
    if method != 0 or raw != stored:
        raise FormatError("a version-2 container is stored uncompressed (its entries are compressed)")
    if raw > MAX_RAW:
        raise FormatError(f"payload of {raw} bytes is larger than the limit")
    p, end = HEADER_SIZE, HEADER_SIZE + stored
    if end - p < 4:
        raise FormatError("version-2 container: animation count truncated")
    n = struct.unpack_from("<I", data, p)[0]
    p += 4
    if not 2 <= n <= MAX_ANIMATIONS:
        raise FormatError(f"version-2 container: {n} animations (2 to {MAX_ANIMATIONS} allowed)")
    out = []
    for i in range(n):
        if end - p < 2:
            raise FormatError(f"animation {i}: name length truncated")
        ln = struct.unpack_from("<H", data, p)[0]
        p += 2
        if end - p < ln + 8:
            raise FormatError(f"animation {i}: name or length truncated")
        try:
            name = data[p:p + ln].decode("utf-8")
        except UnicodeDecodeError:
            raise FormatError(f"animation {i}: name is not UTF-8") from None
        p += ln
        size = struct.unpack_from("<Q", data, p)[0]
        p += 8
        if size > end - p:
            raise FormatError(f"animation {i}: {size} bytes announced, {end - p} left")
        out.append((name, data[p:p + size]))
        p += size
    if p != end:
        raise FormatError(f"version-2 container: {end - p} bytes after the last animation")
    return out
