"""Support for tests and fuzzers: `fuzzing` (the wire and upload invariants) and `fakebus` (an in-process
transport implementing `common.transport.Bus`)."""

__all__: list[str] = []
