//! The node's end-to-end latency benchmark.
