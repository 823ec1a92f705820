//! The temporal core: which past frames and states the model sees, when
//! chunks are due, what can be reused, and the hindsight image. Pure
//! computation: no I/O, no model, no transport.

pub mod cte;
pub mod sampling;
pub mod schedule;
pub mod sparse;
pub mod store;

pub use cte::{CteConfig, MotionMask, PendingHindsight};
pub use sampling::{SamplingError, SamplingScheme, SamplingSet};
pub use schedule::{RequestPlan, Schedule};
pub use sparse::SparseMapping;
pub use store::{StepError, StepStore};
