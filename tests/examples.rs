//! Every job file the repository ships (`examples/`, `presets/`, `deploy/`, the kept experiments)
//! is a valid job: a README command that starts from one must not fail on its first line.

use std::path::{Path, PathBuf};

fn job_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    files
}

#[test]
fn shipped_job_files_are_valid_jobs() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut checked = 0;
    let dirs = [
        "examples",
        "presets",
        "deploy",
        "docs/experiments",
        "docs/experiments/adaptation",
        "docs/experiments/learn",
        "docs/experiments/maze",
    ];
    for dir in dirs {
        for path in job_files(&root.join(dir)) {
            let text = std::fs::read_to_string(&path).unwrap();
            let value: serde_json::Value = serde_json::from_str(&text).unwrap();
            // SubmitJob bodies (`{"spec": ...}`) and bare specs both occur.
            let spec = value.get("spec").map_or(text.clone(), |s| s.to_string());
            if let Err(e) = metahrl_job::JobSpec::from_json(&spec) {
                panic!("{}: {e}", path.display());
            }
            checked += 1;
        }
    }
    assert!(checked >= 40, "found {checked} job files");
}

#[test]
fn the_inline_example_mixes_presets_and_inline_configurations() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("examples/my-robot.json")).unwrap();
    let value: serde_json::Value = serde_json::from_str(&text).unwrap();
    let spec = metahrl_job::JobSpec::from_json(&value["spec"].to_string()).unwrap();
    for list in [&spec.table1_presets, &spec.table2_presets] {
        assert!(list.iter().any(|c| c.preset().is_some()) && list.iter().any(|c| c.preset().is_none()));
    }
    assert!(matches!(spec.training_distribution.friction, metahrl_core::config::FrictionRange::PerAxis(_)));
    assert!(matches!(spec.training_distribution.ankle_scale, metahrl_core::config::AnkleRange::PerLeg(_)));
}
