"""JSON text as the readers and the server read it: one rule for a leading byte-order mark.

RFC 8259 (8.1) lets a JSON parser ignore a leading UTF-8 byte-order mark, which some Windows tools (Notepad,
PowerShell's ``Out-File``) write before JSON text; Python's and orjson's parsers refuse it. Every JSON file a reader
reads (an AV2 map, a generated dataset's ``generator.json``) and every JSON text the server reads from a request
goes through :func:`without_bom` first.
"""

from __future__ import annotations

#: UTF-8's byte-order mark, which some Windows tools write before JSON text.
UTF8_BOM = b"\xef\xbb\xbf"


def without_bom(raw: bytes | str) -> bytes | str:
    """JSON text without one leading UTF-8 byte-order mark: RFC 8259 (8.1) lets a parser ignore one, and the readers
    and the server do wherever they read JSON (an AV2 map file, ``generator.json``, a request's JSON body, the AV2
    route's map file and its ``ego_plan`` field); pydantic's, orjson's and json's parsers refused it ("Invalid
    JSON", "Unexpected UTF-8 BOM").

    Parameters
    ----------
    raw : the text as read (bytes), or as decoded (str: the mark is then U+FEFF).

    Returns
    -------
    bytes | str
        ``raw`` without the mark, of the same type; any second mark is kept (and is then invalid JSON).
    """
    mark = UTF8_BOM if isinstance(raw, bytes) else UTF8_BOM.decode()
    return raw[len(mark):] if raw.startswith(mark) else raw


def utf16_or_32(raw: bytes) -> str | None:
    """The UTF-16 or UTF-32 encoding that ``raw`` is JSON text in (``json.detect_encoding``'s name, as av2's
    ``json.load`` detects it), or None: UTF-8, or no JSON text at all (a zero-filled file is not called UTF-32).
    Windows PowerShell 5's ``Out-File`` and ``>`` write UTF-16; JSON is UTF-8 (RFC 8259 8.1), so a reader can
    say so instead of "truncated or corrupt?"."""
    import json

    encoding = json.detect_encoding(raw[:4])
    if encoding in ("utf-8", "utf-8-sig"):
        return None
    # The first characters in that encoding open an object or an array (64 bytes: whole UTF-16 and UTF-32 units).
    text = raw[:64].decode(encoding, errors="replace")
    return encoding if text.lstrip("\ufeff \t\r\n").startswith(("{", "[")) else None
