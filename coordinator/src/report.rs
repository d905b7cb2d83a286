//! Writes a job's user-facing files into its directory: `metrics.csv`, `report.md`,
//! `figure2_<preset>.png` (reward vs updates, each initialisation) and `training_curves.png`.

use std::path::Path;

use crate::plot::{Chart, PlotError, Series, write_png};
use crate::results::{figure2_curve, metrics_csv, report_md};
use crate::store::{JobRecord, MetricRow};

const SIZE: (u32, u32) = (900, 600);
/// The metric the training curves plot.
pub const RETURN_METRIC: &str = "charts/episodic_return";

fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

/// Writes every file; returns the plot file names written.
pub fn write_all(dir: &Path, job: &JobRecord, metrics: &[MetricRow]) -> Result<Vec<String>, PlotError> {
    std::fs::create_dir_all(dir)?;
    write_atomic(&dir.join("metrics.csv"), &metrics_csv(metrics))?;
    let mut plots = Vec::new();
    for &preset in &job.spec.table1_presets {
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
            title: format!("Figure 2: {}", preset.name()),
            x_label: "gradient updates".into(),
            y_label: "mean reward (over skills)".into(),
            series,
            markers: true,
        };
        write_png(&dir.join(&name), &chart, SIZE)?;
        plots.push(name);
    }
    // Training curves: the return of every skill-training unit against the unit's env steps
    // (MAML and pre-training have the same sample budget, so the curves span the same range).
    let mut series: Vec<Series> = Vec::new();
    for row in metrics.iter().filter(|r| r.stage == "skills") {
        let Some(&(_, value)) = row.metrics.iter().find(|(n, _)| n == RETURN_METRIC) else { continue };
        let label = row.unit.trim_start_matches("skills/").to_owned();
        match series.iter_mut().find(|s| s.label == label) {
            Some(s) => s.points.push((row.unit_env_steps as f64, value)),
            None => series.push(Series { label, points: vec![(row.unit_env_steps as f64, value)] }),
        }
    }
    if !series.is_empty() {
        let chart = Chart {
            title: "Skill training".into(),
            x_label: "env steps of the unit".into(),
            y_label: RETURN_METRIC.into(),
            series,
            markers: false,
        };
        write_png(&dir.join("training_curves.png"), &chart, SIZE)?;
        plots.push("training_curves.png".to_owned());
    }
    write_atomic(&dir.join("report.md"), &report_md(job, &plots))?;
    Ok(plots)
}
