//! `flotilla simulate` arguments and entry point.

/// Arguments of `flotilla simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {}

/// Run `flotilla simulate`.
///
/// # Errors
/// Always, until the scenario runner exists.
pub fn run(_args: SimulateArgs) -> anyhow::Result<()> {
    anyhow::bail!("flotilla simulate is not built yet")
}
