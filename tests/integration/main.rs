//! One integration-test binary (fast to link).
