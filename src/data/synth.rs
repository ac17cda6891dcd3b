//! The synthetic open-world benchmark.
