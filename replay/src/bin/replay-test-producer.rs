//! A small test producer for the end-to-end test.

fn main() -> anyhow::Result<()> {
    Ok(())
}
