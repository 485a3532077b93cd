//! Small tasks with known answers, for learning tests and benchmarks.

pub mod pendulum;
pub mod reach;
