//! The same JSON line as `metahrl bench learner --json`, without building the whole binary:
//! `cargo run --release -p metahrl-learner --example bench_learner`.

fn main() -> Result<(), metahrl_learner::LearnerError> {
    let report = metahrl_learner::bench::run(3)?;
    println!("{}", serde_json::to_string(&report).expect("the report is plain numbers"));
    Ok(())
}
