//! The node's latency benchmark (see `owas::ros::bench`). Run it inside a loopback-only
//! network namespace, e.g. through `scripts/ci_ros.sh --bench`:
//!
//!     cargo run --release --example node_bench [-- SECONDS]

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("OWAS_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let mut opts = owas::ros::bench::BenchOptions::default();
    if let Some(s) = std::env::args().nth(1) {
        opts.seconds = s.parse()?;
    }
    if let Ok(d) = std::env::var("ROS_DOMAIN_ID") {
        if let Ok(d) = d.parse() {
            opts.domain_id = d;
        }
    }
    let r = owas::ros::bench::run(&opts)?;
    println!("{}", owas::ros::bench::markdown(&r));
    println!("{}", serde_json::to_string(&r)?);
    Ok(())
}
