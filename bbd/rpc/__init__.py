"""The wire protocol (PROTOCOL.md): framing (sans-I/O), schema (wire Structs), server.

`framing` and `schema` import nothing of the runtime, so clients (`bbctl`) can
use them without pulling in the daemon. `server` is imported explicitly.
"""
