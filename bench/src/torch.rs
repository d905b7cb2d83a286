//! `metahrl bench learner --torch PY`: the learner bench in rounds beside its PyTorch reference
//! (`scripts/torch_learner_baseline.py`, embedded in the binary and piped to PY), and the
//! ratios the targets are stated in.

use anyhow::{Context, Result, bail};

type JsonObject = serde_json::Map<String, serde_json::Value>;

/// The PyTorch reference of `metahrl bench learner` (CleanRL-style PPO update, autograd MAML).
const TORCH_BASELINE: &str = include_str!("../../scripts/torch_learner_baseline.py");

/// One run of the PyTorch reference (`--repeats 1`, one thread) as a JSON object.
fn torch_round(python: &std::path::Path, dtype: &str) -> Result<JsonObject> {
    use std::io::Write;
    let mut child = std::process::Command::new(python)
        .args(["-", "--repeats", "1", "--threads", "1", "--dtype", dtype])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .with_context(|| format!("--torch: cannot run {}", python.display()))?;
    child
        .stdin
        .take()
        .context("stdin was piped")?
        .write_all(TORCH_BASELINE.as_bytes())
        .context("--torch: writing the baseline script")?;
    let out = child.wait_with_output().context("--torch: waiting for the baseline")?;
    if !out.status.success() {
        bail!("--torch: the PyTorch baseline failed ({}); is torch installed (scripts/setup_torch.sh)?", out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    match serde_json::from_str(text.trim()).context("--torch: the baseline printed no JSON line")? {
        serde_json::Value::Object(m) => Ok(m),
        other => bail!("--torch: expected a JSON object, got {other}"),
    }
}

/// Median of each numeric key over the rounds.
fn median_keys(rounds: &[JsonObject]) -> JsonObject {
    let mut out = serde_json::Map::new();
    for key in rounds[0].keys() {
        let mut v: Vec<f64> = rounds.iter().filter_map(|r| r.get(key).and_then(|x| x.as_f64())).collect();
        if v.len() == rounds.len() {
            v.sort_by(f64::total_cmp);
            out.insert(key.clone(), v[v.len() / 2].into());
        } else if let Some(x) = rounds[0].get(key) {
            out.insert(key.clone(), x.clone());
        }
    }
    out
}

/// `metahrl bench learner --torch PY`: `rounds` rounds, each one run of the PyTorch reference
/// (f32 and f64) and one of ours, back to back, so that every ratio compares runs that shared
/// the machine's state of the moment; the ratios' medians over the rounds are the figures. All
/// times are single-thread CPU seconds on both sides.
pub fn beside_torch(python: &std::path::Path, rounds: usize) -> Result<()> {
    let as_map = |v: serde_json::Value| match v {
        serde_json::Value::Object(m) => m,
        _ => unreachable!("a struct serialises as an object"),
    };
    let (mut ours, mut t32, mut t64) = (Vec::new(), Vec::new(), Vec::new());
    let mut ratios: Vec<JsonObject> = Vec::new();
    for round in 0..rounds {
        tracing::info!(round, rounds, "learner bench round");
        let a = torch_round(python, "float32")?;
        let b = torch_round(python, "float64")?;
        let r = crate::learner::run(1)?;
        let f = |m: &JsonObject, k: &str| -> Result<f64> {
            m.get(k).and_then(|x| x.as_f64()).with_context(|| format!("the PyTorch baseline has no {k}"))
        };
        let mut q = serde_json::Map::new();
        q.insert("ppo_update_speedup".into(), (f(&a, "ppo_update_cpu_s")? / r.ppo_update_s).into());
        let so32 = r.maml_meta_step_s_second_order / f(&a, "maml_meta_step_cpu_s_second_order")?;
        let fo32 = r.maml_meta_step_s_first_order / f(&a, "maml_meta_step_cpu_s_first_order")?;
        let so64 = r.maml_meta_step_s_second_order_f64 / f(&b, "maml_meta_step_cpu_s_second_order")?;
        let fo64 = r.maml_meta_step_s_first_order_f64 / f(&b, "maml_meta_step_cpu_s_first_order")?;
        q.insert("maml_second_order_f32_time_fraction".into(), so32.into());
        q.insert("maml_first_order_f32_time_fraction".into(), fo32.into());
        q.insert("maml_second_order_f64_time_fraction".into(), so64.into());
        q.insert("maml_first_order_f64_time_fraction".into(), fo64.into());
        ratios.push(q);
        ours.push(as_map(serde_json::to_value(&r)?));
        t32.push(a);
        t64.push(b);
    }
    let ratios = median_keys(&ratios);
    let get = |k: &str| ratios.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
    let report = serde_json::json!({
        "rounds": rounds,
        "ratios": ratios,
        "targets": {
            "ppo_update_speedup_at_least_10": get("ppo_update_speedup") >= 10.0,
            "maml_second_order_f32_time_fraction_at_most_0.2": get("maml_second_order_f32_time_fraction") <= 0.2,
        },
        "metahrl": median_keys(&ours),
        "torch_float32": median_keys(&t32),
        "torch_float64": median_keys(&t64),
    });
    println!("{report}");
    Ok(())
}
