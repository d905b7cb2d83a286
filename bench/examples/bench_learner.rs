//! The same JSON line as `metahrl bench learner --json`, without building the whole binary:
//! `cargo run --release -p metahrl-bench --example bench_learner [REPEATS]` (default 3, as
//! the CLI; the closing figures use 5).

fn main() -> Result<(), metahrl_learner::LearnerError> {
    let repeats = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(3);
    let report = metahrl_bench::learner_bench(repeats)?;
    println!("{}", serde_json::to_string(&report).expect("the report is plain numbers"));
    Ok(())
}
