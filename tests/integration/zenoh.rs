//! Zenoh transport tests (see transport/zenoh).
