//! The report links one video per skill, filmed when the skills stage ends by the
//! film the binary hands over; a film that fails (no EGL) leaves the job intact and the report
//! names the missing videos; a video that failed once is filmed again before the job succeeds.

use std::sync::Arc;
use std::time::Duration;

use crate::common::{FakeTrainer, tiny_spec};
use metahrl_coordinator::embedded::{self, RunOptions};
use metahrl_coordinator::store::JobStatus;
use metahrl_coordinator::{SkillClip, SkillFilm};

async fn run_with(film: SkillFilm) -> std::path::PathBuf {
    run_with_record(film).await.1
}

/// [`run_with`], with the job's final record.
async fn run_with_record(film: SkillFilm) -> (metahrl_coordinator::store::JobRecord, std::path::PathBuf) {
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
    (record, job_dir)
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
async fn a_film_that_fails_leaves_the_job_intact_and_the_report_says_which_videos_are_missing() {
    let film: SkillFilm = Arc::new(|_: &SkillClip| Err("MuJoCo offscreen rendering failed (no EGL)".into()));
    let (record, dir) = run_with_record(film).await;
    // GetJob says so too: the job succeeded without them.
    let error = record.error.expect("a job without its videos says so");
    assert!(error.starts_with("succeeded without 4 skill video(s): "), "{error}");
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for skill in ["px", "mx", "py", "my"] {
        let video = format!("videos/{skill}__maml_second_order.png");
        assert!(!dir.join(&video).exists(), "{video}");
        let line = format!("- **missing**: `{video}` could not be filmed: MuJoCo offscreen rendering failed (no EGL)");
        assert!(report.contains(&line), "{report}");
        assert!(!report.contains(&format!("![{video}]")), "{report}");
    }
}

/// A video whose filming failed when the skills stage ended (a full disk, since freed) is
/// filmed again before the job succeeds: the job does not succeed with one video missing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_video_that_failed_once_is_filmed_again_before_the_job_succeeds() {
    let failed = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let once = failed.clone();
    let film: SkillFilm = Arc::new(move |clip: &SkillClip| {
        if clip.skill.name() == "-x" && !once.swap(true, std::sync::atomic::Ordering::SeqCst) {
            return Err("writing the video: No space left on device (os error 28)".into());
        }
        std::fs::write(&clip.out, clip.skill.name()).map_err(|e| e.to_string())
    });
    let dir = run_with(film).await;
    assert!(failed.load(std::sync::atomic::Ordering::SeqCst), "the film failed once");
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for skill in ["px", "mx", "py", "my"] {
        let video = format!("videos/{skill}__maml_second_order.png");
        assert!(dir.join(&video).exists(), "{video} was not filmed again");
        assert!(report.contains(&format!("![{video}]({video})")), "{report}");
    }
    assert!(!report.contains("**missing**"), "{report}");
    let left: Vec<_> = std::fs::read_dir(dir.join("videos"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".png"))
        .collect();
    assert!(left.is_empty(), "files left beside the videos: {left:?}");
}

/// A disk that filled during the later stages refused the video's second try too (and its
/// `.missing` marker), and the job succeeded with a video neither linked nor named. A video
/// missing for a passing reason keeps the job running until it is filmed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_does_not_succeed_while_a_video_is_missing_for_a_full_disk() {
    let failures = Arc::new(std::sync::atomic::AtomicU32::new(0));
    let counted = failures.clone();
    let film: SkillFilm = Arc::new(move |clip: &SkillClip| {
        // When the skills stage ends and when the job would end: the disk is still full.
        if clip.skill.name() == "-x" && counted.fetch_add(1, std::sync::atomic::Ordering::SeqCst) < 2 {
            return Err("writing the video: No space left on device (os error 28)".into());
        }
        std::fs::write(&clip.out, clip.skill.name()).map_err(|e| e.to_string())
    });
    let (record, dir) = run_with_record(film).await;
    assert!(failures.load(std::sync::atomic::Ordering::SeqCst) >= 3, "the video was not tried a third time");
    assert_eq!(record.error, None);
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for skill in ["px", "mx", "py", "my"] {
        let video = format!("videos/{skill}__maml_second_order.png");
        assert!(dir.join(&video).exists(), "the job succeeded without {video}");
        assert!(report.contains(&format!("![{video}]({video})")), "{report}");
    }
    assert!(!report.contains("**missing**"), "{report}");
}
