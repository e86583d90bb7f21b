"""Long STATUSTEXTs: MAVLink 2 chunks out, whole texts back."""

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flight.statustext import CHUNK_BYTES, StatusTextAssembler, statustext_chunks


def _over_the_wire(chunks, severity=4):
    """Each chunk packed and parsed as a real STATUSTEXT (50-byte field, NUL padded)."""
    out = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    msgs = []
    for ident, seq, text in chunks:
        buf = mavlink.MAVLink_statustext_message(severity, text, ident, seq).pack(out)
        msgs.append(parser.parse_char(buf))
    return msgs


@pytest.mark.parametrize("n", [0, 1, 49, 50, 51, 99, 100, 101, 260])
def test_any_length_survives_the_round_trip(n):
    text = "".join(chr(ord("a") + i % 26) for i in range(n))
    chunks = statustext_chunks(text, ident=7)
    assert all(len(c) <= CHUNK_BYTES for _, _, c in chunks)
    if n <= 50:
        assert [(i, s) for i, s, _ in chunks] == [(0, 0)]  # fits: one message, id 0
    else:
        assert {i for i, _, _ in chunks} == {7}
        assert [s for _, s, _ in chunks] == list(range(len(chunks)))
        # the last chunk holds a NUL: a multiple of 50 ends with an empty chunk
        assert len(chunks[-1][2]) < CHUNK_BYTES
        assert len(chunks) == n // 50 + 1
    texts = StatusTextAssembler()
    done = [t for m in _over_the_wire(chunks)
            for t in texts.add(m.severity, m.text, m.id, m.chunk_seq)]
    assert done == [(4, text)]


def test_chunks_never_split_a_character():
    text = "Höhe überschritten: " * 6  # two-byte characters across the 50-byte cuts
    chunks = statustext_chunks(text, ident=1)
    assert all(len(c) <= CHUNK_BYTES for _, _, c in chunks)
    assert "".join(c.decode() for _, _, c in chunks) == text


def test_interleaved_texts_assemble_apart_and_a_lost_chunk_is_marked():
    a, b = "A" * 120, "B" * 70
    ca, cb = statustext_chunks(a, 1), statustext_chunks(b, 2)
    texts = StatusTextAssembler()
    order = [ca[0], cb[0], ca[1], cb[1], ca[2]]
    done = [t for i, s, c in order for _, t in texts.add(6, c.decode(), i, s)]
    assert done == [b, a]
    # chunk 1 of a text lost: the next chunk gives out what came, marked, and starts over
    lost = statustext_chunks("C" * 120, 3)
    assert texts.add(6, lost[0][2].decode(), 3, 0) == []
    assert texts.add(6, lost[2][2].decode(), 3, 2) == [(6, "C" * 50 + " [...]"),
                                                       (6, "[...] " + "C" * 20)]
    # a text whose last chunk never comes is given out on flush
    assert texts.add(6, lost[0][2].decode(), 3, 0) == []
    assert texts.flush() == [(6, "C" * 50 + " [...]")] and texts.flush() == []


def test_a_chunked_text_needs_an_id():
    with pytest.raises(ValueError, match="id in 1..65535"):
        statustext_chunks("x" * 60, ident=0)
