//! Rendering gives its memory back: each thread that drew with a renderer once kept that
//! renderer's EGL context (and Mesa's buffers, tens of MB) for good, since the context was
//! destroyed while still current and the thread then ended; a coordinator filming four skills
//! per job on fresh worker threads grew by about 130 MB per job.

/// Resident set size of this process, bytes.
fn rss_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").expect("Linux has /proc/self/statm");
    let pages: u64 = statm.split_whitespace().nth(1).and_then(|p| p.parse().ok()).expect("statm's second field");
    pages * 4096
}

/// One picture drawn on a thread of its own, as a job's unit workers draw each skill's video.
fn render_on_a_new_thread(out: std::path::PathBuf) {
    std::thread::spawn(move || {
        metahrl_actor::render::render_ant(&metahrl_core::EnvConfig::default(), 240, 180, 0, &out)
            .expect("offscreen rendering works here (EGL, as `metahrl render` needs)")
    })
    .join()
    .expect("the render thread does not panic");
}

#[test]
fn renderers_on_threads_that_end_do_not_accumulate() {
    let dir = std::env::temp_dir().join(format!("metahrl-render-memory-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    // The first renders load EGL, Mesa and MuJoCo's own state, which stay.
    for i in 0..2 {
        render_on_a_new_thread(dir.join(format!("warm-{i}.png")));
    }
    let before = rss_bytes();
    const RENDERS: u64 = 12;
    for i in 0..RENDERS {
        render_on_a_new_thread(dir.join(format!("{i}.png")));
    }
    let grown = rss_bytes().saturating_sub(before);
    let _ = std::fs::remove_dir_all(&dir);
    // Each kept context held about 35 MB (12 renders: over 400 MB); what is left is the
    // allocator's reuse of freed memory, bounded generously.
    assert!(grown < 160 << 20, "RSS grew by {} MB over {RENDERS} renders on threads that ended", grown >> 20);
}
