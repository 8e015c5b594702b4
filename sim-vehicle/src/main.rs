//! `flotilla-sim`: N simulated Cybership II boats speaking MAVLink over UDP.

fn main() {
    eprintln!("flotilla-sim: the MAVLink vehicle is not built yet");
    std::process::exit(2);
}
