//! The communication graph of the swarm (the paper's Section 2.1 and Table 1, corrected).
//!
//! Followers 1..n (0-based `0..n` in code), virtual leader 0. `a_ij = 1` when boat i hears
//! boat j, `a_i0 = 1` when boat i hears the leader; `d_i = sum_j a_ij`, `a_id = d_i + a_i0`,
//! `L = D - A` and `B = L + A0` (the paper's Table 1 misprints the sign). Assumption A1, as
//! stated correctly: every follower is reachable from the leader along directed edges, so every
//! eigenvalue of `B` has a positive real part. [`Graph::new`] refuses a graph that breaks it and
//! names the boats that cannot hear the leader.

use nalgebra::{Complex, DMatrix};
use std::collections::VecDeque;
use std::fmt::Write as _;

/// One boat's row of the graph.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BoatLinks {
    /// a_i0: weight of the leader link (0 when the boat does not hear the leader).
    pub leader_weight: f64,
    /// (j, a_ij) for every boat j this boat hears, 0-based.
    pub neighbours: Vec<(usize, f64)>,
}

impl BoatLinks {
    /// d_i = sum_j a_ij.
    pub fn degree(&self) -> f64 {
        self.neighbours.iter().map(|(_, w)| w).sum()
    }

    /// a_id = d_i + a_i0.
    pub fn a_id(&self) -> f64 {
        self.degree() + self.leader_weight
    }
}

/// Why a graph is refused. Display names boats 1-based.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GraphError {
    /// No boats.
    #[error("the graph has no boats")]
    Empty,
    /// `hears` and `hears_leader` have different lengths.
    #[error("hears has {hears} rows but hears_leader has {hears_leader}")]
    LengthMismatch {
        /// Rows of `hears`.
        hears: usize,
        /// Entries of `hears_leader`.
        hears_leader: usize,
    },
    /// A boat lists itself.
    #[error("boat {} hears itself", boat + 1)]
    SelfLoop {
        /// 0-based boat.
        boat: usize,
    },
    /// A boat lists a boat that does not exist.
    #[error("boat {} hears boat {}, which does not exist", boat + 1, neighbour + 1)]
    UnknownNeighbour {
        /// 0-based boat.
        boat: usize,
        /// 0-based index it listed.
        neighbour: usize,
    },
    /// A boat lists the same neighbour twice.
    #[error("boat {} lists boat {} twice", boat + 1, neighbour + 1)]
    DuplicateNeighbour {
        /// 0-based boat.
        boat: usize,
        /// 0-based neighbour.
        neighbour: usize,
    },
    /// Assumption A1 fails: these boats (0-based) are not reachable from the leader.
    #[error("{} (A1)", unreachable_message(boats))]
    LeaderUnreachable {
        /// 0-based boats that cannot hear the leader, directly or through others.
        boats: Vec<usize>,
    },
}

fn unreachable_message(boats: &[usize]) -> String {
    let mut s = String::from(if boats.len() == 1 { "boat " } else { "boats " });
    for (k, b) in boats.iter().enumerate() {
        if k > 0 {
            s.push_str(", ");
        }
        let _ = write!(s, "{}", b + 1);
    }
    s.push_str(" cannot hear the leader");
    s
}

/// A checked communication graph (A1 holds).
#[derive(Debug, Clone, PartialEq)]
pub struct Graph {
    links: Vec<BoatLinks>,
}

impl Graph {
    /// `hears[i]` = 0-based indices of the boats boat i hears (a_ij = 1); `hears_leader[i]` =
    /// a_i0 = 1.
    ///
    /// # Errors
    /// [`GraphError`] for an empty or malformed graph, or one where some boats cannot hear the
    /// leader along directed edges (A1).
    pub fn new(hears: &[Vec<usize>], hears_leader: &[bool]) -> Result<Graph, GraphError> {
        let n = hears.len();
        if n == 0 {
            return Err(GraphError::Empty);
        }
        if hears_leader.len() != n {
            return Err(GraphError::LengthMismatch {
                hears: n,
                hears_leader: hears_leader.len(),
            });
        }
        let mut links = Vec::with_capacity(n);
        for (i, row) in hears.iter().enumerate() {
            let mut neighbours: Vec<(usize, f64)> = Vec::with_capacity(row.len());
            for &j in row {
                if j == i {
                    return Err(GraphError::SelfLoop { boat: i });
                }
                if j >= n {
                    return Err(GraphError::UnknownNeighbour {
                        boat: i,
                        neighbour: j,
                    });
                }
                if neighbours.iter().any(|(k, _)| *k == j) {
                    return Err(GraphError::DuplicateNeighbour {
                        boat: i,
                        neighbour: j,
                    });
                }
                neighbours.push((j, 1.0));
            }
            let leader_weight = if hears_leader[i] { 1.0 } else { 0.0 };
            links.push(BoatLinks {
                leader_weight,
                neighbours,
            });
        }
        // A1: information flows from j to i when i hears j. BFS from the leader.
        let mut reached = vec![false; n];
        let mut queue: VecDeque<usize> = (0..n).filter(|&i| hears_leader[i]).collect();
        for &i in &queue {
            reached[i] = true;
        }
        while let Some(j) = queue.pop_front() {
            for (i, row) in hears.iter().enumerate() {
                if !reached[i] && row.contains(&j) {
                    reached[i] = true;
                    queue.push_back(i);
                }
            }
        }
        let boats: Vec<usize> = (0..n).filter(|&i| !reached[i]).collect();
        if !boats.is_empty() {
            return Err(GraphError::LeaderUnreachable { boats });
        }
        Ok(Graph { links })
    }

    /// Number of followers n.
    pub fn len(&self) -> usize {
        self.links.len()
    }

    /// Always false: a graph has at least one boat.
    pub fn is_empty(&self) -> bool {
        self.links.is_empty()
    }

    /// Boat i's row: a_i0 and (j, a_ij).
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn links(&self, i: usize) -> &BoatLinks {
        &self.links[i]
    }

    /// Adjacency A (n x n): `A[(i, j)] = a_ij`.
    pub fn adjacency(&self) -> DMatrix<f64> {
        let n = self.len();
        let mut a = DMatrix::zeros(n, n);
        for (i, l) in self.links.iter().enumerate() {
            for &(j, w) in &l.neighbours {
                a[(i, j)] = w;
            }
        }
        a
    }

    /// Laplacian L = D - A.
    pub fn laplacian(&self) -> DMatrix<f64> {
        let mut l = -self.adjacency();
        for (i, row) in self.links.iter().enumerate() {
            l[(i, i)] += row.degree();
        }
        l
    }

    /// B = L + A0, A0 = diag(a_i0).
    pub fn b_matrix(&self) -> DMatrix<f64> {
        let mut b = self.laplacian();
        for (i, row) in self.links.iter().enumerate() {
            b[(i, i)] += row.leader_weight;
        }
        b
    }

    /// Eigenvalues of B (all with positive real part under A1).
    ///
    /// A triangular B (a chain or tree numbered from the leader, like the paper's graph) has a
    /// defective repeated eigenvalue that a Schur iteration only finds to about eps^(1/k) for
    /// multiplicity k (1e-4 for the paper's fourfold 1): its diagonal is returned exactly instead.
    pub fn b_eigenvalues(&self) -> Vec<Complex<f64>> {
        let b = self.b_matrix();
        let n = b.nrows();
        let lower = (0..n).all(|i| (i + 1..n).all(|j| b[(i, j)] == 0.0));
        let upper = (0..n).all(|i| (0..i).all(|j| b[(i, j)] == 0.0));
        if lower || upper {
            return (0..n).map(|i| Complex::new(b[(i, i)], 0.0)).collect();
        }
        b.complex_eigenvalues().iter().copied().collect()
    }

    /// The paper's Section 5 graph (Figure 3 as the spec restores it): the leader is heard by
    /// boats 1 and 4; 2 hears 1, 3 hears 2, 4 hears 3, 5 hears 4, 6 hears 5 and 1.
    pub fn paper() -> Graph {
        let hears = [vec![], vec![0], vec![1], vec![2], vec![3], vec![4, 0]];
        let leader = [true, false, false, true, false, false];
        match Graph::new(&hears, &leader) {
            Ok(g) => g,
            Err(e) => unreachable!("the paper graph satisfies A1: {e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_graph_b_matrix_and_eigenvalues_by_hand() {
        let g = Graph::paper();
        // B = L + A0 is lower triangular for this graph (boats hear lower-numbered boats).
        #[rustfmt::skip]
        let expect = DMatrix::from_row_slice(6, 6, &[
             1.0,  0.0,  0.0,  0.0,  0.0, 0.0,
            -1.0,  1.0,  0.0,  0.0,  0.0, 0.0,
             0.0, -1.0,  1.0,  0.0,  0.0, 0.0,
             0.0,  0.0, -1.0,  2.0,  0.0, 0.0,
             0.0,  0.0,  0.0, -1.0,  1.0, 0.0,
            -1.0,  0.0,  0.0,  0.0, -1.0, 2.0,
        ]);
        assert_eq!(g.b_matrix(), expect);
        // Eigenvalues of a triangular matrix are its diagonal: 1, 1, 1, 2, 1, 2.
        let re: Vec<f64> = g.b_eigenvalues().iter().map(|c| c.re).collect();
        assert_eq!(re, [1.0, 1.0, 1.0, 2.0, 1.0, 2.0]);
        assert!(g.b_eigenvalues().iter().all(|c| c.im == 0.0));
        // L has zero row sums.
        let l = g.laplacian();
        for i in 0..6 {
            assert!(l.row(i).sum().abs() < 1e-15);
        }
        assert_eq!(g.links(5).a_id(), 2.0);
        assert_eq!(g.links(5).degree(), 2.0);
        assert_eq!(g.links(0).a_id(), 1.0);
    }

    #[test]
    fn cycle_has_complex_eigenvalues_with_positive_real_part() {
        // 1 hears leader and 3, 2 hears 1, 3 hears 2: B = [[2,0,-1],[-1,1,0],[0,-1,1]].
        let g = Graph::new(&[vec![2], vec![0], vec![1]], &[true, false, false]).unwrap();
        let ev = g.b_eigenvalues();
        assert_eq!(ev.len(), 3);
        assert!(ev.iter().all(|c| c.re > 0.0));
        // det B = product of eigenvalues = 2*1*1 + (-1)*(-1)*(-1) = 1.
        let det: Complex<f64> = ev.iter().product();
        assert!((det.re - 1.0).abs() < 1e-9 && det.im.abs() < 1e-9);
    }

    #[test]
    fn a1_error_names_the_boats_that_cannot_hear_the_leader() {
        // 1 hears leader; 2 hears 1; 3 and 5 hear each other only; 4 hears 2.
        let hears = [vec![], vec![0], vec![4], vec![1], vec![2]];
        let err = Graph::new(&hears, &[true, false, false, false, false]).unwrap_err();
        assert_eq!(err, GraphError::LeaderUnreachable { boats: vec![2, 4] });
        assert_eq!(err.to_string(), "boats 3, 5 cannot hear the leader (A1)");
        // Direction matters: boat 2 is heard BY boat 1 but hears nobody.
        let err = Graph::new(&[vec![1], vec![]], &[true, false]).unwrap_err();
        assert_eq!(err.to_string(), "boat 2 cannot hear the leader (A1)");
    }

    #[test]
    fn malformed_graphs_are_refused() {
        assert_eq!(Graph::new(&[], &[]), Err(GraphError::Empty));
        assert_eq!(
            Graph::new(&[vec![]], &[true, true]),
            Err(GraphError::LengthMismatch {
                hears: 1,
                hears_leader: 2
            })
        );
        assert_eq!(
            Graph::new(&[vec![0]], &[true]),
            Err(GraphError::SelfLoop { boat: 0 })
        );
        assert_eq!(
            Graph::new(&[vec![3]], &[true]).unwrap_err().to_string(),
            "boat 1 hears boat 4, which does not exist"
        );
        assert_eq!(
            Graph::new(&[vec![], vec![0, 0]], &[true, false]),
            Err(GraphError::DuplicateNeighbour {
                boat: 1,
                neighbour: 0
            })
        );
    }
}
