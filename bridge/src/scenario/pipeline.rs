//! The scenario's stepping loop, on one thread or as a pipeline of threads.
//!
//! At step k a boat needs its neighbours' poses of step k and their `nu_hat` of step k - 1,
//! nothing newer. So where the graph lets the boats be split into stages, each stage hearing
//! only boats of its own or earlier stages (a directed acyclic graph, such as the paper's chain
//! 1 -> 2 -> ... -> 6 and 1 -> 6, or the scale lattice), the stages run one behind the other on
//! their own threads: stage 0 steps its boats over a block of steps and hands the block on;
//! stage 1 steps its boats over the same block, reading stage 0's poses and estimates from it,
//! and the leader's state at each step, which stage 0 samples once for every stage.
//! Each stage sums up its own boats' figures over the block ([`BoatAcc`]). The last stage
//! hands each block back to the first, which, before it fills the block again, merges the
//! figures, computes what needs every boat at once (the separation) and writes the log: the
//! first stage is the one with time to spare (in the paper's graph the last stage's boats hear
//! four boats, the first's two), so it takes that work. A stage needs nothing from a later
//! one but free blocks, so the threads meet once per block (32 steps for the paper), not at
//! every step. Each boat's controller, plant and figures go through the same operations on the
//! same inputs in the same order whatever the stages, so the results are bit-for-bit the same
//! for any number of them (tested), one included.
//!
//! Stages are cut from a topological order of the graph (Kahn's algorithm, lowest boat first);
//! boats on a cycle of the graph, and every boat hearing one, go into the last stage. A graph
//! that is one cycle runs on one thread.
//!
//! Blocks circulate as indices over bounded channels; a block's buffers are sized once, so the
//! loop allocates nothing per step. Up to 32 blocks circulate (about 2 MB, [`block_count`]), so
//! that a stage whose core is taken for a moment does not stop the others at once, and a
//! stage with a core of its own polls for its next block for a while before it sleeps
//! ([`next_block`]): a run then wakes a sleeping thread a few dozen times, not thousands. A
//! two-thread runner that met at every step was tried earlier and gained nothing
//! (docs/performance.md).

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::mpsc::{sync_channel, Receiver, RecvError, SyncSender, TryRecvError};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use flotilla_sim::physics::Vessel;
use indicatif::ProgressBar;

use super::isa::Isa;
use super::metrics::BoatAcc;
use super::{wrap_pi, BoatSample, MetricsAccumulator, Trajectory, Vec3};
use crate::control::{Graph, Reference, ReferencePath, Rot, RunningSwarm, Swarm, SwarmError};

/// Steps per block for `n` boats: at most 32 steps and about 2048 boat-steps (540 KB). Blocks
/// of 4 to 32 steps got faster with size, 64 to 512 were no faster than 32
/// (docs/performance.md).
fn block_steps(n: usize) -> usize {
    (2048 / n.max(1)).clamp(1, 32)
}

/// Blocks in circulation for `stages` stages of blocks of `bytes` bytes: as many as fit in
/// about 2 MB, at least two more than the stages and at most 32. The first stage can run that
/// many blocks, less one, ahead of the last, so a stage that is held up (its core taken for a
/// moment) does not stop the others at once: 32 blocks of the paper's 32 steps are about
/// 1.5 ms of stepping. At 1000 boats (540 KB blocks) this is the old `stages + 2`, and so is it
/// for one stage, which has nothing to run ahead of.
fn block_count(stages: usize, bytes: usize) -> usize {
    let lo = stages + 2;
    if stages <= 1 {
        return lo;
    }
    (BLOCKS_BYTES / bytes.max(1)).clamp(lo, lo.max(32))
}

/// The memory [`block_count`] fills with blocks.
const BLOCKS_BYTES: usize = 2 << 20;

/// How long a stage waits for its next block by polling before it sleeps, when every stage has
/// a core of its own. A stage that sleeps at every block hand-off pays a wake-up each time
/// (thousands per paper run, and on a virtual machine a woken virtual CPU may wait for the host
/// first); one block of the paper is about 60-100 us of stepping. 50 us and 200 us measured the
/// same (docs/performance.md); the shorter wastes less where another process wants the core.
const POLL_BEFORE_SLEEP: Duration = Duration::from_micros(50);

/// The next block from `input`: polled for up to `poll`, then waited for.
fn next_block(input: &Receiver<usize>, poll: Duration) -> Result<usize, RecvError> {
    if !poll.is_zero() {
        let t0 = Instant::now();
        loop {
            // A few polls between clock reads.
            for _ in 0..64 {
                match input.try_recv() {
                    Ok(id) => return Ok(id),
                    Err(TryRecvError::Disconnected) => return Err(RecvError),
                    Err(TryRecvError::Empty) => std::hint::spin_loop(),
                }
            }
            if t0.elapsed() >= poll {
                break;
            }
        }
    }
    input.recv()
}

/// Split the boats into at most `threads` stages, each hearing only boats of its own or earlier
/// stages, members ascending. Boats are taken in a topological order of `graph` (lowest
/// ready boat first) and cut into equal runs; boats on a cycle, or hearing one, join the last
/// stage. Always at least one stage (for at least one boat), never an empty one.
pub fn stages(graph: &Graph, threads: usize) -> Vec<Vec<usize>> {
    let n = graph.len();
    if n == 0 {
        return Vec::new();
    }
    let threads = threads.clamp(1, n);
    let mut unheard = vec![0usize; n];
    let mut heard_by = vec![Vec::new(); n];
    for (i, count) in unheard.iter_mut().enumerate() {
        for &(j, _) in &graph.links(i).neighbours {
            *count += 1;
            heard_by[j].push(i);
        }
    }
    let mut ready: BinaryHeap<Reverse<usize>> =
        (0..n).filter(|&i| unheard[i] == 0).map(Reverse).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(Reverse(j)) = ready.pop() {
        order.push(j);
        for &i in &heard_by[j] {
            unheard[i] -= 1;
            if unheard[i] == 0 {
                ready.push(Reverse(i));
            }
        }
    }
    let per = n.div_ceil(threads);
    let mut out: Vec<Vec<usize>> = Vec::with_capacity(threads);
    let mut placed = vec![false; n];
    for chunk in order.chunks(per).take(threads - 1) {
        // A run is a stage only if boats remain for the last one.
        if out.iter().map(Vec::len).sum::<usize>() + chunk.len() == n {
            break;
        }
        for &i in chunk {
            placed[i] = true;
        }
        out.push(chunk.to_vec());
    }
    out.push((0..n).filter(|&i| !placed[i]).collect());
    for s in &mut out {
        s.sort_unstable();
    }
    out
}

/// What one stage publishes per boat and step for the later stages.
#[derive(Debug, Clone, Copy)]
struct Heard {
    /// The pose measured at the step.
    eta: Vec3,
    /// `nu_hat` of the previous step.
    nu_hat: Vec3,
    /// `Rot::new(eta.z)`.
    rot: Rot,
}

/// One block of steps: for every step a row of `n` entries per table.
#[derive(Debug)]
struct Block {
    first_k: usize,
    /// Steps in the block (the last one is the failed step if `stop` is set).
    len: usize,
    /// The leader's state at each step, sampled by the first stage (the later stages and the
    /// sink read it here instead of sampling the path again).
    references: Vec<Reference>,
    heard: Vec<Heard>,
    samples: Vec<BoatSample>,
    /// Per boat, its figures over the block's steps (accumulated by its own stage).
    figures: Vec<BoatAcc>,
    /// The first failure so far: its step and the lowest failing boat at that step.
    stop: Option<(usize, SwarmError)>,
    /// Every stage has stepped the block and the sink has not been fed it yet.
    stepped: bool,
}

/// A stage: some boats, their controllers and plants.
struct Stage {
    running: RunningSwarm,
    /// The members' plants and nominal inertias, in the members' order.
    vessels: Vec<Vessel>,
    mbars: Vec<nalgebra::Matrix3<f64>>,
    /// Boats of earlier stages that a member hears.
    heard: Vec<usize>,
    /// One entry per boat of the swarm (members and the boats in `heard` are used).
    etas: Vec<Vec3>,
    nu_hats: Vec<Vec3>,
    /// `Rot::new(etas[j].z)`, for the same entries.
    rots: Vec<Rot>,
}

impl Stage {
    /// Step `k`: measure the members, read what they hear from earlier stages in `heard`,
    /// step their controllers and (unless `last`) their plants, and write their entries of
    /// `heard` (also on failure) and `samples`.
    #[inline(always)]
    fn step(
        &mut self,
        reference: &Reference,
        dt_s: f64,
        last: bool,
        heard: &mut [Heard],
        samples: &mut [BoatSample],
    ) -> Result<(), SwarmError> {
        let members = self.running.members();
        for (&i, v) in members.iter().zip(&self.vessels) {
            let eta = measured(v);
            self.etas[i] = eta;
            self.rots[i] = measured_rot(v, &eta);
        }
        for &j in &self.heard {
            self.etas[j] = heard[j].eta;
            self.nu_hats[j] = heard[j].nu_hat;
            self.rots[j] = heard[j].rot;
        }
        let result = self
            .running
            .step_part_inline(
                &self.etas,
                Some(&self.rots),
                &mut self.nu_hats,
                reference,
                dt_s,
            )
            .map(|_| ());
        let members = self.running.members();
        for &i in members {
            heard[i] = Heard {
                eta: self.etas[i],
                nu_hat: self.nu_hats[i],
                rot: self.rots[i],
            };
        }
        result?;
        let outputs = self.running.outputs();
        for (m, ((&i, v), out)) in members
            .iter()
            .zip(self.vessels.iter_mut())
            .zip(outputs)
            .enumerate()
        {
            let state = *v.state();
            let f = v.lumped_force_for(&self.mbars[m]);
            // The last row is only measured: the run ends at t = duration.
            let tau = if last {
                v.params().saturate(&out.tau)
            } else {
                v.step_inline(&out.tau, dt_s)
            };
            samples[i] = BoatSample {
                eta: state.eta,
                nu: Some(state.nu),
                nu_hat: out.nu_hat,
                tau,
                tau_cmd: Some(out.tau_cmd),
                z1: out.z1,
                f: Some(f),
                f_hat: out.f_hat,
            };
        }
        Ok(())
    }
}

/// A plant's pose as its telemetry gives it: heading wrapped to (-pi, pi].
#[inline(always)]
pub(super) fn measured(v: &Vessel) -> Vec3 {
    let e = v.state().eta;
    Vec3::new(e.x, e.y, wrap_pi(e.z))
}

/// `Rot::new(eta.z)` for `eta = measured(v)`: the plant's own sine and cosine of its heading
/// where the telemetry's heading is the plant's (inside (-pi, pi]), else worked out.
#[inline(always)]
fn measured_rot(v: &Vessel, eta: &Vec3) -> Rot {
    if eta.z.to_bits() == v.state().eta.z.to_bits() {
        let (s, c) = v.heading_sin_cos();
        let r = Rot { c, s };
        debug_assert_eq!(r, Rot::new(eta.z));
        r
    } else {
        Rot::new(eta.z)
    }
}

/// The run's outputs, fed by the first stage: metrics, log, progress.
pub(super) struct Sink<'a> {
    pub acc: &'a mut MetricsAccumulator,
    pub trajectory: &'a mut Trajectory,
    pub bar: &'a ProgressBar,
    pub bar_every: usize,
    pub log_every: usize,
}

/// The run's fixed inputs.
pub(super) struct Plan<'a> {
    pub swarm: &'a Swarm,
    pub leader: &'a ReferencePath,
    /// The boats' first measured poses.
    pub eta0: &'a [Vec3],
    pub vessels: Vec<Vessel>,
    pub mbars: Vec<nalgebra::Matrix3<f64>>,
    pub steps: usize,
    pub dt_s: f64,
    /// The instruction set to step on; must be [`Isa::available`].
    pub isa: Isa,
}

/// How a stepping loop ended.
#[derive(Debug)]
pub(super) struct Ended {
    /// The last step fed to the metrics.
    pub k_done: usize,
    /// Why it stopped before `steps`, if it did.
    pub stop_reason: Option<String>,
}

fn lock(m: &Mutex<Block>) -> MutexGuard<'_, Block> {
    // A block is only poisoned if a stage panicked, and then the run is over anyway.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Step steps 0..=plan.steps on up to `threads` threads (see the module documentation).
///
/// # Errors
/// A stage's boats cannot be started ([`Swarm::start_part`]).
pub(super) fn run(plan: Plan<'_>, threads: usize, sink: Sink<'_>) -> Result<Ended, SwarmError> {
    // `step_block`'s `unsafe` call rests on this (`scenario::run` refuses the others).
    assert!(
        plan.isa.available(),
        "{} is not available on this processor",
        plan.isa
    );
    let n = plan.eta0.len();
    let parts = stages(&plan.swarm.params().graph, threads);
    let mut stage_of = vec![0; n];
    for (s, members) in parts.iter().enumerate() {
        for &i in members {
            stage_of[i] = s;
        }
    }
    let mut vessels: Vec<Option<Vessel>> = plan.vessels.into_iter().map(Some).collect();
    let mut built = Vec::with_capacity(parts.len());
    for (s, members) in parts.iter().enumerate() {
        let running = plan.swarm.start_part(plan.eta0, members)?;
        let mut heard: Vec<usize> = members
            .iter()
            .flat_map(|&i| plan.swarm.params().graph.links(i).neighbours.iter())
            .map(|&(j, _)| j)
            .filter(|&j| stage_of[j] != s)
            .collect();
        heard.sort_unstable();
        heard.dedup();
        debug_assert!(heard.iter().all(|&j| stage_of[j] < s));
        built.push(Stage {
            running,
            vessels: members.iter().filter_map(|&i| vessels[i].take()).collect(),
            mbars: members.iter().map(|&i| plan.mbars[i]).collect(),
            heard,
            etas: plan.eta0.to_vec(),
            nu_hats: vec![Vec3::zeros(); n],
            rots: plan.eta0.iter().map(|e| Rot::new(e.z)).collect(),
        });
    }
    let b = block_steps(n);
    let block_bytes = b * n * (std::mem::size_of::<Heard>() + std::mem::size_of::<BoatSample>())
        + b * std::mem::size_of::<Reference>()
        + n * std::mem::size_of::<BoatAcc>();
    let count = block_count(built.len(), block_bytes);
    // Poll only where no stage waits for a core that a polling one holds.
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let poll = if built.len() > 1 && built.len() <= cores {
        POLL_BEFORE_SLEEP
    } else {
        Duration::ZERO
    };
    let blocks: Vec<Mutex<Block>> = (0..count)
        .map(|_| {
            Mutex::new(Block {
                first_k: 0,
                len: 0,
                references: vec![Reference::default(); b],
                heard: vec![
                    Heard {
                        eta: Vec3::zeros(),
                        nu_hat: Vec3::zeros(),
                        rot: Rot::new(0.0),
                    };
                    b * n
                ],
                samples: vec![BoatSample::default(); b * n],
                figures: vec![BoatAcc::new(); n],
                stop: None,
                stepped: false,
            })
        })
        .collect();
    // Channel s carries block indices into stage s; the last stage returns them to channel 0.
    let (mut txs, mut rxs): (Vec<_>, Vec<_>) = (0..built.len())
        .map(|_| sync_channel::<usize>(count))
        .map(|(t, r)| (Some(t), Some(r)))
        .unzip();
    for id in 0..count {
        if let Some(t) = &txs[0] {
            let _ = t.send(id);
        }
    }
    let env = Env {
        leader: plan.leader,
        offsets: sink.acc.offsets().to_vec(),
        k_b: *sink.acc.k_b(),
        blocks: &blocks,
        steps: plan.steps,
        dt_s: plan.dt_s,
        block_steps: b,
        n,
        poll,
        isa: plan.isa,
    };
    let stages_used = built.len();
    let ended = std::thread::scope(|scope| {
        let mut built = built.into_iter();
        let mut first = built.next().expect("at least one stage");
        for (s, mut stage) in built.enumerate().map(|(s, st)| (s + 1, st)) {
            let input = rxs[s].take().expect("one receiver per stage");
            let output = if s + 1 == stages_used {
                txs[0].take().expect("the return channel")
            } else {
                txs[s + 1].clone().expect("one sender per stage")
            };
            let role = Role {
                first: false,
                last: s + 1 == stages_used,
            };
            let env = &env;
            std::thread::Builder::new()
                .name(format!("stage{s}"))
                .spawn_scoped(scope, move || {
                    env.stage_loop(&mut stage, role, &input, &output, None);
                })
                .expect("spawning a stage thread");
        }
        let input = rxs[0].take().expect("one receiver per stage");
        // One stage: it hands blocks back to itself.
        let output = if stages_used == 1 {
            txs[0].take().expect("the return channel")
        } else {
            txs[1].clone().expect("one sender per stage")
        };
        // The other stages' own ends go now, so every stage sees its neighbours leave.
        txs.clear();
        let role = Role {
            first: true,
            last: stages_used == 1,
        };
        let mut sink = sink;
        let end = env.stage_loop(&mut first, role, &input, &output, Some(&mut sink));
        drop(input);
        drop(output);
        end
    });
    Ok(ended)
}

/// What every stage shares.
struct Env<'a> {
    leader: &'a ReferencePath,
    /// The boats' offsets and the barrier widths, for the per-boat figures.
    offsets: Vec<Vec3>,
    k_b: Vec3,
    blocks: &'a [Mutex<Block>],
    steps: usize,
    dt_s: f64,
    block_steps: usize,
    n: usize,
    /// How long a stage polls for its next block before it sleeps ([`next_block`]).
    poll: Duration,
    isa: Isa,
}

/// Where a stage stands in the pipeline: the first fills blocks and feeds the sink with the
/// blocks the last hands back; one stage is both.
#[derive(Debug, Clone, Copy)]
struct Role {
    first: bool,
    last: bool,
}

impl Env<'_> {
    /// Add a block's per-boat figures to the metrics: the stages' block figures, boat by
    /// boat, or, if the run stops inside the block, the samples of the steps before the
    /// failure one by one (an earlier stage's figures run past the step where a later stage
    /// failed).
    fn add_figures(&self, block: &Block, acc: &mut MetricsAccumulator) {
        let n = self.n;
        match &block.stop {
            None => {
                for (i, f) in block.figures.iter().enumerate() {
                    acc.merge_boat(i, f);
                }
            }
            Some((ks, _)) => {
                for k in block.first_k..*ks {
                    let s = k - block.first_k;
                    let t_s = k as f64 * self.dt_s;
                    let eta_d = block.references[s].eta_d;
                    acc.push_boats(t_s, &eta_d, &block.samples[s * n..(s + 1) * n]);
                }
            }
        }
    }

    /// Feed a block that every stage has stepped to the sink: what needs every boat at once
    /// (the separation, from the poses, over the block's steps at once) and the log rows, up
    /// to the failed step if the block has one; then the block's per-boat figures. True if the
    /// run ends with this block.
    fn feed(&self, block: &Block, sink: &mut Sink<'_>, ended: &mut Ended) -> bool {
        let n = self.n;
        let fed_to = match &block.stop {
            Some((ks, _)) => *ks,
            None => block.first_k + block.len,
        };
        if fed_to > block.first_k {
            let steps = fed_to - block.first_k;
            let t_last = (fed_to - 1) as f64 * self.dt_s;
            sink.acc
                .push_swarm_rows(t_last, steps, &block.heard[..steps * n], |h| &h.eta);
            ended.k_done = fed_to - 1;
        }
        // The logged and shown steps only (a division per block, not two per step).
        let first_log = block.first_k.next_multiple_of(sink.log_every);
        for k in (first_log..fed_to).step_by(sink.log_every) {
            let s = k - block.first_k;
            let eta_d = block.references[s].eta_d;
            let t_s = k as f64 * self.dt_s;
            sink.trajectory
                .push(t_s, eta_d, &block.samples[s * n..(s + 1) * n]);
        }
        let first_bar = block.first_k.next_multiple_of(sink.bar_every);
        for k in (first_bar..fed_to).step_by(sink.bar_every) {
            sink.bar.set_position(k as u64);
        }
        self.add_figures(block, sink.acc);
        if let Some((k, e)) = &block.stop {
            ended.stop_reason = Some(format!("t = {:.3} s: {e}", *k as f64 * self.dt_s));
            return true;
        }
        block.first_k + block.len > self.steps
    }

    /// Step `stage`'s boats over `block`'s steps, on the instruction set chosen for the run
    /// ([`Isa`]); the steps done (the block's length, or up to the failed step).
    fn step_block(&self, stage: &mut Stage, first: bool, block: &mut Block) -> usize {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::X86_64V3 => {
                // SAFETY: `run` takes `Isa::X86_64V3` only where the processor has AVX2 and FMA
                // (it asserts `Isa::available`, checked at run time), the features
                // `step_block_v3` is compiled for.
                #[allow(unsafe_code)]
                unsafe {
                    self.step_block_v3(stage, first, block)
                }
            }
            _ => self.step_block_portable(stage, first, block),
        }
    }

    /// [`Env::step_block_body`] for the build's own instruction set.
    #[inline(never)]
    fn step_block_portable(&self, stage: &mut Stage, first: bool, block: &mut Block) -> usize {
        self.step_block_body(stage, first, block)
    }

    /// [`Env::step_block_body`] compiled for x86-64-v3 (the whole step is inlined into it).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    fn step_block_v3(&self, stage: &mut Stage, first: bool, block: &mut Block) -> usize {
        self.step_block_body(stage, first, block)
    }

    /// The steps of one block, inlined into each instruction set's copy. The `first` stage
    /// samples the leader's path for the block's steps; the others read it from the block.
    #[inline(always)]
    fn step_block_body(&self, stage: &mut Stage, first: bool, block: &mut Block) -> usize {
        let n = self.n;
        let mut len = block.len;
        for s in 0..len {
            let k = block.first_k + s;
            let t_s = k as f64 * self.dt_s;
            let reference = if first {
                let r = self.leader.sample(t_s);
                block.references[s] = r;
                r
            } else {
                block.references[s]
            };
            let rows = s * n..(s + 1) * n;
            let dt = if k == 0 { 0.0 } else { self.dt_s };
            let result = stage.step(
                &reference,
                dt,
                k == self.steps,
                &mut block.heard[rows.clone()],
                &mut block.samples[rows],
            );
            if let Err(e) = result {
                let earlier = match &block.stop {
                    Some((ks, other)) => k < *ks || e.boat < other.boat,
                    None => true,
                };
                if earlier {
                    block.stop = Some((k, e));
                }
                len = s + 1;
                break;
            }
            for &i in stage.running.members() {
                block.figures[i].push(
                    t_s,
                    &reference.eta_d,
                    &self.offsets[i],
                    &self.k_b,
                    &block.samples[s * n + i],
                );
            }
            if block.stop.as_ref().is_some_and(|(ks, _)| *ks == k) {
                break;
            }
        }
        len
    }

    /// Take blocks from `input`, step `stage` over them and pass them to `output`, until the
    /// block with the last step (or a failure) has passed or a neighbour stage has gone.
    /// The first stage fills a block's steps and, given the `sink`, feeds it each block that
    /// comes back from the last stage before it fills the block again (so the last stage,
    /// which has the most links to hear, does none of that); it leaves once it has fed the
    /// block that ends the run.
    fn stage_loop(
        &self,
        stage: &mut Stage,
        role: Role,
        input: &Receiver<usize>,
        output: &SyncSender<usize>,
        mut sink: Option<&mut Sink<'_>>,
    ) -> Ended {
        let mut next_k = 0;
        // The first stage has filled the block that ends the run (or one that failed).
        let mut filled_all = false;
        let mut ended = Ended {
            k_done: 0,
            stop_reason: None,
        };
        while let Ok(id) = next_block(input, self.poll) {
            let mut guard = lock(&self.blocks[id]);
            let block = &mut *guard;
            if role.first {
                if block.stepped {
                    block.stepped = false;
                    if let Some(sink) = sink.as_deref_mut() {
                        if self.feed(block, sink, &mut ended) {
                            break;
                        }
                    }
                }
                if filled_all {
                    // Only waiting for the blocks still on their way back.
                    continue;
                }
                block.first_k = next_k;
                block.len = self.block_steps.min(self.steps + 1 - next_k);
                block.stop = None;
            }
            for &i in stage.running.members() {
                block.figures[i] = BoatAcc::new();
            }
            let len = self.step_block(stage, role.first, block);
            block.len = len;
            let done = block.first_k + len > self.steps || block.stop.is_some();
            next_k = block.first_k + len;
            if role.last {
                if !role.first {
                    // Back to the first stage, which feeds it.
                    block.stepped = true;
                } else if let Some(sink) = sink.as_deref_mut() {
                    // One stage: the block is through every stage now.
                    if self.feed(block, sink, &mut ended) {
                        break;
                    }
                }
            }
            drop(guard);
            if role.first {
                filled_all |= done;
                // A later stage that has gone (it failed) has handed back all it will: the
                // receiving end tells.
                let _ = output.send(id);
            } else if output.send(id).is_err() || done {
                break;
            }
        }
        ended
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every boat hears only boats of its own or an earlier stage; every boat is in exactly
    /// one stage; no stage is empty; members ascend.
    fn assert_valid(graph: &Graph, parts: &[Vec<usize>]) {
        let n = graph.len();
        let mut stage_of = vec![usize::MAX; n];
        for (s, members) in parts.iter().enumerate() {
            assert!(!members.is_empty(), "stage {s} is empty: {parts:?}");
            assert!(members.windows(2).all(|w| w[0] < w[1]), "{parts:?}");
            for &i in members {
                assert_eq!(stage_of[i], usize::MAX, "boat {i} twice: {parts:?}");
                stage_of[i] = s;
            }
        }
        for i in 0..n {
            assert_ne!(stage_of[i], usize::MAX, "boat {i} in no stage: {parts:?}");
            for &(j, _) in &graph.links(i).neighbours {
                assert!(
                    stage_of[j] <= stage_of[i],
                    "boat {i} (stage {}) hears boat {j} of the later stage {}",
                    stage_of[i],
                    stage_of[j]
                );
            }
        }
    }

    #[test]
    fn the_paper_chain_splits_into_equal_runs() {
        let g = Graph::paper();
        assert_eq!(stages(&g, 1), vec![vec![0, 1, 2, 3, 4, 5]]);
        assert_eq!(stages(&g, 2), vec![vec![0, 1, 2], vec![3, 4, 5]]);
        assert_eq!(stages(&g, 3), vec![vec![0, 1], vec![2, 3], vec![4, 5]]);
        assert_eq!(stages(&g, 6).len(), 6);
        assert_eq!(stages(&g, 64).len(), 6);
        assert_eq!(stages(&g, 0).len(), 1);
    }

    #[test]
    fn boats_on_or_after_a_cycle_go_to_the_last_stage() {
        // A ring 0 -> 1 -> 2 -> 0: one stage whatever the threads.
        let ring = Graph::new(&[vec![2], vec![0], vec![1]], &[true, false, false]).unwrap();
        assert_eq!(stages(&ring, 4), vec![vec![0, 1, 2]]);
        // 0 -> 1 <-> 2, 2 -> 3: only boat 0 can run ahead.
        let g = Graph::new(
            &[vec![], vec![0, 2], vec![1], vec![2]],
            &[true, false, false, false],
        )
        .unwrap();
        let parts = stages(&g, 2);
        assert_eq!(parts, vec![vec![0], vec![1, 2, 3]]);
        assert_valid(&g, &parts);
    }

    proptest::proptest! {
        /// Random graphs: mostly edges from lower to higher boats (chains and lattices), some
        /// back edges (cycles).
        #[test]
        fn random_graphs_split_validly_for_any_thread_count(
            n in 1usize..=40,
            bits in proptest::collection::vec(0u8..100, 40 * 40),
            leaders in proptest::collection::vec(0u8..100, 40),
            threads in 1usize..=8,
        ) {
            let hears_leader: Vec<bool> = (0..n).map(|i| i == 0 || leaders[i] < 20).collect();
            let hears: Vec<Vec<usize>> = (0..n)
                .map(|i| {
                    (0..n)
                        .filter(|&j| j != i && bits[i * 40 + j] < if j < i { 15 } else { 3 })
                        .collect()
                })
                .collect();
            if let Ok(g) = Graph::new(&hears, &hears_leader) {
                let parts = stages(&g, threads);
                proptest::prop_assert!(parts.len() <= threads);
                assert_valid(&g, &parts);
            }
        }
    }

    #[test]
    fn blocks_stay_small() {
        assert_eq!(block_steps(6), 32);
        assert_eq!(block_steps(1000), 2);
        assert_eq!(block_steps(100_000), 1);
        assert_eq!(block_steps(0), 32);
    }

    #[test]
    fn block_count_fills_about_2_mb_within_its_bounds() {
        // The paper's blocks (6 boats, 32 steps, about 50 KB): 32 of them.
        assert_eq!(block_count(2, 50_000), 32);
        // 1000 boats, 2 steps (about 540 KB): never fewer than the stages and two.
        assert_eq!(block_count(2, 540_000), 4);
        // Some 400 KB blocks: as many as fit in 2 MB.
        assert_eq!(block_count(2, 400_000), 5);
        // More stages than 30: still two spare blocks.
        assert_eq!(block_count(40, 50_000), 42);
        assert_eq!(block_count(2, 0), 32);
        // One stage runs ahead of nothing: three blocks, as before.
        assert_eq!(block_count(1, 50_000), 3);
    }

    #[test]
    fn next_block_takes_what_is_queued_and_ends_when_the_sender_has_gone() {
        for poll in [Duration::ZERO, POLL_BEFORE_SLEEP] {
            let (tx, rx) = sync_channel::<usize>(4);
            tx.send(7).unwrap();
            tx.send(3).unwrap();
            assert_eq!(next_block(&rx, poll), Ok(7));
            assert_eq!(next_block(&rx, poll), Ok(3));
            // Sent while the receiver polls or sleeps.
            let sender = std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(5));
                tx.send(9).unwrap();
            });
            assert_eq!(next_block(&rx, poll), Ok(9));
            sender.join().unwrap();
            assert_eq!(next_block(&rx, poll), Err(RecvError));
        }
    }
}
