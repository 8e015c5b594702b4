//! Several boats' controllers stepped together in process (simulation, scenario runs).
//!
//! Jacobi: every boat sees its neighbours' `nu_hat` from the previous step and their poses of
//! this step, as it would over a network. [`Swarm::new`] checks a fixed setup;
//! [`Swarm::start`] makes a [`RunningSwarm`] from the initial poses. Stepping allocates nothing.

use super::controller::{ControlError, ControlOutput, Controller, KnownRots, Neighbour};
use super::graph::Graph;
use super::math::Rot;
use super::params::ControllerParams;
use super::reference::Reference;
use super::Vec3;

/// One boat of the swarm: its controller parameters and offset mu [m, m, rad].
#[derive(Debug, Clone, PartialEq)]
pub struct BoatSpec {
    /// Controller parameters.
    pub params: ControllerParams,
    /// Offset from the leader's reference point [m, m, rad].
    pub mu: Vec3,
}

/// The swarm's setup: the graph and one [`BoatSpec`] per graph node.
#[derive(Debug, Clone, PartialEq)]
pub struct SwarmParams {
    /// Communication graph.
    pub graph: Graph,
    /// Boats, in graph order.
    pub boats: Vec<BoatSpec>,
}

/// A boat's error, naming the boat 1-based.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("boat {}: {source}", boat + 1)]
pub struct SwarmError {
    /// 0-based boat.
    pub boat: usize,
    /// What went wrong.
    pub source: ControlError,
}

/// A checked swarm setup.
#[derive(Debug, Clone)]
pub struct Swarm {
    params: SwarmParams,
}

impl Swarm {
    /// Check the setup.
    ///
    /// # Errors
    /// [`SwarmError`] if the number of boats differs from the graph's, or a boat's parameters
    /// or offset are invalid.
    pub fn new(p: SwarmParams) -> Result<Swarm, SwarmError> {
        if p.boats.len() != p.graph.len() {
            return Err(SwarmError {
                boat: p.boats.len().min(p.graph.len()),
                source: ControlError::BadParams {
                    key: "boats",
                    rule: "one per graph node",
                },
            });
        }
        for (boat, b) in p.boats.iter().enumerate() {
            b.params
                .validate()
                .map_err(|source| SwarmError { boat, source })?;
            if !b.mu.iter().all(|x| x.is_finite()) {
                return Err(SwarmError {
                    boat,
                    source: ControlError::NonFinite { what: "mu" },
                });
            }
        }
        Ok(Swarm { params: p })
    }

    /// Number of boats.
    pub fn len(&self) -> usize {
        self.params.boats.len()
    }

    /// Always false (a graph has at least one boat).
    pub fn is_empty(&self) -> bool {
        self.params.boats.is_empty()
    }

    /// The setup.
    pub fn params(&self) -> &SwarmParams {
        &self.params
    }

    /// Start from the boats' first measured poses.
    ///
    /// # Errors
    /// [`SwarmError`] if `eta0` does not hold one pose per boat or a pose is not finite.
    pub fn start(&self, eta0: &[Vec3]) -> Result<RunningSwarm, SwarmError> {
        let all: Vec<usize> = (0..self.len()).collect();
        self.start_part(eta0, &all)
    }

    /// Start only the boats `members` (0-based, ascending, distinct), from every boat's first
    /// measured pose (`eta0` holds one per boat of the swarm). A part steps with
    /// [`RunningSwarm::step_part`]; parts whose boats hear no boat of a later part can run
    /// one behind the other on their own threads (`flotilla simulate --threads`), and step
    /// exactly as the whole swarm would.
    ///
    /// # Errors
    /// [`SwarmError`] if `eta0` does not hold one pose per boat, a pose is not finite or
    /// `members` is not ascending inside the swarm.
    pub fn start_part(&self, eta0: &[Vec3], members: &[usize]) -> Result<RunningSwarm, SwarmError> {
        let n = self.len();
        if eta0.len() != n {
            return Err(SwarmError {
                boat: eta0.len().min(n),
                source: ControlError::BadParams {
                    key: "eta0",
                    rule: "one pose per boat",
                },
            });
        }
        if let Some(w) = members.windows(2).find(|w| w[0] >= w[1]) {
            return Err(SwarmError {
                boat: w[1],
                source: ControlError::BadParams {
                    key: "members",
                    rule: "ascending and distinct",
                },
            });
        }
        if let Some(&i) = members.iter().find(|&&i| i >= n) {
            return Err(SwarmError {
                boat: i,
                source: ControlError::BadParams {
                    key: "members",
                    rule: "boats of the swarm",
                },
            });
        }
        let mut controllers = Vec::with_capacity(members.len());
        let mut scratch = Vec::with_capacity(members.len());
        for &i in members {
            let b = &self.params.boats[i];
            let links = self.params.graph.links(i).clone();
            scratch.push(
                links
                    .neighbours
                    .iter()
                    .map(|&(j, w)| Neighbour {
                        eta: eta0[j],
                        nu_hat: Vec3::zeros(),
                        mu: self.params.boats[j].mu,
                        weight: w,
                    })
                    .collect::<Vec<_>>(),
            );
            let c = Controller::new(b.params, links, b.mu, eta0[i])
                .map_err(|source| SwarmError { boat: i, source })?;
            controllers.push(c);
        }
        Ok(RunningSwarm {
            controllers,
            members: members.to_vec(),
            n,
            rot_scratch: scratch
                .iter()
                .map(|msgs| vec![Rot::new(0.0); msgs.len()])
                .collect(),
            scratch,
            nu_hat_prev: vec![Vec3::zeros(); n],
            outputs: vec![ControlOutput::default(); members.len()],
        })
    }
}

/// A running swarm, or a part of one ([`Swarm::start_part`]): one [`Controller`] per member.
#[derive(Debug, Clone)]
pub struct RunningSwarm {
    controllers: Vec<Controller>,
    /// The boats stepped here (0-based, ascending); all of them for [`Swarm::start`].
    members: Vec<usize>,
    /// Boats in the whole swarm.
    n: usize,
    /// Per member, its neighbours' messages (filled each step, never reallocated).
    scratch: Vec<Vec<Neighbour>>,
    /// Per member, its neighbours' heading rotations when the caller has them.
    rot_scratch: Vec<Vec<Rot>>,
    nu_hat_prev: Vec<Vec3>,
    outputs: Vec<ControlOutput>,
}

impl RunningSwarm {
    /// Step every boat with the measured poses `etas` (one per boat), the leader's reference
    /// and the time since the previous step. Neighbours' `nu_hat` are those of the previous
    /// step (Jacobi).
    ///
    /// # Errors
    /// The first boat whose controller fails; boats before it have stepped, the others not.
    /// A part ([`Swarm::start_part`]) refuses this call: it steps with
    /// [`RunningSwarm::step_part`].
    pub fn step(
        &mut self,
        etas: &[Vec3],
        reference: &Reference,
        dt_s: f64,
    ) -> Result<&[ControlOutput], SwarmError> {
        if self.members.len() != self.n {
            return Err(SwarmError {
                boat: 0,
                source: ControlError::BadParams {
                    key: "members",
                    rule: "every boat (a part steps with step_part)",
                },
            });
        }
        let mut nu_hats = std::mem::take(&mut self.nu_hat_prev);
        let r = self
            .step_part(etas, &mut nu_hats, reference, dt_s)
            .map(|_| ());
        self.nu_hat_prev = nu_hats;
        r.map(|()| &self.outputs[..])
    }

    /// Step the members. `etas` and `nu_hats` hold one entry per boat of the whole swarm: the
    /// poses measured now and the `nu_hat` of the previous step. Only the entries of members
    /// and of the boats they hear are read; this call first writes its members' own
    /// `nu_hat` (of the previous step, before this one) into `nu_hats`, so a caller can pass
    /// them on to the parts that hear them. Outputs are in the members' order.
    ///
    /// # Errors
    /// As [`RunningSwarm::step`], the boat named by its index in the whole swarm; also if
    /// `etas` or `nu_hats` does not hold one entry per boat.
    pub fn step_part(
        &mut self,
        etas: &[Vec3],
        nu_hats: &mut [Vec3],
        reference: &Reference,
        dt_s: f64,
    ) -> Result<&[ControlOutput], SwarmError> {
        self.step_part_inline(etas, None, nu_hats, reference, dt_s)
    }

    /// [`RunningSwarm::step_part`] forced inline, with [`Controller::step_into`] (for a
    /// loop compiled for a wider instruction set). Same operations, same results. `rots`, if
    /// given, holds `Rot::new(etas[j].z)` for every boat j (only the entries of members and
    /// of the boats they hear are read): each controller takes its own and its neighbours'
    /// rotations from it ([`KnownRots`]) instead of a `sin_cos` per boat and link.
    ///
    /// # Errors
    /// As [`RunningSwarm::step_part`]; also if `rots` does not hold one entry per boat.
    #[inline(always)]
    pub fn step_part_inline(
        &mut self,
        etas: &[Vec3],
        rots: Option<&[Rot]>,
        nu_hats: &mut [Vec3],
        reference: &Reference,
        dt_s: f64,
    ) -> Result<&[ControlOutput], SwarmError> {
        let n = self.n;
        if etas.len() != n || nu_hats.len() != n || rots.is_some_and(|r| r.len() != n) {
            return Err(SwarmError {
                boat: etas.len().min(nu_hats.len()).min(n),
                source: ControlError::BadParams {
                    key: "etas",
                    rule: "one pose, one nu_hat and one rotation (if any) per boat",
                },
            });
        }
        for (&i, c) in self.members.iter().zip(&self.controllers) {
            nu_hats[i] = c.nu_hat();
        }
        for (m, &i) in self.members.iter().enumerate() {
            let msgs = &mut self.scratch[m];
            for (msg, &(j, _)) in msgs.iter_mut().zip(&self.controllers[m].links().neighbours) {
                msg.eta = etas[j];
                msg.nu_hat = nu_hats[j];
            }
            let known = match rots {
                Some(rots) => {
                    let mine = &mut self.rot_scratch[m];
                    for (r, &(j, _)) in mine.iter_mut().zip(&self.controllers[m].links().neighbours)
                    {
                        *r = rots[j];
                    }
                    Some(KnownRots {
                        own: rots[i],
                        neighbours: mine,
                    })
                }
                None => None,
            };
            self.controllers[m]
                .step_into(&etas[i], known, msgs, reference, dt_s, &mut self.outputs[m])
                .map_err(|source| SwarmError { boat: i, source })?;
        }
        Ok(&self.outputs)
    }

    /// The boats stepped here (0-based, ascending).
    pub fn members(&self) -> &[usize] {
        &self.members
    }

    /// The i-th member's controller (boat i for a whole swarm).
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn controller(&self, i: usize) -> &Controller {
        &self.controllers[i]
    }

    /// Tell the i-th member's controller (boat i for a whole swarm) what force was really
    /// applied.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn set_applied(&mut self, i: usize, tau: Vec3) {
        self.controllers[i].set_applied(tau);
    }

    /// Number of members (of boats, for a whole swarm).
    pub fn len(&self) -> usize {
        self.controllers.len()
    }

    /// No members.
    pub fn is_empty(&self) -> bool {
        self.controllers.is_empty()
    }

    /// The last step's outputs.
    pub fn outputs(&self) -> &[ControlOutput] {
        &self.outputs
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Mat3, ReferencePath};

    fn params() -> ControllerParams {
        ControllerParams::paper(Mat3::new(
            25.8, 0.0, 0.0, 0.0, 33.8, 1.0948, 0.0, 1.0948, 2.76,
        ))
    }

    fn spec(mu: Vec3) -> BoatSpec {
        BoatSpec {
            params: params(),
            mu,
        }
    }

    #[test]
    fn swarm_steps_like_hand_wired_controllers_with_previous_step_estimates() {
        // Leader -> boat 1 -> boat 2.
        let graph = Graph::new(&[vec![], vec![0]], &[true, false]).unwrap();
        let mu = [Vec3::new(0.5, 0.0, 0.0), Vec3::new(-0.5, 0.0, 0.0)];
        let boats = mu.iter().map(|m| spec(*m)).collect();
        let swarm = Swarm::new(SwarmParams {
            graph: graph.clone(),
            boats,
        })
        .unwrap();
        let eta0 = [Vec3::new(0.6, 0.1, 0.05), Vec3::new(-0.4, -0.1, 0.0)];
        let mut running = swarm.start(&eta0).unwrap();
        let mut c0 = Controller::new(params(), graph.links(0).clone(), mu[0], eta0[0]).unwrap();
        let mut c1 = Controller::new(params(), graph.links(1).clone(), mu[1], eta0[1]).unwrap();
        let path = ReferencePath::Paper;
        for k in 0..200 {
            let dt = if k == 0 { 0.0 } else { 0.001 };
            let t = f64::from(k) * 0.001;
            // Poses move a little so that the estimates are not all zero.
            let etas = [
                eta0[0] + Vec3::new(0.1 * t, 0.0, 0.0),
                eta0[1] + Vec3::new(0.05 * t, 0.0, 0.0),
            ];
            let r = path.sample(t);
            let nu0_prev = c0.nu_hat();
            let o0 = c0.step(&etas[0], &[], &r, dt).unwrap();
            let nb = [Neighbour {
                eta: etas[0],
                nu_hat: nu0_prev,
                mu: mu[0],
                weight: 1.0,
            }];
            let o1 = c1.step(&etas[1], &nb, &r, dt).unwrap();
            let outs = running.step(&etas, &r, dt).unwrap();
            assert_eq!(outs[0], o0);
            assert_eq!(outs[1], o1, "step {k}");
        }
        assert!(c0.nu_hat().norm() > 0.0);
        assert_eq!(running.len(), 2);
        assert_eq!(running.controller(1).nu_hat(), c1.nu_hat());
    }

    #[test]
    fn given_rotations_step_like_the_swarm_and_are_checked() {
        // Leader -> boat 1 -> boat 2, as above: step_part_inline with every boat's rotation
        // handed in gives the outputs of step_part, bit for bit; a table of the wrong length
        // is refused before anything steps.
        let graph = Graph::new(&[vec![], vec![0]], &[true, false]).unwrap();
        let mu = [Vec3::new(0.5, 0.0, 0.0), Vec3::new(-0.5, 0.0, 0.0)];
        let boats = mu.iter().map(|m| spec(*m)).collect();
        let swarm = Swarm::new(SwarmParams { graph, boats }).unwrap();
        let eta0 = [Vec3::new(0.6, 0.1, 0.05), Vec3::new(-0.4, -0.1, 0.0)];
        let mut plain = swarm.start(&eta0).unwrap();
        let mut given = swarm.start(&eta0).unwrap();
        let (mut nu_a, mut nu_b) = ([Vec3::zeros(); 2], [Vec3::zeros(); 2]);
        let path = ReferencePath::Paper;
        for k in 0..200 {
            let dt = if k == 0 { 0.0 } else { 0.001 };
            let t = f64::from(k) * 0.001;
            let etas = [
                eta0[0] + Vec3::new(0.1 * t, 0.0, 0.3 * t),
                eta0[1] + Vec3::new(0.05 * t, 0.0, -0.2 * t),
            ];
            let rots = etas.map(|e| Rot::new(e.z));
            let r = path.sample(t);
            let a = plain.step_part(&etas, &mut nu_a, &r, dt).unwrap().to_vec();
            let b = given
                .step_part_inline(&etas, Some(&rots), &mut nu_b, &r, dt)
                .unwrap();
            assert_eq!(a, b, "step {k}");
        }
        let before = given.controller(1).time_s();
        let err = given
            .step_part_inline(
                &eta0,
                Some(&[Rot::new(0.0)]),
                &mut nu_b,
                &path.sample(0.2),
                0.001,
            )
            .unwrap_err();
        assert!(matches!(
            err.source,
            ControlError::BadParams { key: "etas", .. }
        ));
        assert_eq!(given.controller(1).time_s(), before);
    }

    #[test]
    fn setup_errors_name_the_boat() {
        let graph = Graph::new(&[vec![], vec![0]], &[true, false]).unwrap();
        let mut bad = params();
        bad.gains.k2 = Vec3::new(1.0, -1.0, 1.0);
        let boats = vec![
            spec(Vec3::zeros()),
            BoatSpec {
                params: bad,
                mu: Vec3::zeros(),
            },
        ];
        let err = Swarm::new(SwarmParams {
            graph: graph.clone(),
            boats,
        })
        .unwrap_err();
        assert_eq!(err.boat, 1);
        assert_eq!(
            err.to_string(),
            "boat 2: bad parameter k2: must be finite and > 0 on every axis"
        );
        let boats = vec![spec(Vec3::zeros())];
        assert!(Swarm::new(SwarmParams {
            graph: graph.clone(),
            boats
        })
        .is_err());
        let boats = (0..2).map(|_| spec(Vec3::zeros())).collect();
        let swarm = Swarm::new(SwarmParams { graph, boats }).unwrap();
        assert!(swarm.start(&[Vec3::zeros()]).is_err());
        let err = swarm
            .start(&[Vec3::zeros(), Vec3::new(f64::NAN, 0.0, 0.0)])
            .unwrap_err();
        assert_eq!(
            err,
            SwarmError {
                boat: 1,
                source: ControlError::NonFinite { what: "eta0" }
            }
        );
    }
}
