"""The wire format with bytes alone: framing (sans-I/O) and the schema decoders."""

from __future__ import annotations

import itertools

import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bbd.rpc import schema
from bbd.rpc.framing import FrameDecoder, FrameTooLarge, encode_frame
from bbd.rpc.schema import Method, Role


@given(
    bodies=st.lists(st.binary(max_size=300), max_size=20),
    cuts=st.lists(st.integers(min_value=0, max_value=10_000), max_size=30),
)
def test_any_split_of_the_stream_yields_the_same_frames(bodies: list[bytes],
                                                        cuts: list[int]) -> None:
    wire = b"".join(encode_frame(b) for b in bodies)
    points = sorted({c % (len(wire) + 1) for c in cuts} | {0, len(wire)})
    dec = FrameDecoder(max_frame=1000)
    got: list[bytes] = []
    for a, b in itertools.pairwise(points):
        got.extend(dec.feed(wire[a:b]))
    assert got == bodies
    assert not dec.in_frame


def test_partial_frame_is_kept_and_reported() -> None:
    dec = FrameDecoder()
    assert dec.feed(encode_frame(b"hello") + encode_frame(b"world")[:6]) == [b"hello"]
    assert dec.in_frame
    assert dec.feed(b"rld") == [b"world"]
    assert not dec.in_frame


def test_header_over_the_limit_raises_with_the_sizes_and_poisons() -> None:
    dec = FrameDecoder(max_frame=16)
    assert dec.feed(encode_frame(b"x" * 16)) == [b"x" * 16]
    with pytest.raises(FrameTooLarge) as e:
        dec.feed(encode_frame(b"before") + (17).to_bytes(4, "big"))
    assert e.value.kind_name == "frame_too_large"
    assert e.value.data == {"size": 17, "limit": 16}
    assert e.value.frames == [b"before"]  # not lost with the error
    # the stream is out of sync: nothing after it is trusted
    with pytest.raises(FrameTooLarge):
        dec.feed(encode_frame(b"ok"))


def test_empty_frame_is_a_frame() -> None:
    assert FrameDecoder().feed(b"\x00\x00\x00\x00") == [b""]


def test_request_decoding_ignores_unknown_keys_and_defaults_params() -> None:
    body = schema.encode({"id": 7, "method": "ping", "future": [1, 2]})
    req = schema.REQUEST_DECODER.decode(body)
    assert (req.id, req.method) == (7, "ping")
    assert schema.decode_params(req.method, req.params) == schema.NoParams()


@pytest.mark.parametrize("bad", [{"id": -1, "method": "ping"}, {"id": "1", "method": "ping"},
                                 {"id": 1}, {"method": "ping"}, [1, "ping"], 5])
def test_malformed_requests_fail_validation(bad: object) -> None:
    with pytest.raises(msgspec.ValidationError):
        schema.REQUEST_DECODER.decode(schema.encode(bad))


def test_params_are_typed_per_method() -> None:
    p = schema.decode_params("execute", schema.encode({"command": "arm", "wait": True}))
    assert p == schema.ExecuteParams(command="arm", args={}, wait=True, timeout=None)
    with pytest.raises(msgspec.ValidationError, match=r"\$\.command"):
        schema.decode_params("execute", schema.encode({"command": 3}))
    with pytest.raises(msgspec.ValidationError):
        schema.decode_params("await", schema.encode({"id": "x", "timeout": -1}))
    # an extra method gets the map as is
    assert schema.decode_params("sim.step", schema.encode({"ticks": 3})) == {"ticks": 3}


def test_role_table_follows_the_protocol() -> None:
    assert schema.role_allows(Role.OBSERVER, Method.STATE)
    assert schema.role_allows(Role.OBSERVER, Method.AWAIT)
    assert not schema.role_allows(Role.OBSERVER, Method.EXECUTE)
    assert not schema.role_allows(Role.OBSERVER, Method.SAFETY_DISARM)
    assert not schema.role_allows(Role.OBSERVER, Method.PARAMS_SET)
    assert schema.role_allows(Role.OPERATOR, "anything.at.all")
    assert schema.role_allows(Role.NONE, Method.PING)
    assert not schema.role_allows(Role.NONE, Method.STATE)
    assert not schema.role_allows(Role.OBSERVER, "bus.scan", Role.OPERATOR)
    assert schema.role_allows(Role.OBSERVER, "bus.list", Role.OBSERVER)


def test_incoming_keeps_a_null_result_apart_from_a_missing_one() -> None:
    null = schema.INCOMING_DECODER.decode(schema.encode({"id": 1, "result": None}))
    assert isinstance(null.result, msgspec.Raw)
    err = schema.INCOMING_DECODER.decode(
        schema.encode({"id": 1, "error": {"kind": "busy", "message": "m", "data": {}}}))
    assert err.result is msgspec.UNSET and err.error is not None and err.error.kind == "busy"
