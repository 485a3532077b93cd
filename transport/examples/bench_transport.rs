//! `cargo run --release -p pnp-transport --example bench_transport [-- --quick]`: prints the
//! transport benchmark as JSON (what `pnp bench transport --json` prints).
fn main() -> anyhow::Result<()> {
    let mut opts = pnp_transport::BenchTransportOpts::default();
    if std::env::args().any(|a| a == "--quick") {
        opts.throughput_chunks = 200;
        opts.latency_samples = 100;
        opts.weight_samples = 50;
    }
    println!("{}", serde_json::to_string_pretty(&pnp_transport::bench_transport(&opts)?)?);
    Ok(())
}
