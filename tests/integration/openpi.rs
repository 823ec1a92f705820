//! openpi websocket protocol tests (see transport/openpi).
