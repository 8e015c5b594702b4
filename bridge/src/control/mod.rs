//! The pure control core: the distributed formation law of Xia, Sun and Xia (J. Mar. Sci.
//! Eng. 2022) as restored in `shared/spec/control-law.md` and documented in
//! `docs/control-law.md`.
//!
//! No tokio, no sockets, no clock, no MAVLink types: a [`Controller`] takes a measured pose,
//! its neighbours' poses and velocity estimates, the leader's reference and `dt_s`, and returns
//! the body-frame force to apply. [`Swarm`] steps several of them in process.
//!
//! - [`graph`]: the communication graph, `L = D - A`, `B = L + A0`, assumption A1.
//! - [`params`]: gains and settings (the paper's numbers in `Gains::paper`).
//! - [`rbf`]: the normalised Gaussian layer of Eq. 9 on the input of Eq. 21.
//! - [`controller`]: NASO observer (Eqs. 22-24), barrier errors (45), kinematic law (47),
//!   SOLTD (48), ADS (44), dynamic law (51), and the NADSC comparison law (70).
//! - [`reference`]: the leader's path (Eq. 69 made continuous, lines, waypoints).
//! - [`swarm`]: several controllers stepped together (Jacobi).
//!
//! Frames and units: `docs/frames-and-units.md`.

pub mod controller;
pub mod graph;
pub mod math;
pub mod params;
pub mod rbf;
pub mod reference;
pub mod swarm;

pub use controller::{ControlError, ControlOutput, Controller, KnownRots, Neighbour};
pub use graph::{BoatLinks, Graph, GraphError};
pub use math::{rotation, saturate, wrap_angle, Rot};
pub use params::{ControllerParams, Gains, Law, RbfParams};
pub use reference::{Reference, ReferencePath};
pub use swarm::{BoatSpec, RunningSwarm, Swarm, SwarmError, SwarmParams};

/// A 3-vector: `[x, y, psi]`, `[u, v, r]` or `[tau_u, tau_v, tau_r]` (see the field's name).
pub type Vec3 = nalgebra::Vector3<f64>;
/// A 3x3 matrix (rotation, inertia).
pub type Mat3 = nalgebra::Matrix3<f64>;
