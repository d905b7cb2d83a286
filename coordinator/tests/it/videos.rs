//! Issue 18: the report links one video per skill, filmed when the skills stage ends by the
//! film the binary hands over; a film that fails (no EGL) leaves the job and report intact.

use std::sync::Arc;
use std::time::Duration;

use crate::common::{FakeTrainer, tiny_spec};
use metahrl_coordinator::embedded::{self, RunOptions};
use metahrl_coordinator::store::JobStatus;
use metahrl_coordinator::{SkillClip, SkillFilm};

async fn run_with(film: SkillFilm) -> std::path::PathBuf {
    let dir = tempfile::tempdir().unwrap().keep();
    let options = RunOptions { film: Some(film), ..Default::default() };
    let run = embedded::run(
        tiny_spec(9),
        dir.clone(),
        Arc::new(FakeTrainer::default()),
        options,
        std::future::pending(),
        |_| {},
    );
    // A liveness bound, not a benchmark.
    let (record, job_dir) = tokio::time::timeout(Duration::from_secs(120), run).await.expect("run finished").unwrap();
    assert_eq!(record.status, JobStatus::Succeeded, "{:?}", record.error);
    job_dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_report_links_one_video_per_skill() {
    let film: SkillFilm = Arc::new(|clip: &SkillClip| {
        assert!(clip.policy.exists(), "filmed before its policy was written");
        std::fs::write(&clip.out, clip.skill.name()).map_err(|e| e.to_string())
    });
    let dir = run_with(film).await;
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for skill in ["px", "mx", "py", "my"] {
        let video = format!("videos/{skill}__maml_second_order.png");
        assert!(dir.join(&video).exists(), "{video}");
        assert!(report.contains(&format!("![{video}]({video})")), "{report}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_film_that_fails_leaves_the_job_and_the_report_without_videos() {
    let film: SkillFilm = Arc::new(|_: &SkillClip| Err("MuJoCo offscreen rendering failed (no EGL)".into()));
    let dir = run_with(film).await;
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(!report.contains("## Skill videos"), "{report}");
}
