//! Scale scenarios: N boats in a lattice formation for the speed-at-scale measurements
//! (docs/performance.md, "At scale"), written as an ordinary config (`flotilla scale-config`).
//!
//! - Formation: boat `i` (0-based) sits in row `r = i / W`, column `c = i % W` of a lattice
//!   `W = ceil(sqrt(N))` wide behind the leader, offset mu_i = (-(r + 1) s, (c - (W - 1) / 2) s, 0)
//!   with spacing `s` (default 2 m: wider than the position barrier k_b = 0.6 m and than the
//!   paper's 1.2 m between neighbouring slots). Offsets are in the earth frame, as the paper's
//!   mu_i (Eq. 45: z1_i = sum_j a_ij (eta_i - eta_j - mu_i + mu_j) + a_i0 (eta_i - eta_d - mu_i)).
//! - Graph (assumption A1): every boat hears up to `D` boats *earlier* in lattice order,
//!   nearest first (the boat ahead, the one to the left, then the diagonals ...), and by default
//!   the (virtual) leader too (`--leader every`); with `--leader first-row` only the first row
//!   hears it. Then every boat past the first row hears the boat straight ahead, which exists
//!   because every row but the last is full, so by induction on rows every boat is reachable
//!   from the leader. Edges only point back in lattice order, so the graph is acyclic.
//!   Why every boat hears the leader by default: the leader is virtual, computed by the bridge
//!   for every boat anyway, so hearing it costs no link; and with poses at 20 Hz the law does
//!   not keep a deep chain inside the barrier: in process (bridge/tests/scale_sampling.rs), a
//!   1000-boat lattice (32 rows) with only the first row hearing the leader breaks the x barrier
//!   at 15.7 s with poses every 20 ms and at 12.1 s every 50 ms (it holds at 1 and 5 ms), the
//!   error growing row by row; with every boat hearing the leader it holds at 50 ms (blf max
//!   0.48). docs/performance.md, "At scale".
//! - Initial poses: the slot at the leader's start eta_d(0) + mu_i plus a fixed perturbation
//!   e_i with |e_i,l| <= delta_l = k_b,l / (2 (1 + 2D)). Then |z1_i,l| <= (a_i0 + 2 D) delta_l
//!   < k_b,l / 2: every boat starts well inside the barrier set (Assumption A5).
//! - System ids: MAVLink has 8-bit system ids, so more than about 250 boats cannot all have
//!   distinct ones. Each boat here has its own UDP endpoint (a simulator port), and ids repeat
//!   every [`SYSID_CYCLE`] boats: the bridge keys boats by (link, sysid), as a deployment with
//!   one radio or network per group of boats would (ids unique per network, not globally).

use std::fmt::Write as _;

use crate::config::{Config, PAPER_TOML};
use crate::control::graph::Graph;

/// Boat system ids cycle through 1..=SYSID_CYCLE (the bridge uses [`BRIDGE_SYSID`]).
pub const SYSID_CYCLE: usize = 240;
/// The bridge's system id in scale configs: above every boat's, not a ground station's.
pub const BRIDGE_SYSID: u8 = 250;

/// Candidate neighbours (row, column) relative to a boat, nearest first; those earlier in
/// lattice order are taken up to the degree bound.
const CANDIDATES: [(i64, i64); 12] = [
    (-1, 0),
    (0, -1),
    (-1, -1),
    (-1, 1),
    (-2, 0),
    (0, -2),
    (-1, -2),
    (-1, 2),
    (-2, -1),
    (-2, 1),
    (-2, -2),
    (-2, 2),
];

/// Largest degree bound the generator accepts.
pub const MAX_DEGREE: usize = CANDIDATES.len();

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct ScaleParams {
    /// Number of boats N (>= 1).
    pub boats: usize,
    /// In-degree bound D among boats (1..=[`MAX_DEGREE`]).
    pub degree: usize,
    /// Telemetry (and force) rate the bridge asks of each boat (Hz).
    pub telemetry_hz: f64,
    /// Lattice spacing s (m).
    pub spacing_m: f64,
    /// Simulator host; boat k (1-based) is `udpout:HOST:SIM_PORT + k - 1`.
    pub host: String,
    /// `flotilla-sim --listen` port of boat 1.
    pub sim_port: u16,
    /// The first `relay_first` boats go through a relay (`latency-probe`) listening on
    /// `relay_port + k - 1` instead of the simulator directly.
    pub relay_first: usize,
    /// Port of the relay for boat 1.
    pub relay_port: u16,
    /// Which boats hear the leader.
    pub leader: LeaderAccess,
}

/// Which boats of the lattice hear the (virtual) leader.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LeaderAccess {
    /// Every boat (no link needed: the bridge computes the leader for every boat).
    Every,
    /// Only the first row: the others follow through the chain of rows ahead.
    FirstRow,
}

impl Default for ScaleParams {
    fn default() -> Self {
        Self {
            boats: 100,
            degree: 2,
            telemetry_hz: 20.0,
            spacing_m: 2.0,
            host: "127.0.0.1".into(),
            sim_port: 14560,
            relay_first: 0,
            relay_port: 24560,
            leader: LeaderAccess::Every,
        }
    }
}

/// Why a scale scenario cannot be generated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScaleError {
    /// No boats.
    #[error("--boats {boats}: must be at least 1")]
    NoBoats {
        /// The number asked for.
        boats: usize,
    },
    /// Degree out of range.
    #[error("--degree {degree}: must be 1..={max}")]
    Degree {
        /// The degree asked for.
        degree: usize,
        /// The largest supported.
        max: usize,
    },
    /// Ports past 65535.
    #[error("{what} port {base} + {boats} boats is past 65535")]
    Ports {
        /// Which port range.
        what: &'static str,
        /// Base port.
        base: u16,
        /// Boats.
        boats: usize,
    },
    /// Bad rate or spacing.
    #[error("{key} = {value}: must be a finite number > 0")]
    NotPositive {
        /// The flag.
        key: &'static str,
        /// Its value.
        value: f64,
    },
}

/// One generated swarm (0-based boat indices).
#[derive(Debug, Clone, PartialEq)]
pub struct ScaleScenario {
    /// Lattice width W.
    pub width: usize,
    /// Formation offsets mu_i (m, m, rad).
    pub offsets: Vec<[f64; 3]>,
    /// Initial poses eta_i(0) (m, m, rad).
    pub initial: Vec<[f64; 3]>,
    /// Boats each boat hears (0-based, earlier in lattice order).
    pub hears: Vec<Vec<usize>>,
    /// Whether each boat hears the leader (the first row).
    pub hears_leader: Vec<bool>,
    /// System ids.
    pub sysids: Vec<u8>,
    /// Endpoint strings.
    pub endpoints: Vec<String>,
}

/// Boat `i`'s (0-based) system id: 1..=[`SYSID_CYCLE`], repeating.
#[must_use]
pub fn sysid_for(i: usize) -> u8 {
    u8::try_from(1 + i % SYSID_CYCLE).expect("SYSID_CYCLE <= 255")
}

/// A fixed pseudo-random number in [-1, 1] for (boat, axis): reproducible perturbations.
fn jitter(i: usize, axis: usize) -> f64 {
    let mut x = (i as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((axis as u64 + 1).wrapping_mul(0xBF58_476D_1CE4_E5B9));
    x ^= x >> 31;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^= x >> 29;
    (x % 2001) as f64 / 1000.0 - 1.0
}

/// Generate the lattice swarm. `k_b` is the barrier (m, m, rad) and `eta_d0` the leader's pose
/// at t = 0, both from the base config.
///
/// # Errors
/// [`ScaleError`] for no boats, a degree out of range, a bad rate or spacing, or ports past
/// 65535.
pub fn lattice(
    p: &ScaleParams,
    k_b: [f64; 3],
    eta_d0: [f64; 3],
) -> Result<ScaleScenario, ScaleError> {
    let n = p.boats;
    if n == 0 {
        return Err(ScaleError::NoBoats { boats: n });
    }
    if !(1..=MAX_DEGREE).contains(&p.degree) {
        return Err(ScaleError::Degree {
            degree: p.degree,
            max: MAX_DEGREE,
        });
    }
    for (key, value) in [
        ("--telemetry-hz", p.telemetry_hz),
        ("--spacing-m", p.spacing_m),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(ScaleError::NotPositive { key, value });
        }
    }
    let port = |what, base: u16, k: usize| -> Result<u16, ScaleError> {
        u16::try_from(usize::from(base) + k).map_err(|_| ScaleError::Ports {
            what,
            base,
            boats: n,
        })
    };
    port("--sim-port", p.sim_port, n - 1)?;
    if p.relay_first > 0 {
        port("--relay-port", p.relay_port, p.relay_first.min(n) - 1)?;
    }
    let width = (1..=n).find(|w| w * w >= n).unwrap_or(n);
    let d = p.degree as f64;
    let delta = k_b.map(|k| k / (2.0 * (1.0 + 2.0 * d)));
    let half = (width as f64 - 1.0) / 2.0;
    let mut s = ScaleScenario {
        width,
        offsets: Vec::with_capacity(n),
        initial: Vec::with_capacity(n),
        hears: Vec::with_capacity(n),
        hears_leader: Vec::with_capacity(n),
        sysids: Vec::with_capacity(n),
        endpoints: Vec::with_capacity(n),
    };
    for i in 0..n {
        let (r, c) = ((i / width) as i64, (i % width) as i64);
        let mu = [
            -(r as f64 + 1.0) * p.spacing_m,
            (c as f64 - half) * p.spacing_m,
            0.0,
        ];
        let initial: [f64; 3] =
            std::array::from_fn(|l| eta_d0[l] + mu[l] + delta[l] * jitter(i, l));
        let hears: Vec<usize> = CANDIDATES
            .iter()
            .filter_map(|&(dr, dc)| {
                let (rr, cc) = (r + dr, c + dc);
                let ok = rr >= 0 && (0..width as i64).contains(&cc);
                let j = (rr * width as i64 + cc) as usize;
                (ok && j < i).then_some(j)
            })
            .take(p.degree)
            .collect();
        s.offsets.push(mu);
        s.initial.push(initial);
        s.hears.push(hears);
        s.hears_leader
            .push(r == 0 || p.leader == LeaderAccess::Every);
        s.sysids.push(sysid_for(i));
        let endpoint = if i < p.relay_first {
            format!(
                "udpout:{}:{}",
                p.host,
                port("--relay-port", p.relay_port, i)?
            )
        } else {
            format!("udpout:{}:{}", p.host, port("--sim-port", p.sim_port, i)?)
        };
        s.endpoints.push(endpoint);
    }
    Ok(s)
}

/// The config text: the paper's scenario, vessel, controller and leader sections (from the
/// embedded config/paper.toml), then one `[[boat]]` per lattice slot and a `[bridge]` table.
///
/// # Errors
/// As [`lattice`].
pub fn config_text(p: &ScaleParams) -> Result<String, ScaleError> {
    let base = Config::paper();
    let k_b = base.controller.gains.k_b;
    let eta_d0 = base.leader.sample(0.0).eta_d;
    let s = lattice(p, [k_b.x, k_b.y, k_b.z], [eta_d0.x, eta_d0.y, eta_d0.z])?;
    let head = PAPER_TOML
        .split("# One [[boat]] table")
        .next()
        .unwrap_or(PAPER_TOML);
    let head = head.replacen(
        "# The paper's Section 5 scenario",
        "# Generated by `flotilla scale-config` (bridge/src/scale.rs): a lattice swarm for the \
         scale measurements\n# (docs/performance.md). Every section but [[boat]] and [bridge] \
         is copied from config/paper.toml:\n# The paper's Section 5 scenario",
        1,
    );
    let mut out = String::with_capacity(head.len() + 260 * p.boats);
    out.push_str(&head);
    let _ = writeln!(
        out,
        "# {} boats, lattice {} wide, spacing {} m, in-degree <= {}; sysids repeat every {} \
         boats (one endpoint per boat: the bridge keys boats by link and sysid).\n",
        p.boats, s.width, p.spacing_m, p.degree, SYSID_CYCLE
    );
    let f = |v: &[f64; 3]| format!("[{:?}, {:?}, {:?}]", v[0], v[1], v[2]);
    for i in 0..p.boats {
        let hears: Vec<String> = s.hears[i].iter().map(|j| (j + 1).to_string()).collect();
        let _ = writeln!(
            out,
            "[[boat]]\nname = \"boat{}\"\nhears_leader = {}\nhears = [{}]\noffset = {}\n\
             initial = {}\nsysid = {}\nendpoint = \"{}\"\n",
            i + 1,
            s.hears_leader[i],
            hears.join(", "),
            f(&s.offsets[i]),
            f(&s.initial[i]),
            s.sysids[i],
            s.endpoints[i],
        );
    }
    let _ = writeln!(
        out,
        "[bridge]\nsysid = {BRIDGE_SYSID}\norigin_lat_deg = -35.363262\norigin_lon_deg = 149.165237\n\
         telemetry_rate_hz = {:?}\nposition_timeout_s = 0.5\non_boat_lost = \"continue\"\ngcs = []",
        p.telemetry_hz
    );
    Ok(out)
}

/// Largest in-degree among boats (edges from other boats; the leader not counted).
#[must_use]
pub fn max_in_degree(graph: &Graph) -> usize {
    (0..graph.len())
        .map(|i| graph.links(i).neighbours.len())
        .max()
        .unwrap_or(0)
}

/// Arguments of `flotilla scale-config`.
#[derive(Debug, Clone, clap::Args)]
pub struct ScaleConfigArgs {
    /// Number of boats.
    #[arg(long)]
    pub boats: usize,
    /// In-degree bound: each boat hears up to this many boats earlier in the lattice.
    #[arg(long, default_value_t = 2)]
    pub degree: usize,
    /// Telemetry and force rate the bridge asks of each boat (Hz).
    #[arg(long, default_value_t = 20.0)]
    pub telemetry_hz: f64,
    /// Lattice spacing (m).
    #[arg(long, default_value_t = 2.0)]
    pub spacing_m: f64,
    /// Host of the simulator (and relay).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// `flotilla-sim --listen` port of boat 1 (boat k on this + k - 1).
    #[arg(long, default_value_t = 14560)]
    pub sim_port: u16,
    /// Send the first K boats through `latency-probe` (tests/src/bin) instead.
    #[arg(long, default_value_t = 0)]
    pub relay_first: usize,
    /// `latency-probe --listen` port of boat 1.
    #[arg(long, default_value_t = 24560)]
    pub relay_port: u16,
    /// Which boats hear the virtual leader: `every` (default) or `first-row`.
    #[arg(long, value_enum, default_value_t = LeaderAccess::Every)]
    pub leader: LeaderAccess,
}

/// Run `flotilla scale-config`: the config on stdout, checked by the config's own validation.
///
/// # Errors
/// Bad flags, or a generated config that the validation refuses (a bug).
pub fn run_scale_config(args: ScaleConfigArgs) -> anyhow::Result<()> {
    let p = ScaleParams {
        boats: args.boats,
        degree: args.degree,
        telemetry_hz: args.telemetry_hz,
        spacing_m: args.spacing_m,
        host: args.host,
        sim_port: args.sim_port,
        relay_first: args.relay_first,
        relay_port: args.relay_port,
        leader: args.leader,
    };
    let text = config_text(&p)?;
    Config::from_toml_str(&text, "scale-config (generated)")
        .map_err(|e| anyhow::anyhow!("generated config refused (a bug): {e}"))?;
    print!("{text}");
    Ok(())
}

/// One row of `tests/scale/measure.sh`'s results.csv, as plotted.
#[derive(Debug, Clone, PartialEq)]
pub struct GrowthRow {
    /// Boats N.
    pub boats: usize,
    /// Degree bound D.
    pub degree: usize,
    /// Bridge CPU per setpoint sent (us): CPU time over the window / setpoints in it.
    pub cpu_per_setpoint_us: f64,
    /// Inside latency p50 (us).
    pub p50_us: f64,
    /// Inside latency p99 (us).
    pub p99_us: f64,
}

/// Read results.csv (columns `boats`, `degree`, `bridge_cpu_cores`, `window_s`, `in_samples`,
/// `in_p50_us`, `in_p99_us`; others ignored).
///
/// # Errors
/// The file cannot be read or a column is missing or not a number.
pub fn read_growth(path: &std::path::Path) -> anyhow::Result<Vec<GrowthRow>> {
    use anyhow::Context as _;
    let mut r = csv::Reader::from_path(path).with_context(|| path.display().to_string())?;
    let header = r.headers()?.clone();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .with_context(|| format!("{}: no column {name}", path.display()))
    };
    let (b, d, cpu, w, n, p50, p99) = (
        col("boats")?,
        col("degree")?,
        col("bridge_cpu_cores")?,
        col("window_s")?,
        col("in_samples")?,
        col("in_p50_us")?,
        col("in_p99_us")?,
    );
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec?;
        let f = |i: usize| -> anyhow::Result<f64> {
            rec.get(i)
                .unwrap_or("")
                .parse::<f64>()
                .with_context(|| format!("{}: bad number in {rec:?}", path.display()))
        };
        rows.push(GrowthRow {
            boats: f(b)? as usize,
            degree: f(d)? as usize,
            cpu_per_setpoint_us: f(cpu)? * f(w)? / f(n)?.max(1.0) * 1e6,
            p50_us: f(p50)?,
            p99_us: f(p99)?,
        });
    }
    Ok(rows)
}

/// A plotted quantity: legend suffix, value of a row, dashed.
type Series<'a> = (&'a str, &'a dyn Fn(&GrowthRow) -> f64, bool);

/// Two panels against N (log axes), one line per degree: bridge CPU per setpoint, and the
/// inside latency p50 (solid) and p99 (dashed).
///
/// # Errors
/// The PNG cannot be drawn or written.
pub fn plot_growth(rows: &[GrowthRow], path: &std::path::Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    static FONT_ONCE: std::sync::Once = std::sync::Once::new();
    FONT_ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
    let mut degrees: Vec<usize> = rows.iter().map(|r| r.degree).collect();
    degrees.sort_unstable();
    degrees.dedup();
    let colours = [RED, BLUE, GREEN, MAGENTA, CYAN, BLACK];
    let line = |d: usize, f: &dyn Fn(&GrowthRow) -> f64| -> Vec<(f64, f64)> {
        let mut v: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r.degree == d)
            .map(|r| (r.boats as f64, f(r)))
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    };
    let n_max = rows.iter().map(|r| r.boats).max().unwrap_or(10) as f64 * 1.5;
    let n_min = rows.iter().map(|r| r.boats).min().unwrap_or(10) as f64 / 1.5;
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    let draw = |area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
                title: &str,
                ylabel: &str,
                series: &[Series]|
     -> anyhow::Result<()> {
        let ys: Vec<f64> = series
            .iter()
            .flat_map(|(_, f, _)| rows.iter().map(*f))
            .filter(|y| *y > 0.0)
            .collect();
        let y_max = ys.iter().copied().fold(1.0, f64::max) * 2.0;
        let y_min = ys.iter().copied().fold(f64::INFINITY, f64::min).min(y_max) / 2.0;
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((n_min..n_max).log_scale(), (y_min..y_max).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("boats N")
            .y_desc(ylabel)
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, d) in degrees.iter().enumerate() {
            let c = colours[k % colours.len()];
            for (name, f, dashed) in series {
                let pts = line(*d, *f);
                let label = format!("D = {d}{name}");
                let style = c.stroke_width(2);
                if *dashed {
                    chart
                        .draw_series(DashedLineSeries::new(pts.clone(), 6, 4, style))?
                        .label(label)
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                        });
                } else {
                    chart
                        .draw_series(LineSeries::new(pts.clone(), style))?
                        .label(label)
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                        });
                }
                chart.draw_series(pts.iter().map(|p| Circle::new(*p, 3, c.filled())))?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()?;
        Ok(())
    };
    draw(
        &panels[0],
        "bridge CPU per setpoint sent",
        "CPU us per boat and tick",
        &[("", &|r: &GrowthRow| r.cpu_per_setpoint_us, false)],
    )?;
    draw(
        &panels[1],
        "pose-to-setpoint latency inside the bridge",
        "us (p50 solid, p99 dashed)",
        &[
            (" p50", &|r: &GrowthRow| r.p50_us, false),
            (" p99", &|r: &GrowthRow| r.p99_us, true),
        ],
    )?;
    root.present()?;
    Ok(())
}

/// Arguments of `flotilla scale-plot`.
#[derive(Debug, Clone, clap::Args)]
pub struct ScalePlotArgs {
    /// results.csv written by tests/scale/measure.sh.
    #[arg(long)]
    pub results: std::path::PathBuf,
    /// The PNG to write.
    #[arg(long)]
    pub out: std::path::PathBuf,
}

/// Run `flotilla scale-plot`: the cost-growth PNG, and the table on stdout.
///
/// # Errors
/// The results cannot be read or the PNG written.
pub fn run_scale_plot(args: ScalePlotArgs) -> anyhow::Result<()> {
    let rows = read_growth(&args.results)?;
    plot_growth(&rows, &args.out)?;
    println!("| boats | degree | CPU us per setpoint | p50 us | p99 us |");
    println!("|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {} | {:.1} | {:.1} | {:.1} |",
            r.boats, r.degree, r.cpu_per_setpoint_us, r.p50_us, r.p99_us
        );
    }
    Ok(())
}
