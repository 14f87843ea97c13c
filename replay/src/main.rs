//! `replay`: the replay service as its own process.

fn main() -> anyhow::Result<()> {
    Ok(())
}
