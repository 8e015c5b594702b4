//! The paper scenario in process (`flotilla simulate`): metrics, trajectory log and plots.

pub mod cli;
