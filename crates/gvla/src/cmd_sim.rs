//! `gvla sim` (being built; see the issue that owns it).

#[derive(clap::Args, Debug, Clone)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`gvla sim` is not built yet")
}
