"""Support for tests and fuzzers: wire and upload invariants (fuzzing), fakes of the transport."""
