//! `cargo run --release -p pnp-learner --example bench_ppo -- [threads] [hidden] [minibatch] [device]`
//! e.g. `-- 2 256,256 256 cpu` (the thesis sizes) or `-- 2 64,64 64 cpu` (SB3's defaults).
fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let mut opts = pnp_learner::bench::BenchOpts { threads: a.get(1).map(|s| s.parse().unwrap()), ..Default::default() };
    if let Some(h) = a.get(2) {
        opts.hidden = h.split(',').map(|x| x.parse().unwrap()).collect();
    }
    if let Some(m) = a.get(3) {
        opts.minibatch_size = m.parse()?;
    }
    if let Some(d) = a.get(4) {
        opts.device = d.clone();
    }
    println!("{}", serde_json::to_string_pretty(&pnp_learner::bench::bench_ppo(&opts)?)?);
    Ok(())
}
