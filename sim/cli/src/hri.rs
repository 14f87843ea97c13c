//! `sim hri-map` (filled in below).

use anyhow::Result;

/// Flags of `sim hri-map`.
#[derive(clap::Args, Debug)]
pub struct HriArgs {}

pub fn hri_map(_a: HriArgs) -> Result<()> {
    anyhow::bail!("not yet")
}
