//! The figures of `pnp bench learner --json`:
//! `cargo run --release -p pnp-discriminator --example bench_learner -- [threads]`
fn main() -> anyhow::Result<()> {
    let opts = pnp_learner::bench::BenchOpts { threads: std::env::args().nth(1).map(|s| s.parse().unwrap()), ..Default::default() };
    println!("{}", serde_json::to_string_pretty(&pnp_discriminator::bench::bench_learner(&opts)?)?);
    Ok(())
}
