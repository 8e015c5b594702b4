//! Cross-process test helpers: find the built binaries, start `flotilla-sim` and `flotilla run`
//! on free loopback ports, read the ports they print, talk MAVLink to them as a ground station,
//! and wait on deadlines (never fixed sleeps). Every child is killed when its handle drops.
//!
//! Binaries are looked up next to the test executable (`target/<profile>/deps/..`), or via
//! `FLOTILLA_BIN` / `FLOTILLA_SIM_BIN`. The lead's CI builds them first with
//! `cargo build --workspace --bins`.

use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub mod faults;
pub use faults::{DirStats, FaultRelay, Faults, RelayStats};
pub use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkReader, Message};

/// A built binary of this workspace: `env` overrides, else `target/<profile>/<name>`.
///
/// # Panics
/// If the binary does not exist (build it with `cargo build --workspace --bins`).
#[must_use]
pub fn binary(name: &str, env: &str) -> PathBuf {
    if let Some(p) = std::env::var_os(env) {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/test-binary -> target/<profile>/<name>
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test binary lives in target/<profile>/deps");
    let path = profile_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.exists(),
        "{} not found: run `cargo build --workspace --bins` first or set {env}",
        path.display()
    );
    path
}

/// `flotilla`.
#[must_use]
pub fn flotilla_bin() -> PathBuf {
    binary("flotilla", "FLOTILLA_BIN")
}

/// `flotilla-sim`.
#[must_use]
pub fn sim_bin() -> PathBuf {
    binary("flotilla-sim", "FLOTILLA_SIM_BIN")
}

/// The repository root.
#[must_use]
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A fresh scratch directory under the target dir's tmp.
#[must_use]
pub fn scratch_dir(name: &str) -> PathBuf {
    let base =
        std::env::var_os("CARGO_TARGET_TMPDIR").map_or_else(std::env::temp_dir, PathBuf::from);
    let dir = base.join(format!("flotilla-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// A child process killed (SIGKILL) when dropped, with its stdout lines on a channel.
#[derive(Debug)]
pub struct Proc {
    /// The child.
    pub child: Child,
    lines: mpsc::Receiver<String>,
}

impl Proc {
    /// Spawn `cmd` with stdout piped (stderr inherited so failures show in the test log).
    ///
    /// # Panics
    /// If it cannot be started.
    #[must_use]
    pub fn spawn(mut cmd: Command) -> Self {
        cmd.stderr(Stdio::inherit());
        Self::spawn_with_stderr_set(cmd)
    }

    /// Spawn `cmd` with stdout piped and stderr (its log) written to `log`, for runs whose
    /// log is read back when a test fails.
    ///
    /// # Panics
    /// If the log cannot be created or the command cannot be started.
    #[must_use]
    pub fn spawn_logged(mut cmd: Command, log: &Path) -> Self {
        let file = std::fs::File::create(log)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", log.display()));
        cmd.stderr(file);
        Self::spawn_with_stderr_set(cmd)
    }

    fn spawn_with_stderr_set(mut cmd: Command) -> Self {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {cmd:?}: {e}"));
        let out = child.stdout.take().expect("stdout");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                let _ = tx.send(line);
            }
        });
        Self { child, lines }
    }

    /// The next stdout line matching `pred`, within `timeout`.
    pub fn line_matching(&self, timeout: Duration, pred: impl Fn(&str) -> bool) -> Option<String> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.checked_duration_since(Instant::now())?;
            match self.lines.recv_timeout(left) {
                Ok(l) if pred(&l) => return Some(l),
                Ok(_) => {}
                Err(_) => return None,
            }
        }
    }

    /// Send SIGINT (as Ctrl-C does).
    ///
    /// # Panics
    /// If `kill` cannot be run.
    pub fn interrupt(&self) {
        let ok = Command::new("kill")
            .arg("-INT")
            .arg(self.child.id().to_string())
            .status()
            .expect("kill")
            .success();
        assert!(ok, "kill -INT failed");
    }

    /// Wait for exit within `timeout`; `None` if it is still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A running simulator and its boats' addresses.
#[derive(Debug)]
pub struct Sim {
    /// The process.
    pub proc: Proc,
    /// Boat k's UDP address at index k - 1.
    pub boats: Vec<SocketAddr>,
}

/// Start `flotilla-sim --boats n --listen 127.0.0.1:0 [extra...]` and read its boat lines.
///
/// # Panics
/// If it does not print `n` boat lines within 20 s.
#[must_use]
pub fn start_sim(n: usize, extra: &[&str]) -> Sim {
    let mut cmd = Command::new(sim_bin());
    cmd.args(["--boats", &n.to_string(), "--listen", "127.0.0.1:0"])
        .args(extra);
    let proc = Proc::spawn(cmd);
    let mut boats = vec![None; n];
    for _ in 0..n {
        let line = proc
            .line_matching(Duration::from_secs(20), |l| l.starts_with("boat "))
            .expect("flotilla-sim prints `boat K sysid S udp ADDR` for every boat within 20 s");
        let w: Vec<&str> = line.split_whitespace().collect();
        let k: usize = w[1].parse().expect("boat number");
        let addr: SocketAddr = w[5].parse().expect("boat address");
        boats[k - 1] = Some(addr);
    }
    Sim {
        proc,
        boats: boats
            .into_iter()
            .map(|b| b.expect("every boat printed"))
            .collect(),
    }
}

/// Replace or add `endpoint = "udpout:ADDR"` in each `[[boat]]` of a config text (boat k gets
/// `boats[k-1]`), and set `[bridge] gcs` and `tlog`.
#[must_use]
pub fn config_for(text: &str, boats: &[SocketAddr], gcs: &[&str], tlog: Option<&Path>) -> String {
    let mut out = String::new();
    let mut k = 0;
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with("endpoint")
            || (t.starts_with("gcs") && t.contains('='))
            || t.starts_with("tlog")
            || t.starts_with("# tlog")
        {
            continue;
        }
        out.push_str(line);
        out.push('\n');
        if t.starts_with("[[boat]]") {
            out.push_str(&format!("endpoint = \"udpout:{}\"\n", boats[k]));
            k += 1;
        }
        if t.starts_with("[bridge]") {
            let list: Vec<String> = gcs.iter().map(|g| format!("\"{g}\"")).collect();
            out.push_str(&format!("gcs = [{}]\n", list.join(", ")));
            if let Some(p) = tlog {
                out.push_str(&format!("tlog = \"{}\"\n", p.display()));
            }
        }
    }
    out
}

/// A running `flotilla run` and its ground-station addresses.
#[derive(Debug)]
pub struct Bridge {
    /// The process.
    pub proc: Proc,
    /// The GCS ports it printed (`gcs udp ADDR`).
    pub gcs: Vec<SocketAddr>,
}

/// Start `flotilla run --config FILE [extra...]` and read its `gcs udp ADDR` lines.
///
/// # Panics
/// If it does not print `n_gcs` lines within 20 s.
#[must_use]
pub fn start_bridge(config: &Path, n_gcs: usize, extra: &[&str]) -> Bridge {
    let mut cmd = Command::new(flotilla_bin());
    cmd.arg("run").arg("--config").arg(config).args(extra);
    let proc = Proc::spawn(cmd);
    let mut gcs = Vec::new();
    for _ in 0..n_gcs {
        let line = proc
            .line_matching(Duration::from_secs(20), |l| l.starts_with("gcs udp "))
            .expect("flotilla run prints `gcs udp ADDR` within 20 s");
        gcs.push(line[8..].trim().parse().expect("gcs address"));
    }
    Bridge { proc, gcs }
}

/// A received frame.
#[derive(Debug, Clone)]
pub struct Rx {
    /// Sender system id.
    pub sysid: u8,
    /// Sender component id.
    pub compid: u8,
    /// The message (None if it did not decode).
    pub msg: Option<MavMessage>,
    /// When it arrived.
    pub at: Instant,
}

/// The text of a STATUSTEXT.
#[must_use]
pub fn statustext(rx: &Rx) -> Option<String> {
    match &rx.msg {
        Some(MavMessage::STATUSTEXT(s)) => Some(s.text.to_str().unwrap_or("").to_owned()),
        _ => None,
    }
}

/// The custom mode of autopilot `sysid`'s HEARTBEAT (component 1).
#[must_use]
pub fn heartbeat_mode(rx: &Rx, sysid: u8) -> Option<u32> {
    match &rx.msg {
        Some(MavMessage::HEARTBEAT(h)) if rx.sysid == sysid && rx.compid == 1 => {
            Some(h.custom_mode)
        }
        _ => None,
    }
}

/// Parse every frame of a byte chunk.
#[must_use]
pub fn parse_frames(buf: &[u8]) -> Vec<(u8, u8, Option<MavMessage>)> {
    let mut r = MavlinkReader::new(buf);
    let mut out = Vec::new();
    while let Ok(raw) = r.read_any_raw_message::<MavMessage>() {
        let msg = MavMessage::parse(raw.version(), raw.message_id(), raw.payload()).ok();
        let sysid = u8::try_from(raw.system_id()).unwrap_or(0);
        let compid = match &raw {
            MAVLinkMessageRaw::V1(m) => m.component_id(),
            MAVLinkMessageRaw::V2(m) => m.component_id(),
        };
        out.push((sysid, compid, msg));
    }
    out
}

/// A minimal ground station (or extra peer) on a UDP socket.
#[derive(Debug)]
pub struct Gcs {
    sock: UdpSocket,
    peer: SocketAddr,
    sysid: u8,
    seq: u8,
}

impl Gcs {
    /// Connect from an ephemeral loopback port to `peer` as system `sysid`, component 190.
    ///
    /// # Panics
    /// If the socket cannot be made.
    #[must_use]
    pub fn new(peer: SocketAddr, sysid: u8) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").expect("bind");
        sock.set_read_timeout(Some(Duration::from_millis(50)))
            .expect("timeout");
        Self {
            sock,
            peer,
            sysid,
            seq: 0,
        }
    }

    /// Send one message.
    pub fn send(&mut self, msg: &MavMessage) {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(
            MavHeader {
                system_id: u32::from(self.sysid),
                component_id: 190,
                sequence: self.seq,
            },
            msg,
        );
        self.seq = self.seq.wrapping_add(1);
        let _ = self.sock.send_to(raw.raw_bytes(), self.peer);
    }

    /// A GCS heartbeat (announces this peer to the bridge or a boat).
    pub fn heartbeat(&mut self) {
        use mavlink::dialects::ardupilotmega::{
            MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
        };
        self.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }));
    }

    /// Frames received within `timeout` (heartbeating once a second meanwhile).
    pub fn recv_for(&mut self, timeout: Duration) -> Vec<Rx> {
        let mut out = Vec::new();
        self.recv_until(timeout, |rx| {
            out.push(rx.clone());
            false
        });
        out
    }

    /// Receive until `pred` returns true (returns that frame) or `timeout` passes.
    pub fn recv_until(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&Rx) -> bool,
    ) -> Option<Rx> {
        let deadline = Instant::now() + timeout;
        let mut last_hb = Instant::now() - Duration::from_secs(2);
        let mut buf = [0u8; 65536];
        while Instant::now() < deadline {
            if last_hb.elapsed() > Duration::from_secs(1) {
                self.heartbeat();
                last_hb = Instant::now();
            }
            let Ok((n, _)) = self.sock.recv_from(&mut buf) else {
                continue;
            };
            let at = Instant::now();
            for (sysid, compid, msg) in parse_frames(&buf[..n]) {
                let rx = Rx {
                    sysid,
                    compid,
                    msg,
                    at,
                };
                if pred(&rx) {
                    return Some(rx);
                }
            }
        }
        None
    }
}

/// A `.tlog` record: microseconds since the epoch and one frame.
#[must_use]
pub fn read_tlog(path: &Path) -> Vec<(u64, u8, u8, Option<MavMessage>)> {
    let bytes = std::fs::read(path).unwrap_or_default();
    let mut out = Vec::new();
    let mut i = 0;
    while i + 8 < bytes.len() {
        let t = u64::from_be_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
        let rest = &bytes[i + 8..];
        let len = match rest.first() {
            Some(0xfd) if rest.len() > 2 => {
                let signed = rest.get(2).is_some_and(|f| f & 1 == 1);
                12 + usize::from(rest[1]) + if signed { 13 } else { 0 }
            }
            Some(0xfe) if rest.len() > 1 => 8 + usize::from(rest[1]),
            _ => break,
        };
        if rest.len() < len {
            break;
        }
        for (s, c, m) in parse_frames(&rest[..len]) {
            out.push((t, s, c, m));
        }
        i += 8 + len;
    }
    out
}

/// Whole MAVLink frames out of a byte stream (start byte, length, flags: v1 6 + len + 2,
/// v2 10 + len + 2 [+ 13 signed]); the CRC is left to the receiver. Returns the frames and
/// keeps the rest in `buf`.
fn split_stream(buf: &mut Vec<u8>) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let Some(s) = buf.iter().position(|b| *b == 0xfe || *b == 0xfd) else {
            buf.clear();
            return out;
        };
        buf.drain(..s);
        let need = match buf.as_slice() {
            [0xfe, len, ..] => 8 + usize::from(*len),
            [0xfd, len, flags, ..] => 12 + usize::from(*len) + if flags & 1 != 0 { 13 } else { 0 },
            _ => return out,
        };
        if buf.len() < need {
            return out;
        }
        out.push(buf.drain(..need).collect());
    }
}

/// A TCP server in front of one UDP boat (what mavlink-router or SITL's tcp:5760 look like to
/// the bridge): accepts one client at a time on 127.0.0.1, sends each frame the client writes
/// to the boat as one datagram, and writes the boat's datagrams back to the client in 7-byte
/// pieces (Nagle off) so that the client's reads split frames. Stops when dropped.
#[derive(Debug)]
pub struct TcpForwarder {
    /// The address to give the bridge as `tcp:ADDR`.
    pub addr: SocketAddr,
    /// Clients accepted so far.
    pub accepted: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl TcpForwarder {
    /// Forward to `boat`.
    ///
    /// # Panics
    /// If the sockets cannot be bound.
    #[must_use]
    pub fn new(boat: SocketAddr) -> Self {
        use std::io::{Read, Write};
        use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
        use std::sync::Arc;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind tcp");
        listener.set_nonblocking(true).expect("nonblocking");
        let addr = listener.local_addr().expect("addr");
        let stop = Arc::new(AtomicBool::new(false));
        let accepted = Arc::new(AtomicUsize::new(0));
        let (s, a) = (stop.clone(), accepted.clone());
        std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                let Ok((mut client, _)) = listener.accept() else {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                };
                a.fetch_add(1, Ordering::Relaxed);
                let _ = client.set_nodelay(true);
                let _ = client.set_nonblocking(false);
                let udp = UdpSocket::bind("127.0.0.1:0").expect("bind udp");
                udp.set_read_timeout(Some(Duration::from_millis(50)))
                    .expect("timeout");
                let (Ok(mut to_client), Ok(udp_rx)) = (client.try_clone(), udp.try_clone()) else {
                    continue;
                };
                // Boat -> client on its own thread (blocking reads: no polling latency, which
                // in lockstep would slow this boat's clock).
                let s2 = s.clone();
                let back = std::thread::spawn(move || {
                    let mut buf = [0u8; 65536];
                    while !s2.load(Ordering::Relaxed) {
                        let Ok((n, _)) = udp_rx.recv_from(&mut buf) else {
                            continue;
                        };
                        for piece in buf[..n].chunks(7) {
                            if to_client.write_all(piece).is_err() {
                                return;
                            }
                        }
                    }
                });
                let _ = client.set_read_timeout(Some(Duration::from_millis(50)));
                let mut pending = Vec::new();
                let mut buf = [0u8; 65536];
                while !s.load(Ordering::Relaxed) && !back.is_finished() {
                    match client.read(&mut buf) {
                        Ok(0) => break,
                        Ok(n) => {
                            pending.extend_from_slice(&buf[..n]);
                            for f in split_stream(&mut pending) {
                                let _ = udp.send_to(&f, boat);
                            }
                        }
                        Err(e)
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(_) => break,
                    }
                }
                let _ = client.shutdown(std::net::Shutdown::Both);
                let _ = back.join();
            }
        });
        Self {
            addr,
            accepted,
            stop,
        }
    }
}

impl Drop for TcpForwarder {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Per sender (sysid, compid): frames in a `.tlog` and frames missing by MAVLink sequence
/// number (gaps between consecutive frames of that sender).
///
/// # Panics
/// If the file cannot be read.
#[must_use]
pub fn tlog_seq_gaps(path: &Path) -> std::collections::BTreeMap<(u8, u8), (usize, usize)> {
    let d = std::fs::read(path).expect("read tlog");
    let mut out = std::collections::BTreeMap::new();
    let mut last: std::collections::HashMap<(u8, u8), u8> = std::collections::HashMap::new();
    let mut i = 0;
    while i + 8 + 8 <= d.len() {
        i += 8;
        let (seq, key, size) = match d[i] {
            0xfd => (
                d[i + 4],
                (d[i + 5], d[i + 6]),
                12 + usize::from(d[i + 1]) + if d[i + 2] & 1 != 0 { 13 } else { 0 },
            ),
            0xfe => (d[i + 2], (d[i + 3], d[i + 4]), 8 + usize::from(d[i + 1])),
            _ => break,
        };
        i += size;
        let e = out.entry(key).or_insert((0, 0));
        e.0 += 1;
        if let Some(l) = last.insert(key, seq) {
            e.1 += usize::from(seq.wrapping_sub(l).wrapping_sub(1));
        }
    }
    out
}
