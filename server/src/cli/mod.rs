//! The `fibvla` command line: one module per subcommand.

pub mod bench;
pub mod model_tools;
pub mod sampling;
pub mod serve;
pub mod train;
