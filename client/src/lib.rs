//! Thin FibVLA clients.
