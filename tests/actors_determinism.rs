//! The promise, with real `metahrl actor` processes and real Ant rollouts: one batch run by 1
//! actor, by 4 actors, and by 4 actors of which one is SIGKILLed while it holds a task, gives
//! byte-identical trajectories, equal to running the tasks in process.

use std::path::Path;
use std::time::{Duration, Instant};

use metahrl_actor::fixtures::{ActorProcs, skill_tasks, spawn_actors};
use metahrl_actor::transport::TransportKind;
use metahrl_core::{RolloutTask, Trajectory};
use metahrl_trainer::pool::{Pool, PoolConfig};

const TOKEN: &str = "determinism-test-token";

struct Setup {
    rt: tokio::runtime::Runtime,
    pool: Pool,
    learner: String,
    _stop: tokio::sync::oneshot::Sender<()>,
}

fn setup() -> Setup {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let pool = Pool::new(PoolConfig {
        token: Some(TOKEN.into()),
        heartbeat_interval_ms: 100,
        heartbeat_timeout_ms: 800,
        // Several chunks per task.
        max_chunk_bytes: 64 << 10,
        ..Default::default()
    })
    .unwrap();
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
    let learner = format!("http://{}", listener.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let p = pool.clone();
    rt.spawn(async move {
        p.serve(listener, async {
            let _ = rx.await;
        })
        .await
    });
    Setup { rt, pool, learner, _stop: tx }
}

fn exe() -> &'static Path {
    Path::new(env!("CARGO_BIN_EXE_metahrl"))
}

fn digests(ts: &[Trajectory]) -> Vec<[u8; 32]> {
    ts.iter().map(Trajectory::digest).collect()
}

fn run_batch(s: &Setup, tasks: Vec<RolloutTask>, victim: Option<&mut ActorProcs>) -> Vec<Trajectory> {
    let pool = s.pool.clone();
    let batch = s.rt.spawn(async move { tokio::time::timeout(Duration::from_secs(90), pool.run(tasks)).await });
    if let Some(procs) = victim {
        // Kill actor-0 while it holds a task (issued, result not yet complete).
        let until = Instant::now() + Duration::from_secs(60);
        while s.pool.tasks_held_by("actor-0").is_empty() {
            assert!(Instant::now() < until, "actor-0 never took a task");
            std::thread::sleep(Duration::from_millis(1));
        }
        procs.0[0].kill().unwrap(); // SIGKILL
        procs.0[0].wait().unwrap();
    }
    s.rt.block_on(batch).unwrap().expect("batch timed out").unwrap()
}

#[test]
fn one_four_and_four_with_a_kill_give_identical_bytes() {
    // 12 tasks of 600 Ant steps (two episodes of 300), long enough that a kill lands mid-task.
    let tasks = skill_tasks(12, 600, 300, 2026);
    let want: Vec<_> = tasks.iter().map(|t| metahrl_actor::rollout::run(t).unwrap().digest()).collect();

    let s = setup();
    let _one = spawn_actors(exe(), &s.learner, TOKEN, TransportKind::Grpc, 1, 1, &[]).unwrap();
    assert_eq!(digests(&run_batch(&s, tasks.clone(), None)), want, "1 actor");
    drop(_one);
    drop(s);

    let s = setup();
    let _four = spawn_actors(exe(), &s.learner, TOKEN, TransportKind::Grpc, 4, 1, &[]).unwrap();
    assert_eq!(digests(&run_batch(&s, tasks.clone(), None)), want, "4 actors");
    drop(_four);
    drop(s);

    for transport in [TransportKind::Grpc, TransportKind::Iceoryx2] {
        let s = setup();
        let mut four = spawn_actors(exe(), &s.learner, TOKEN, transport, 4, 1, &[]).unwrap();
        let got = run_batch(&s, tasks.clone(), Some(&mut four));
        assert_eq!(digests(&got), want, "4 actors, one killed, {transport:?}");
        let c = s.pool.counters();
        assert!(c.actors_lost >= 1 && c.tasks_reissued >= 1, "{c:?}");
        assert_eq!(c.tasks_completed, 12, "{c:?}");
    }
}

#[test]
fn an_actor_with_a_wrong_token_exits_refused() {
    let s = setup();
    let mut procs = spawn_actors(exe(), &s.learner, "not-the-token", TransportKind::Grpc, 1, 1, &[]).unwrap();
    let until = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(st) = procs.0[0].try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < until, "refused actor did not exit");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(!status.success());
    assert!(s.pool.actors().is_empty());
    assert_eq!(s.pool.counters().auth_refused, 1);
}
