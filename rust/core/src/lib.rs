//! hbrl-core: the numerical core of hbrl, pure Rust (no Python types).
//!
//! - [`grid`]: grid shape, mask and the operational grid `G`.
//! - [`gmrf`]: the GMRF precision `Q = tau I + beta L_G` (faer sparse matrix + fast matvec).
//! - [`belief`]: the LGCP belief and its step (Newton with PCG or Cholesky).
//! - [`footprint`]: sensing footprints and coverage counts.
//! - [`pathmi`]: PathMI path scores and actions.
//! - [`step`]: the whole environment step around the belief step (movement, sensing, reward).
//! - [`parallel`]: the crate-local thread pool and the fixed-chunk reduction rule.
//! - [`simd`]: the run-time choice of the hot kernels' instruction set.
//! - [`error`]: the error type.

pub mod belief;
pub mod error;
pub mod footprint;
pub mod gmrf;
pub mod grid;
pub mod parallel;
pub mod pathmi;
pub mod simd;
pub mod step;

pub use belief::{
    log_posterior, log_posterior_gradient, Belief, BeliefParams, Likelihood, Solver, U_BOUND,
};
pub use error::{Error, Result};
pub use footprint::{coverage_counts, coverage_mask, footprint_cells};
pub use gmrf::Precision;
pub use grid::{Grid, GridRef, NOT_ACTIVE};
pub use parallel::{num_threads, set_num_threads};
pub use pathmi::{
    best_direction, pathmi_actions, pathmi_scores, pathmi_service_actions, pathmi_service_scores,
    PathMiFields, PathMiParams, ServiceParams, DIRECTIONS, SERVICE_DIRECTIONS,
};
pub use step::{numpy_sum, EnvStep, OverlapPenalty, StepOutcome, StepParams};
