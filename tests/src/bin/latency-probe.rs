//! `latency-probe`: the bridge's pose-to-setpoint latency measured from outside, on loopback.
//!
//! A relay between `flotilla run` and `flotilla-sim` for the first K boats (generate the config
//! with `flotilla scale-config --relay-first K --relay-port R`): boat k's bridge link sends to
//! `R + k - 1` here, and this forwards to the simulator's `S + k - 1` and back. Each pose
//! datagram (ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT) forwarded to the bridge starts a
//! clock (taken right after `send_to`); the next setpoint datagram from the bridge for that boat
//! stops it (taken right after `recv_from`). A sample is the bridge's own latency plus two
//! loopback hops and this relay's wake-ups. One tokio thread, so it takes at most one core.
//!
//! It also checks that the simulator keeps real time: for every LOCAL_POSITION_NED it compares
//! the vehicle time it carries (`time_boot_ms`) with wall time: the lag is how much later than
//! the earliest-arriving pose (relative to vehicle time) this one arrived. It grows without
//! bound when the simulator falls behind, and stays at scheduling jitter when it keeps up.
//!
//! ```text
//! latency-probe --boats 50 --listen 127.0.0.1:24560 --forward 127.0.0.1:14560 \
//!     --duration-s 30 --out latency-outside.json
//! ```
//!
//! SIGUSR1 clears both histograms (the measurement window starts); SIGINT ends the run early
//! and writes the report.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use flotilla::runtime::latency::{frame_msgid, is_pose, is_setpoint, Latency};
use tokio::net::UdpSocket;

struct Args {
    boats: usize,
    listen: SocketAddr,
    forward: SocketAddr,
    duration: Duration,
    warmup: Duration,
    out: Option<String>,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        boats: 1,
        listen: "127.0.0.1:24560".parse().expect("literal"),
        forward: "127.0.0.1:14560".parse().expect("literal"),
        duration: Duration::from_secs(30),
        warmup: Duration::from_secs(0),
        out: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().ok_or(format!("{flag}: value missing"));
        let bad = |e: String| format!("{flag}: {e}");
        match flag.as_str() {
            "--boats" => a.boats = val()?.parse().map_err(|e| bad(format!("{e}")))?,
            "--listen" => a.listen = val()?.parse().map_err(|e| bad(format!("{e}")))?,
            "--forward" => a.forward = val()?.parse().map_err(|e| bad(format!("{e}")))?,
            "--duration-s" => {
                a.duration =
                    Duration::from_secs_f64(val()?.parse().map_err(|e| bad(format!("{e}")))?)
            }
            "--warmup-s" => {
                a.warmup = Duration::from_secs_f64(val()?.parse().map_err(|e| bad(format!("{e}")))?)
            }
            "--out" => a.out = Some(val()?),
            "--help" | "-h" => {
                return Err(
                    "latency-probe --boats K --listen HOST:PORT --forward HOST:PORT \
                            [--duration-s 30] [--warmup-s 0] [--out FILE.json]"
                        .into(),
                )
            }
            other => return Err(format!("unknown flag {other}")),
        }
    }
    Ok(a)
}

fn port_plus(addr: SocketAddr, k: usize) -> Result<SocketAddr, String> {
    let p = u16::try_from(usize::from(addr.port()) + k).map_err(|_| format!("{addr} + {k}"))?;
    let mut a = addr;
    a.set_port(p);
    Ok(a)
}

/// One boat's relay until `stop`. Samples after `record_from` go into `lat`.
async fn relay(
    bridge_side: UdpSocket,
    sim_side: UdpSocket,
    sim: SocketAddr,
    lat: Arc<Latency>,
    lag: Arc<Latency>,
    record_from: Instant,
    stop: Instant,
) {
    let mut bridge: Option<SocketAddr> = None;
    let mut first_pose: Option<(Instant, u32)> = None;
    let mut pose_sent: Option<Instant> = None;
    let (mut b1, mut b2) = (vec![0u8; 4096], vec![0u8; 4096]);
    let deadline = tokio::time::sleep_until(stop.into());
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            _ = &mut deadline => break,
            r = bridge_side.recv_from(&mut b1) => {
                let Ok((n, from)) = r else { continue };
                let now = Instant::now();
                bridge = Some(from);
                if frame_msgid(&b1[..n]).is_some_and(is_setpoint) {
                    if let Some(t0) = pose_sent.take() {
                        if t0 >= record_from {
                            lat.record(now - t0);
                        }
                    }
                }
                let _ = sim_side.send_to(&b1[..n], sim).await;
            }
            r = sim_side.recv_from(&mut b2) => {
                let Ok((n, _)) = r else { continue };
                let now = Instant::now();
                if let Some(tb) = local_position_time_ms(&b2[..n]) {
                    // The wall instant this boat's vehicle clock started, seen from here:
                    // the earliest estimate is the one with the least delay.
                    let (base, tb0) = first_pose.get_or_insert((now, tb));
                    let vehicle = Duration::from_millis(u64::from(tb.wrapping_sub(*tb0)));
                    let start = now.checked_sub(vehicle).unwrap_or(*base);
                    *base = (*base).min(start);
                    if now >= record_from {
                        lag.record(start - *base);
                    }
                }
                if let Some(to) = bridge {
                    let _ = bridge_side.send_to(&b2[..n], to).await;
                    if frame_msgid(&b2[..n]).is_some_and(is_pose) {
                        pose_sent = Some(Instant::now());
                    }
                }
            }
        }
    }
}

/// `time_boot_ms` of a MAVLink 2 LOCAL_POSITION_NED (id 32; its first field).
fn local_position_time_ms(d: &[u8]) -> Option<u32> {
    (frame_msgid(d) == Some(32) && d[0] == 0xFD && d.len() >= 14)
        .then(|| u32::from_le_bytes([d[10], d[11], d[12], d[13]]))
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("latency-probe: {e}");
            std::process::exit(2);
        }
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    let lat = Arc::new(Latency::default());
    let lag = Arc::new(Latency::default());
    let result: Result<(), String> = rt.block_on(async {
        let (l1, l2) = (Arc::clone(&lat), Arc::clone(&lag));
        let mut usr1 =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::user_defined1())
                .map_err(|e| format!("SIGUSR1: {e}"))?;
        tokio::spawn(async move {
            while usr1.recv().await.is_some() {
                l1.reset();
                l2.reset();
            }
        });
        let start = Instant::now();
        let (record_from, stop) = (start + args.warmup, start + args.warmup + args.duration);
        let mut tasks = Vec::new();
        for k in 0..args.boats {
            let listen = port_plus(args.listen, k)?;
            let sim = port_plus(args.forward, k)?;
            let bridge_side = UdpSocket::bind(listen)
                .await
                .map_err(|e| format!("bind {listen}: {e}"))?;
            let sim_side = UdpSocket::bind("127.0.0.1:0")
                .await
                .map_err(|e| format!("bind: {e}"))?;
            tasks.push(tokio::spawn(relay(
                bridge_side,
                sim_side,
                sim,
                Arc::clone(&lat),
                Arc::clone(&lag),
                record_from,
                stop,
            )));
        }
        println!("latency-probe: relaying {} boats", args.boats);
        let all = async {
            for t in tasks {
                let _ = t.await;
            }
        };
        tokio::select! {
            () = all => {}
            _ = tokio::signal::ctrl_c() => {}
        }
        Ok(())
    });
    if let Err(e) = result {
        eprintln!("latency-probe: {e}");
        std::process::exit(1);
    }
    let l = lag.summary();
    let report = format!(
        "{{\n\"setpoint_latency\": {},\n\"vehicle_time_lag_us\": {}\n}}\n",
        lat.report_json(),
        serde_json::to_string(&l).unwrap_or_default()
    );
    match &args.out {
        Some(p) => {
            if let Err(e) = std::fs::write(p, &report) {
                eprintln!("latency-probe: {p}: {e}");
                std::process::exit(1);
            }
        }
        None => print!("{report}"),
    }
    let s = lat.summary();
    eprintln!(
        "latency-probe: {} samples, p50 {:.1} us, p99 {:.1} us, max {:.1} us",
        s.samples, s.p50_us, s.p99_us, s.max_us
    );
    eprintln!(
        "latency-probe: vehicle time lag behind wall: p50 {:.1} us, p99 {:.1} us, max {:.1} us",
        l.p50_us, l.p99_us, l.max_us
    );
}
