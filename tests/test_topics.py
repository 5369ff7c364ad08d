"""common.topics: payload parsing."""

from __future__ import annotations

import json

from hypothesis import given, settings
from hypothesis import strategies as st

from common import topics

_JSONISH = st.lists(st.sampled_from(list(b'{}[]":,0123456789.eE+-natrufls \\\x00\xc3\xa9\xff')),
                    max_size=14).map(bytes)


def _json_loads(raw: bytes) -> tuple:
    try:
        return ("ok", json.loads(raw))
    except (ValueError, UnicodeDecodeError) as e:
        return ("error", f"not JSON: {e}")


def _topics_parse(raw: bytes) -> tuple:
    try:
        return ("ok", topics._parse(raw))
    except (ValueError, UnicodeDecodeError) as e:
        return ("error", f"not JSON: {e}")


@settings(max_examples=3000, deadline=None)
@given(body=_JSONISH, wrap=st.booleans())
def test_payloads_parse_as_json_loads_parses_them(body: bytes, wrap: bool) -> None:
    raw = b"{" + body + b"}" if wrap else body
    assert _topics_parse(raw) == _json_loads(raw)


def test_payloads_parse_as_json_loads_parses_them_in_other_encodings() -> None:
    for raw in ('{"é":1}'.encode("utf-16"), '{"a":1}'.encode("utf-16-le"),
                b'\xef\xbb\xbf{"a":1}', b'{"a":"\xed\xa0\x80"}', b'{"a":1} ', b' {"a":1}',
                b'{"a":1}{}', b'{"a":"}"}', b'{"\xc3\xa9":"\xe2\x82\xac"}'):
        assert _topics_parse(raw) == _json_loads(raw), raw
