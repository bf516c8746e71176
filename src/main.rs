//! The `hislam` command line.

fn main() -> anyhow::Result<()> {
    let _registry = hislam_actors::registry();
    Ok(())
}
