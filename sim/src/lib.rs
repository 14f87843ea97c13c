//! The social-force merging-flow simulator and its renderer: pure, synchronous, no I/O.
