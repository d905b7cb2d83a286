//! Writes a job's user-facing files into its directory: `metrics.csv`, `report.md`,
//! `results.json` (the tables as data, with their digest, each unit's wall time and the spec),
//! `figure2_<preset>.png` (reward vs updates, each initialisation), `training_curves.png`
//! (skills) and `master_curves.png` (the master's success rate while it trains).

use std::path::Path;

use crate::plot::{Chart, PlotError, Series, write_png};
use crate::results::{figure2_curve, metrics_csv, report_md};
use crate::store::{JobRecord, MetricRow};

const SIZE: (u32, u32) = (900, 600);
/// Points per training curve: each is the mean of that fraction of the unit's iterations.
const CURVE_BINS: usize = 100;
/// The metric the training curves plot.
pub const RETURN_METRIC: &str = "charts/episodic_return";

/// Writes `path` whole or not at all; an error names the file (and keeps its kind, so that a
/// full disk still reads as one).
fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    metahrl_core::fs::write_atomic(path, text.as_bytes())
        .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))
}

/// Writes every file; returns the plot file names written.
pub fn write_all(dir: &Path, job: &JobRecord, metrics: &[MetricRow]) -> Result<Vec<String>, PlotError> {
    std::fs::create_dir_all(dir)?;
    write_atomic(&dir.join("metrics.csv"), &metrics_csv(metrics))?;
    crate::tensorboard::write_job(&dir.join("tensorboard"), metrics)
        .map_err(|e| PlotError::Io(std::io::Error::other(e)))?;
    let mut plots = Vec::new();
    for preset in &job.spec.table1_presets {
        let series: Vec<Series> = job
            .spec
            .inits()
            .into_iter()
            .filter_map(|init| {
                let curve = figure2_curve(&job.results, preset, init)?;
                Some(Series {
                    label: init.name().to_owned(),
                    points: curve.iter().enumerate().map(|(i, &r)| (i as f64, r)).collect(),
                })
            })
            .collect();
        if series.is_empty() {
            continue;
        }
        let name = format!("figure2_{}.png", preset.name());
        let chart = Chart {
            title: format!("Figure 2: {}", crate::results::config_label(preset)),
            x_label: "gradient updates".into(),
            y_label: "mean reward (over skills)".into(),
            series,
            markers: true,
        };
        write_png(&dir.join(&name), &chart, SIZE)?;
        plots.push(name);
    }
    // Training curves: the return of every training unit against the unit's env steps (MAML
    // and pre-training have the same sample budget, so the skill curves span the same range).
    let curves = [
        ("skills", "Skill training", "training_curves.png", RETURN_METRIC),
        ("master", "Master training (maze)", "master_curves.png", "charts/success_rate"),
    ];
    for (stage, title, file, metric) in curves {
        let mut series = unit_series(metrics, stage, metric);
        if series.is_empty() {
            continue;
        }
        // Thousands of PPO updates of two episodes each are noise point by point.
        for s in &mut series {
            s.points = crate::plot::binned(&s.points, CURVE_BINS);
        }
        let chart = Chart {
            title: title.into(),
            x_label: "env steps of the unit".into(),
            y_label: format!("{metric} (mean of each {CURVE_BINS}th)"),
            series,
            markers: false,
        };
        write_png(&dir.join(file), &chart, SIZE)?;
        plots.push(file.to_owned());
    }
    write_atomic(&dir.join("report.md"), &report_md(job, &plots, &skill_videos(dir), &missing_videos(dir)))?;
    write_atomic(&dir.join("results.json"), &results_json(job, metrics))?;
    Ok(plots)
}

/// The skill videos the pipeline filmed (`videos/*.png`, see `Pipeline::film_skills`), as
/// paths relative to the job directory, sorted.
fn skill_videos(dir: &Path) -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(dir.join(crate::pipeline::VIDEO_DIR)) else { return Vec::new() };
    let mut names: Vec<String> = entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .map(|n| format!("{}/{n}", crate::pipeline::VIDEO_DIR))
        .collect();
    names.sort();
    names
}

/// The file beside a skill video that says why it could not be filmed.
pub fn missing_marker(video: &Path) -> std::path::PathBuf {
    let mut name = video.as_os_str().to_owned();
    name.push(".missing");
    std::path::PathBuf::from(name)
}

/// The skill videos that could not be filmed (a `<video>.missing` beside no video), with why,
/// sorted: the report names each, so a job never succeeds with a video silently missing.
fn missing_videos(dir: &Path) -> Vec<(String, String)> {
    let videos = dir.join(crate::pipeline::VIDEO_DIR);
    let Ok(entries) = std::fs::read_dir(&videos) else { return Vec::new() };
    let mut out: Vec<(String, String)> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let video = name.strip_suffix(".missing")?.to_owned();
            if videos.join(&video).exists() {
                return None;
            }
            let why = std::fs::read_to_string(e.path()).unwrap_or_else(|e| format!("(its reason cannot be read: {e})"));
            Some((format!("{}/{video}", crate::pipeline::VIDEO_DIR), why))
        })
        .collect();
    out.sort();
    out
}

/// One series per unit of `stage`: `metric` against the unit's env steps.
fn unit_series(metrics: &[MetricRow], stage: &str, metric: &str) -> Vec<Series> {
    let mut series: Vec<Series> = Vec::new();
    for row in metrics.iter().filter(|r| r.stage == stage) {
        let Some(&(_, value)) = row.metrics.iter().find(|(n, _)| n == metric) else { continue };
        let label = row.unit.trim_start_matches(stage).trim_start_matches('/').to_owned();
        match series.iter_mut().find(|s| s.label == label) {
            Some(s) => s.points.push((row.unit_env_steps as f64, value)),
            None => series.push(Series { label, points: vec![(row.unit_env_steps as f64, value)] }),
        }
    }
    series
}

fn results_json(job: &JobRecord, metrics: &[MetricRow]) -> String {
    let unit_wall_s: Vec<serde_json::Value> = metrics
        .iter()
        .filter_map(|r| {
            let (_, s) = r.metrics.iter().find(|(n, _)| n == "time/unit_wall_s")?;
            Some(serde_json::json!({ "unit": r.unit, "wall_s": s }))
        })
        .collect();
    // Every check of the skill gate (`hyperparameters.skill_gate`), in unit and attempt order:
    // which skills were trained again, and how fast each attempt walked.
    let skill_gate: Vec<serde_json::Value> = metrics
        .iter()
        .filter_map(|r| {
            let get = |k: &str| r.metrics.iter().find(|(n, _)| n == k).map(|&(_, v)| v);
            Some(serde_json::json!({
                "unit": r.unit,
                "attempt": get("gate/attempt")?,
                "forward_velocity_m_s": get("gate/forward_velocity_m_s"),
                "perp_velocity_m_s": get("gate/perp_velocity_m_s"),
                "return": get("gate/return"),
                "passed": get("gate/passed") == Some(1.0),
            }))
        })
        .collect();
    let value = serde_json::json!({
        "job_id": job.id,
        "status": job.status.name(),
        "name": job.spec.name,
        "seed": job.spec.seed,
        "results_digest": crate::service::results_message(job).results_digest,
        "results": job.results,
        "unit_wall_s": unit_wall_s,
        "skill_gate": skill_gate,
        // The whole job as submitted, so that the numbers can be read against their budget.
        "spec": job.spec,
    });
    serde_json::to_string_pretty(&value).expect("a JSON value always serialises")
}
