//! Byte-stream links: `tcp:HOST:PORT` (a TCP client, e.g. SITL's tcp:5760 or mavlink-router's
//! TCP server) and `serial:PATH:BAUD` (a telemetry radio or a USB autopilot).
//!
//! Both feed a [`StreamParser`] (frames split across reads are kept until whole) and hand the
//! frames to the router exactly like a UDP link. Both reconnect by themselves: TCP with
//! exponential back-off (0.1 s doubling to 5 s), serial by reopening the device every second
//! (a USB radio unplugged and plugged in again). While a link is down, what the router sends it
//! is dropped: the boat task's staleness failsafe decides what that means for the boat.
//!
//! Serial uses `serialport` (already a dependency of rust-mavlink's direct-serial transport) on
//! one blocking thread per port, bridged to the async side with channels.

use std::io::{Read, Write};
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tracing::{debug, info, warn};

use super::bridge::Received;
use super::route::LinkId;
use super::wire::StreamParser;

/// First TCP reconnect delay.
const TCP_BACKOFF_MIN: Duration = Duration::from_millis(100);
/// Longest TCP reconnect delay.
const TCP_BACKOFF_MAX: Duration = Duration::from_secs(5);
/// Delay between attempts to open a serial device.
const SERIAL_RETRY: Duration = Duration::from_secs(1);
/// Serial read timeout: also the longest a queued write waits while the port is idle.
const SERIAL_READ_TIMEOUT: Duration = Duration::from_millis(5);

/// Frames to the router, tagged with the link.
pub(super) type ToRouter = mpsc::Sender<Received>;

/// Throw away what the router queued while the link was down (never block the router).
fn drain(outbound: &mut mpsc::Receiver<Arc<Vec<u8>>>) -> bool {
    loop {
        match outbound.try_recv() {
            Ok(_) => {}
            Err(mpsc::error::TryRecvError::Empty) => return true,
            Err(mpsc::error::TryRecvError::Disconnected) => return false,
        }
    }
}

/// A TCP client link to `addr`: connect, pump both ways, reconnect with back-off on any error.
/// Returns when the router is gone.
pub(super) async fn run_tcp_link(
    id: LinkId,
    addr: String,
    to_router: ToRouter,
    mut outbound: mpsc::Receiver<Arc<Vec<u8>>>,
) {
    let mut backoff = TCP_BACKOFF_MIN;
    loop {
        let stream = tokio::select! {
            s = TcpStream::connect(&addr) => s,
            () = to_router.closed() => return,
        };
        let mut stream = match stream {
            Ok(s) => s,
            Err(e) => {
                debug!(link = id, "tcp {addr}: connect: {e}; retry in {backoff:?}");
                let wait = tokio::time::sleep(backoff);
                tokio::pin!(wait);
                loop {
                    tokio::select! {
                        () = &mut wait => break,
                        b = outbound.recv() => if b.is_none() { return },
                    }
                }
                backoff = (backoff * 2).min(TCP_BACKOFF_MAX);
                continue;
            }
        };
        // Telemetry is many small frames: do not let Nagle hold them back.
        let _ = stream.set_nodelay(true);
        info!(link = id, "tcp {addr}: connected");
        backoff = TCP_BACKOFF_MIN;
        if !drain(&mut outbound) {
            return;
        }
        let mut parser = StreamParser::new();
        let mut buf = vec![0u8; 4096];
        let (mut rd, mut wr) = stream.split();
        loop {
            tokio::select! {
                r = rd.read(&mut buf) => match r {
                    Ok(0) => { warn!(link = id, "tcp {addr}: closed by peer; reconnecting"); break; }
                    Ok(n) => {
                        let frames = parser.push(&buf[..n]);
                        if !frames.is_empty() && to_router.send(Received { link: id, frames }).await.is_err() {
                            return;
                        }
                    }
                    Err(e) => { warn!(link = id, "tcp {addr}: read: {e}; reconnecting"); break; }
                },
                b = outbound.recv() => {
                    let Some(bytes) = b else { return };
                    if let Err(e) = wr.write_all(&bytes).await {
                        warn!(link = id, "tcp {addr}: write: {e}; reconnecting");
                        break;
                    }
                }
            }
        }
    }
}

/// A serial link: a blocking thread owns the port (reopened every second after an error);
/// this task parses what it reads and passes it what the router sends.
pub(super) async fn run_serial_link(
    id: LinkId,
    path: String,
    baud: u32,
    to_router: ToRouter,
    mut outbound: mpsc::Receiver<Arc<Vec<u8>>>,
) {
    let (read_tx, mut read_rx) = mpsc::channel::<Vec<u8>>(1024);
    let (write_tx, write_rx) = std::sync::mpsc::channel::<Arc<Vec<u8>>>();
    let thread_path = path.clone();
    std::thread::Builder::new()
        .name(format!("serial {path}"))
        .spawn(move || serial_thread(id, &thread_path, baud, &read_tx, &write_rx))
        .map_or_else(
            |e| warn!(link = id, "serial {path}: cannot start its thread: {e}"),
            |_| (),
        );
    let mut parser = StreamParser::new();
    loop {
        tokio::select! {
            r = read_rx.recv() => {
                let Some(bytes) = r else { return };
                let frames = parser.push(&bytes);
                if !frames.is_empty() && to_router.send(Received { link: id, frames }).await.is_err() {
                    return;
                }
            }
            b = outbound.recv() => {
                // The thread stops when `write_tx` drops with this task.
                let Some(bytes) = b else { return };
                if write_tx.send(bytes).is_err() {
                    return;
                }
            }
        }
    }
}

/// The blocking side of a serial link. Returns when the async side is gone.
fn serial_thread(
    id: LinkId,
    path: &str,
    baud: u32,
    read_tx: &mpsc::Sender<Vec<u8>>,
    write_rx: &std::sync::mpsc::Receiver<Arc<Vec<u8>>>,
) {
    let mut buf = vec![0u8; 1024];
    loop {
        let mut port = match serialport::new(path, baud)
            .timeout(SERIAL_READ_TIMEOUT)
            .open()
        {
            Ok(p) => p,
            Err(e) => {
                debug!(
                    link = id,
                    "serial {path}: open: {e}; retry in {SERIAL_RETRY:?}"
                );
                std::thread::sleep(SERIAL_RETRY);
                // Drop what queued meanwhile; stop if the link task is gone.
                loop {
                    match write_rx.try_recv() {
                        Ok(_) => {}
                        Err(std::sync::mpsc::TryRecvError::Empty) => break,
                        Err(std::sync::mpsc::TryRecvError::Disconnected) => return,
                    }
                }
                if read_tx.is_closed() {
                    return;
                }
                continue;
            }
        };
        info!(link = id, "serial {path}: open at {baud} baud");
        loop {
            match port.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => {
                    if read_tx.blocking_send(buf[..n].to_vec()).is_err() {
                        return;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    warn!(link = id, "serial {path}: read: {e}; reopening");
                    break;
                }
            }
            let mut failed = false;
            loop {
                match write_rx.try_recv() {
                    Ok(bytes) => {
                        if let Err(e) = port.write_all(&bytes) {
                            warn!(link = id, "serial {path}: write: {e}; reopening");
                            failed = true;
                            break;
                        }
                    }
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                    Err(std::sync::mpsc::TryRecvError::Disconnected) => return,
                }
            }
            if failed {
                break;
            }
        }
        std::thread::sleep(SERIAL_RETRY);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::wire::{encode, Msg};
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
    };
    use std::time::Instant;

    fn heartbeat(mode: u32) -> Msg {
        Msg::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: mode,
            mavtype: MavType::MAV_TYPE_SURFACE_BOAT,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    /// A pseudo-terminal pair stands in for a radio: the test writes frames into the master
    /// three bytes at a time, the link opens the slave by its path at 57600 baud, and each
    /// direction must carry whole frames.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn serial_link_over_a_pty_carries_frames_both_ways() {
        let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
        let path = serialport::SerialPort::name(&slave).expect("slave has a path");
        drop(slave);
        serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(20))
            .expect("timeout");
        let (to_router, mut from_link) = mpsc::channel(64);
        let (to_link, outbound) = mpsc::channel(64);
        let link = tokio::spawn(run_serial_link(7, path, 57600, to_router, outbound));
        let frame = encode(3, 1, 0, &heartbeat(4));
        let mut master_w = master.try_clone_native().expect("clone");
        let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop = done.clone();
        let writer = std::thread::spawn(move || {
            let deadline = Instant::now() + Duration::from_secs(5);
            while Instant::now() < deadline && !stop.load(std::sync::atomic::Ordering::Relaxed) {
                // Fails (EIO) until the link has opened the slave: keep trying.
                for c in frame.chunks(3) {
                    let _ = master_w.write_all(c);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        let got = tokio::time::timeout(Duration::from_secs(5), from_link.recv())
            .await
            .expect("a frame within 5 s")
            .expect("link alive");
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        assert_eq!(got.link, 7);
        assert!(matches!(got.frames[0].msg, Some(Msg::HEARTBEAT(ref h)) if h.custom_mode == 4));
        // Bridge -> radio: whole frames out of the master.
        let out = encode(200, 191, 1, &heartbeat(11));
        to_link.send(Arc::new(out.clone())).await.expect("send");
        let read = tokio::task::spawn_blocking(move || {
            let mut parser = StreamParser::new();
            let mut buf = [0u8; 256];
            let deadline = Instant::now() + Duration::from_secs(5);
            while Instant::now() < deadline {
                if let Ok(n) = master.read(&mut buf) {
                    if let Some(f) = parser.push(&buf[..n]).pop() {
                        return Some(f);
                    }
                }
            }
            None
        })
        .await
        .expect("reader");
        let f = read.expect("the bridge's frame reaches the radio within 5 s");
        assert_eq!(f.bytes, out);
        link.abort();
        let _ = writer.join();
    }
}
