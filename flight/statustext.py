"""Long STATUSTEXT messages, as MAVLink 2 sends them: in chunks.

A STATUSTEXT carries at most 50 bytes of text. MAVLink 2 added ``id`` and ``chunk_seq``: a
longer text goes out as a sequence of chunks that share a non-zero ``id``, numbered from 0;
a chunk with a NUL in its text (one shorter than 50 bytes) is the last one, so a text whose
length is a multiple of 50 ends with an empty chunk. ``id = 0`` marks a text that fits one
message. :func:`statustext_chunks` cuts a text so; :class:`StatusTextAssembler` puts the
chunks of any number of interleaved texts back together on the receiving side (a text with
a lost chunk is given out as far as it came, marked ``[...]``, when its next chunk or a newer
text shows the gap).
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Bytes of text one STATUSTEXT carries.
CHUNK_BYTES = 50
#: Texts being assembled at once (the oldest is given out when a further one starts).
MAX_PENDING = 8
MISSING = " [...]"


def statustext_chunks(text: str, ident: int) -> list[tuple[int, int, bytes]]:
    """``(id, chunk_seq, text bytes)`` per STATUSTEXT for ``text``: one message with id 0
    when it fits, else chunks of ``ident`` (1-65535) cut between characters (UTF-8)."""
    data = text.encode()
    if len(data) <= CHUNK_BYTES:
        return [(0, 0, data)]
    if not 0 < ident < 65536:
        raise ValueError(f"a chunked STATUSTEXT needs an id in 1..65535, got {ident}")
    chunks: list[bytes] = []
    part = b""
    for ch in text:
        b = ch.encode()
        if len(part) + len(b) > CHUNK_BYTES:
            chunks.append(part)
            part = b""
        part += b
    chunks.append(part)
    if len(chunks[-1]) == CHUNK_BYTES:
        chunks.append(b"")  # the NUL that ends the text
    return [(ident, seq, c) for seq, c in enumerate(chunks)]


@dataclass
class _Pending:
    severity: int
    parts: list[str] = field(default_factory=list)
    gap: bool = False


class StatusTextAssembler:
    """Reassembles chunked STATUSTEXTs; :meth:`add` returns the texts completed."""

    def __init__(self) -> None:
        self._pending: dict[int, _Pending] = {}

    def add(self, severity: int, text: str, ident: int = 0, chunk_seq: int = 0
            ) -> list[tuple[int, str]]:
        """One received STATUSTEXT (``text`` as decoded, NULs stripped): the
        ``(severity, text)`` pairs it completes, oldest first."""
        raw = text.encode()
        if ident == 0:
            return [(severity, text)]
        done: list[tuple[int, str]] = []
        p = self._pending.get(ident)
        if p is not None and chunk_seq != len(p.parts):
            # a chunk of this text was lost, or a new text reuses the id: give out what came
            done.append(self._close(ident, gap=True))
            p = None
        if p is None:
            if len(self._pending) >= MAX_PENDING:
                done.append(self._close(next(iter(self._pending)), gap=True))
            p = self._pending[ident] = _Pending(severity, gap=chunk_seq != 0)
            if chunk_seq != 0:
                p.parts = [""] * chunk_seq  # the chunks before it never came
        p.parts.append(text)
        if len(raw) < CHUNK_BYTES:
            done.append(self._close(ident, gap=False))
        return done

    def _close(self, ident: int, gap: bool) -> tuple[int, str]:
        p = self._pending.pop(ident)
        text = "".join(p.parts)
        return p.severity, (MISSING.strip() + " " + text if p.gap and text else text) + (
            MISSING if gap else "")

    def flush(self) -> list[tuple[int, str]]:
        """Give out every text still waiting for its last chunk (marked incomplete)."""
        return [self._close(i, gap=True) for i in list(self._pending)]
