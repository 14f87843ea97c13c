//! End-to-end tests that start pedreg's real processes on loopback.
