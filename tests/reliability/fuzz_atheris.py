"""atheris target: the frame decoder and the request/params decoding.

Run by test_fuzz.py as ``python fuzz_atheris.py -atheris_runs=N``. Any
exception other than the decoders' own errors is a finding (atheris prints
it and exits non-zero).
"""

from __future__ import annotations

import sys

import atheris  # type: ignore[import-untyped]

with atheris.instrument_imports():
    import msgspec

    from bbd.rpc import schema
    from bbd.rpc.framing import FrameDecoder, FrameTooLarge

EXPECTED = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)


def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    max_frame = fdp.ConsumeIntInRange(0, 256)
    cut = fdp.ConsumeIntInRange(0, 64)
    wire = fdp.ConsumeBytes(fdp.remaining_bytes())
    dec = FrameDecoder(max_frame)
    try:
        frames = dec.feed(wire[:cut]) + dec.feed(wire[cut:])
    except FrameTooLarge:
        return
    assert dec.buffered <= max_frame + 4
    for body in frames:
        try:
            req = schema.REQUEST_DECODER.decode(body)
            schema.decode_params(req.method, req.params)
        except EXPECTED:
            pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
