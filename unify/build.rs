// Empty: its presence makes cargo resolve the [build-dependencies].
fn main() {}
