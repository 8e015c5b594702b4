//! A recorded swarm trajectory: what the in-process runner logs and what `flotilla demo` can
//! rebuild from telemetry, so that metrics and plots come from the same data either way.

use std::io::{self, Write};

use nalgebra::Vector3;

type Vec3 = Vector3<f64>;

/// One boat at one instant. Frames and units as in `docs/frames-and-units.md`: `eta` earth
/// frame (m, m, rad), `nu` body frame (m/s, m/s, rad/s), forces body frame (N, N, N m).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BoatSample {
    /// True (or measured) pose.
    pub eta: Vec3,
    /// True velocity, when known (simulation).
    pub nu: Option<Vec3>,
    /// The observer's velocity estimate.
    pub nu_hat: Vec3,
    /// Applied force (after saturation).
    pub tau: Vec3,
    /// Commanded force before saturation, when known.
    pub tau_cmd: Option<Vec3>,
    /// First error of Eq. 45.
    pub z1: Vec3,
    /// True lumped function `f` of `Mbar nu_dot = tau - f`, when known (simulation).
    pub f: Option<Vec3>,
    /// The network's estimate `W_hat^T h`.
    pub f_hat: Vec3,
}

/// Samples of every boat at common times, with what is needed to judge them.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Boat names, in order.
    pub names: Vec<String>,
    /// Formation offsets mu (m, m, rad).
    pub offsets: Vec<Vec3>,
    /// Barrier widths k_b (m, m, rad).
    pub k_b: Vec3,
    /// Actuator limits (N, N, N m), the tightest over the boats.
    pub tau_limit: Vec3,
    /// "proposed" or "nadsc".
    pub law: String,
    /// Actuator limits on.
    pub saturated: bool,
    /// RBF network on.
    pub network: bool,
    /// Controller call period (s) of the run that produced it.
    pub step_s: f64,
    /// Sample times (s).
    pub time_s: Vec<f64>,
    /// The leader's pose eta_d at each sample time.
    pub reference: Vec<Vec3>,
    /// `boats[i][k]`: boat i at `time_s[k]`.
    pub boats: Vec<Vec<BoatSample>>,
}

impl Trajectory {
    /// An empty trajectory with room for `capacity` samples per boat (no allocation until
    /// then).
    #[allow(clippy::too_many_arguments)]
    pub fn with_capacity(
        names: Vec<String>,
        offsets: Vec<Vec3>,
        k_b: Vec3,
        tau_limit: Vec3,
        law: &str,
        saturated: bool,
        network: bool,
        step_s: f64,
        capacity: usize,
    ) -> Self {
        let n = names.len();
        Self {
            names,
            offsets,
            k_b,
            tau_limit,
            law: law.to_owned(),
            saturated,
            network,
            step_s,
            time_s: Vec::with_capacity(capacity),
            reference: Vec::with_capacity(capacity),
            boats: (0..n).map(|_| Vec::with_capacity(capacity)).collect(),
        }
    }

    /// Number of boats.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// Whether it has no boats.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Number of sample times.
    pub fn samples(&self) -> usize {
        self.time_s.len()
    }

    /// Append one instant.
    ///
    /// # Panics
    /// If `samples` does not have one entry per boat.
    pub fn push(&mut self, time_s: f64, eta_d: Vec3, samples: &[BoatSample]) {
        assert_eq!(samples.len(), self.boats.len(), "one sample per boat");
        self.time_s.push(time_s);
        self.reference.push(eta_d);
        for (log, s) in self.boats.iter_mut().zip(samples) {
            log.push(*s);
        }
    }

    /// Tracking error of boat `i` at sample `k`: `eta - eta_d - mu`, heading wrapped.
    pub fn tracking_error(&self, i: usize, k: usize) -> Vec3 {
        let e = self.boats[i][k].eta - self.reference[k] - self.offsets[i];
        Vec3::new(e.x, e.y, wrap_pi(e.z))
    }

    /// Write as CSV: one row per sample time; columns `t_s`, the leader's pose, then per boat
    /// (1-based `bN_`) eta, nu, nu_hat, tau, z1, f, f_hat (empty cells where unknown).
    ///
    /// # Errors
    /// Any write error.
    pub fn write_csv<W: Write>(&self, out: W) -> io::Result<()> {
        let mut w = io::BufWriter::with_capacity(1 << 20, out);
        write!(w, "t_s,eta_d_x_m,eta_d_y_m,eta_d_psi_rad")?;
        let groups: [(&str, [&str; 3]); 7] = [
            ("", ["x_m", "y_m", "psi_rad"]),
            ("", ["u_mps", "v_mps", "r_radps"]),
            ("hat_", ["u_mps", "v_mps", "r_radps"]),
            ("tau_", ["u_n", "v_n", "r_nm"]),
            ("z1_", ["x_m", "y_m", "psi_rad"]),
            ("f_", ["u_n", "v_n", "r_nm"]),
            ("f_hat_", ["u_n", "v_n", "r_nm"]),
        ];
        for i in 0..self.len() {
            for (prefix, cols) in &groups {
                for c in cols {
                    write!(w, ",b{}_{prefix}{c}", i + 1)?;
                }
            }
        }
        writeln!(w)?;
        let put = |w: &mut io::BufWriter<W>, v: Option<&Vec3>| -> io::Result<()> {
            match v {
                Some(v) => write!(w, ",{:.7e},{:.7e},{:.7e}", v.x, v.y, v.z),
                None => write!(w, ",,,"),
            }
        };
        for k in 0..self.samples() {
            write!(w, "{:.6}", self.time_s[k])?;
            put(&mut w, Some(&self.reference[k]))?;
            for b in &self.boats {
                let s = &b[k];
                put(&mut w, Some(&s.eta))?;
                put(&mut w, s.nu.as_ref())?;
                put(&mut w, Some(&s.nu_hat))?;
                put(&mut w, Some(&s.tau))?;
                put(&mut w, Some(&s.z1))?;
                put(&mut w, s.f.as_ref())?;
                put(&mut w, Some(&s.f_hat))?;
            }
            writeln!(w)?;
        }
        w.flush()
    }
}

/// Wrap an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}
