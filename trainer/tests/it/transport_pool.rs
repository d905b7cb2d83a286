//! The pool and both transports, in process: identical bytes over gRPC and iceoryx2 (synthetic
//! and real Ant rollouts), refused tokens, malformed chunks rejected and counted while the batch
//! stays intact, a silent actor's task re-issued, a failing task failing the batch, and one
//! actor serving two pools within its threads.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use metahrl_actor::fixtures::skill_tasks;
use metahrl_actor::transport::TransportKind;
use metahrl_actor::transport::grpc::request;
use metahrl_actor::worker::{self, ActorConfig, ActorError, RolloutFn};
use metahrl_core::{RolloutTask, Trajectory};
use metahrl_proto::pb;
use metahrl_proto::pb::actor_gateway_client::ActorGatewayClient;
use metahrl_proto::rollout as wire;
use metahrl_trainer::pool::{Pool, PoolConfig, PoolError};
use tokio::sync::{oneshot, watch};

/// An in-process actor, running on the harness's runtime.
type ActorTask = tokio::task::JoinHandle<Result<(), ActorError>>;

const LIMIT: Duration = Duration::from_secs(60);

struct Harness {
    rt: tokio::runtime::Runtime,
    pool: Pool,
    addr: String,
    stop: Option<oneshot::Sender<()>>,
    actors: Vec<(watch::Sender<bool>, ActorTask)>,
}

impl Harness {
    fn new(config: PoolConfig) -> Self {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let pool = Pool::new(config).unwrap();
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let addr = format!("http://{}", listener.local_addr().unwrap());
        let (tx, rx) = oneshot::channel::<()>();
        let p = pool.clone();
        rt.spawn(async move {
            p.serve(listener, async {
                let _ = rx.await;
            })
            .await
        });
        Harness { rt, pool, addr, stop: Some(tx), actors: Vec::new() }
    }

    fn actor_config(&self, name: &str, transport: TransportKind, token: Option<&str>) -> ActorConfig {
        ActorConfig {
            learner: self.addr.clone(),
            token: token.map(str::to_string),
            name: name.into(),
            worker_threads: 2,
            transport,
            pull_wait_ms: 200,
            ..Default::default()
        }
    }

    fn spawn_actor(&mut self, config: ActorConfig, rollout: RolloutFn) {
        let (tx, rx) = watch::channel(false);
        let h = self.rt.spawn(worker::run(config, rollout, rx));
        self.actors.push((tx, h));
    }

    fn run(&self, tasks: Vec<RolloutTask>) -> Result<Vec<Trajectory>, PoolError> {
        self.rt.block_on(async { tokio::time::timeout(LIMIT, self.pool.run(tasks)).await }).expect("batch timed out")
    }

    fn client(&self) -> ActorGatewayClient<tonic::transport::Channel> {
        let addr = self.addr.clone();
        self.rt.block_on(async move { ActorGatewayClient::connect(addr).await }).unwrap()
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        for (tx, h) in self.actors.drain(..) {
            let _ = tx.send(true);
            let _ = self.rt.block_on(async { tokio::time::timeout(Duration::from_secs(10), h).await });
        }
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

fn pool_config(token: &str) -> PoolConfig {
    PoolConfig {
        token: Some(token.into()),
        heartbeat_interval_ms: 100,
        heartbeat_timeout_ms: 600,
        // Small chunks, so every task travels in several.
        max_chunk_bytes: 16 << 10,
        ..Default::default()
    }
}

fn digests(ts: &[Trajectory]) -> Vec<[u8; 32]> {
    ts.iter().map(Trajectory::digest).collect()
}

#[test]
fn both_transports_deliver_identical_bytes() {
    let synthetic = skill_tasks(6, 300, 120, 5);
    let want: Vec<_> = synthetic.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect();
    // Two real Ant tasks, two episodes of 50 steps each.
    let ant = skill_tasks(2, 100, 50, 6);
    let want_ant: Vec<_> = ant.iter().map(|t| metahrl_actor::rollout::run(t).unwrap().digest()).collect();
    let mut seen = Vec::new();
    for transport in [TransportKind::Grpc, TransportKind::Iceoryx2] {
        let mut h = Harness::new(pool_config("tok"));
        h.spawn_actor(h.actor_config("a", transport, Some("tok")), worker::synthetic_rollout());
        let got = h.run(synthetic.clone()).unwrap();
        assert_eq!(digests(&got), want, "{transport:?}: synthetic trajectories differ");
        assert!(got.iter().all(|t| t.len() == 300));
        drop(h);
        let mut h = Harness::new(pool_config("tok"));
        h.spawn_actor(h.actor_config("b", transport, Some("tok")), worker::ant_rollout());
        let got = h.run(ant.clone()).unwrap();
        assert_eq!(digests(&got), want_ant, "{transport:?}: Ant trajectories differ");
        let c = h.pool.counters();
        assert_eq!(c.rejected(), 0, "{c:?}");
        assert_eq!(c.tasks_completed, 2);
        // 100 skill steps are about 15 KiB: more than one 16 KiB chunk with the summaries.
        assert!(c.chunks_accepted >= 2, "{c:?}");
        seen.push(got);
    }
    assert_eq!(digests(&seen[0]), digests(&seen[1]));
}

#[test]
fn wrong_or_missing_token_is_refused() {
    let mut h = Harness::new(pool_config("right"));
    h.spawn_actor(h.actor_config("stranger", TransportKind::Grpc, Some("wrong")), worker::synthetic_rollout());
    let (_keep_running, handle) = h.actors.pop().unwrap();
    let res = h.rt.block_on(async { tokio::time::timeout(LIMIT, handle).await }).unwrap().unwrap();
    assert!(matches!(res, Err(ActorError::Refused(_))), "{res:?}");
    // Raw calls without a token are refused too, data included.
    let mut client = h.client();
    let err = h.rt.block_on(client.register(request(pb::RegisterRequest::default(), None).unwrap())).unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);
    let chunks = tokio_stream::iter(vec![pb::TrajectoryChunk::default()]);
    let err = h.rt.block_on(client.push_chunks(request(chunks, Some("nope")).unwrap())).unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);
    let c = h.pool.counters();
    assert_eq!(c.auth_refused, 3, "{c:?}");
    assert!(h.pool.actors().is_empty());
    assert_eq!(c.chunks_accepted + c.rejected(), 0);
    // And an actor cannot be configured without a token unless it says so.
    let cfg = ActorConfig { token: None, ..h.actor_config("x", TransportKind::Grpc, None) };
    assert!(matches!(cfg.validate(), Err(ActorError::Config { field: "token", .. })));
}

#[test]
fn malformed_chunks_are_rejected_and_counted_and_the_batch_is_unaffected() {
    let mut h = Harness::new(pool_config("tok"));
    let tasks = skill_tasks(3, 200, 80, 9);
    let want: Vec<_> = tasks.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect();
    let pool = h.pool.clone();
    let batch = h.rt.spawn({
        let tasks = tasks.clone();
        async move { tokio::time::timeout(LIMIT, pool.run(tasks)).await }
    });

    // A rogue with the right token takes the first task, then misbehaves.
    let mut client = h.client();
    let tok = Some("tok");
    let reg =
        pb::RegisterRequest { actor_name: "rogue".into(), worker_threads: 1, transport: pb::Transport::Grpc as i32 };
    let rogue = h.rt.block_on(client.register(request(reg, tok).unwrap())).unwrap().into_inner();
    let pull = pb::PullTaskRequest { actor_id: rogue.actor_id, cached_policies: vec![], wait_ms: 5000 };
    let reply = h.rt.block_on(client.pull_task(request(pull, tok).unwrap())).unwrap().into_inner();
    let m = reply.task.expect("a task is queued");
    let task = wire::task_from_wire(&m, &mut |_| None, &mut |_, _| {}).unwrap();
    assert_eq!(task.task_id, 0);
    let traj = worker::synthetic_trajectory(&task);
    let header = wire::ChunkHeader {
        actor_id: rogue.actor_id,
        task_id: 0,
        attempt: reply.attempt,
        policy_version: task.policy.version,
    };
    let chunks = wire::trajectory_to_chunks(&traj, header, 8 << 10);
    assert!(chunks.len() >= 3);
    let good = chunks[0].clone();
    let mut short = good.clone();
    short.actions = short.actions.slice(4..);
    let unknown_task = pb::TrajectoryChunk { task_id: 999, ..good.clone() };
    let stale = pb::TrajectoryChunk { policy_version: task.policy.version + 1, ..good.clone() };
    let mut oversized = good.clone();
    oversized.obs = vec![0u8; 20 << 10].into();
    let stranger = pb::TrajectoryChunk { actor_id: 4242, ..good.clone() };
    let mut gap = chunks[2].clone();
    gap.first_step += 1;
    // Only `good` is accepted; it starts an assembly that must never join the batch.
    let sent = vec![short, unknown_task, stale, oversized, stranger, good, gap];
    let pushed =
        h.rt.block_on(client.push_chunks(request(tokio_stream::iter(sent), tok).unwrap())).unwrap().into_inner();
    assert_eq!((pushed.accepted, pushed.rejected), (1, 6));
    let c = h.pool.counters();
    assert_eq!(
        (c.rejected_malformed, c.rejected_unknown_task, c.rejected_stale_version, c.rejected_oversized),
        (2, 1, 1, 1),
        "{c:?}"
    );
    assert_eq!(c.rejected_unknown_actor, 1);

    // The rogue goes silent; an honest actor joins; the rogue's task is re-issued to it.
    h.spawn_actor(h.actor_config("honest", TransportKind::Grpc, tok), worker::synthetic_rollout());
    let got = h.rt.block_on(batch).unwrap().expect("batch timed out").unwrap();
    assert_eq!(digests(&got), want);
    let c = h.pool.counters();
    assert!(c.actors_lost >= 1 && c.tasks_reissued >= 1, "{c:?}");
    // The dead rogue's remaining chunks are turned away.
    let late = tokio_stream::iter(chunks[1..].to_vec());
    let pushed = h.rt.block_on(client.push_chunks(request(late, tok).unwrap())).unwrap().into_inner();
    assert_eq!(pushed.accepted, 0);
    assert_eq!(h.pool.counters().rejected_unknown_actor, 1 + chunks.len() as u64 - 1);
}

#[test]
fn a_task_that_always_fails_fails_the_batch() {
    let mut h = Harness::new(pool_config("tok"));
    let boom: RolloutFn =
        Arc::new(|t, _, _| if t.task_id == 1 { Err("boom".into()) } else { Ok(worker::synthetic_trajectory(t)) });
    h.spawn_actor(h.actor_config("a", TransportKind::Grpc, Some("tok")), boom);
    let err = h.run(skill_tasks(3, 50, 50, 1)).unwrap_err();
    assert!(matches!(err, PoolError::TaskFailed { task_id: 1, failures: 3, .. }), "{err}");
    // The pool serves the next batch normally.
    let tasks = skill_tasks(2, 50, 50, 2);
    let tasks: Vec<_> = tasks.into_iter().map(|t| RolloutTask { task_id: t.task_id + 10, ..t }).collect();
    let got = h.run(tasks.clone()).unwrap();
    assert_eq!(digests(&got), tasks.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect::<Vec<_>>());
}

#[test]
fn actor_reconnects_with_backoff_after_losing_the_pool() {
    // A port nobody listens on yet: the actor starts first and must keep retrying.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let actor_rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let (stop_tx, stop_rx) = watch::channel(false);
    let config = ActorConfig {
        learner: format!("http://{addr}"),
        token: Some("tok".into()),
        name: "phoenix".into(),
        worker_threads: 1,
        pull_wait_ms: 100,
        reconnect_initial_ms: 20,
        reconnect_max_ms: 200,
        ..Default::default()
    };
    let actor = actor_rt.spawn(worker::run(config, worker::synthetic_rollout(), stop_rx));
    std::thread::sleep(Duration::from_millis(300));
    for round in 0..2u64 {
        // Each pool lives on its own runtime; dropping the runtime cuts every connection.
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let pool = Pool::new(pool_config("tok")).unwrap();
        let listener = rt.block_on(tokio::net::TcpListener::bind(&addr)).unwrap();
        let p = pool.clone();
        rt.spawn(async move { p.serve(listener, std::future::pending()).await });
        let tasks = skill_tasks(3, 100, 100, 40 + round);
        let want: Vec<_> = tasks.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect();
        let got = rt.block_on(async { tokio::time::timeout(LIMIT, pool.run(tasks)).await }).unwrap().unwrap();
        assert_eq!(digests(&got), want, "round {round}");
        assert_eq!(pool.actors().len(), 1);
        rt.shutdown_timeout(Duration::from_secs(2));
    }
    stop_tx.send(true).unwrap();
    let res = actor_rt.block_on(async { tokio::time::timeout(LIMIT, actor).await }).unwrap().unwrap();
    assert!(res.is_ok(), "{res:?}");
}

#[test]
fn one_actor_serves_two_pools_within_its_threads() {
    // The synthetic rollout, slowed down so that rollouts overlap, counting how many run at once.
    let (running, peak) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let counted: RolloutFn = {
        let (running, peak, synthetic) = (running.clone(), peak.clone(), worker::synthetic_rollout());
        Arc::new(move |task, cache, progress| {
            let now = running.fetch_add(1, Ordering::SeqCst) + 1;
            peak.fetch_max(now, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(20));
            let traj = synthetic(task, cache, progress);
            running.fetch_sub(1, Ordering::SeqCst);
            traj
        })
    };
    for transport in [TransportKind::Grpc, TransportKind::Iceoryx2] {
        let (mut first, second) = (Harness::new(pool_config("tok")), Harness::new(pool_config("tok")));
        let mut config = first.actor_config("both", transport, Some("tok"));
        config.learner = format!("{},{}", first.addr, second.addr);
        first.spawn_actor(config, counted.clone());
        let (tasks_a, tasks_b) = (skill_tasks(8, 200, 100, 61), skill_tasks(8, 200, 100, 62));
        let want = |ts: &[RolloutTask]| ts.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect::<Vec<_>>();
        let (want_a, want_b) = (want(&tasks_a), want(&tasks_b));
        peak.store(0, Ordering::SeqCst);
        // Both batches at once: each pool has only this actor, so it must serve both.
        let (got_a, got_b) = std::thread::scope(|s| {
            let a = s.spawn(|| first.run(tasks_a));
            let b = s.spawn(|| second.run(tasks_b));
            (a.join().unwrap().unwrap(), b.join().unwrap().unwrap())
        });
        assert_eq!(digests(&got_a), want_a, "{transport:?}: the first pool's batch");
        assert_eq!(digests(&got_b), want_b, "{transport:?}: the second pool's batch");
        for h in [&first, &second] {
            assert_eq!(h.pool.actors().len(), 1, "{transport:?}: one session per pool");
            assert_eq!(h.pool.counters().tasks_completed, 8, "{transport:?}");
        }
        let peak = peak.load(Ordering::SeqCst);
        assert!((1..=2).contains(&peak), "{transport:?}: {peak} rollouts at once with 2 threads");
    }
}

/// Waits (polling) until `ok` holds, for at most `LIMIT`.
fn wait_for(what: &str, mut ok: impl FnMut() -> bool) {
    let until = std::time::Instant::now() + LIMIT;
    while !ok() {
        assert!(std::time::Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn chunks_stream_while_the_rollout_runs_and_assemble_into_the_rollout() {
    // One real Ant task of 400 steps: about four 16 KiB chunks.
    let tasks = skill_tasks(1, 400, 200, 77);
    let want = metahrl_actor::rollout::run(&tasks[0]).unwrap();
    for transport in [TransportKind::Grpc, TransportKind::Iceoryx2] {
        let mut h = Harness::new(pool_config("tok"));
        let pool = h.pool.clone();
        let ant = worker::ant_rollout();
        // Before it returns (so before the actor can send what is left), the rollout waits
        // for the pool to have accepted two chunks of it: those can only have been streamed.
        let watched: RolloutFn = Arc::new(move |task, cache, progress| {
            let traj = ant(task, cache, progress)?;
            wait_for("streamed chunks", || pool.counters().chunks_accepted >= 2);
            assert_eq!(pool.counters().tasks_completed, 0, "the task completed before its rollout did");
            Ok(traj)
        });
        let config = ActorConfig { worker_threads: 1, ..h.actor_config("streamer", transport, Some("tok")) };
        h.spawn_actor(config, watched);
        let got = h.run(tasks.clone()).unwrap();
        assert_eq!(got[0], want, "{transport:?}: the assembled trajectory differs from rollout::run");
        assert_eq!(got[0].digest(), want.digest());
        let c = h.pool.counters();
        assert_eq!(c.rejected(), 0, "{c:?}");
        assert!(c.chunks_accepted >= 4, "{transport:?}: {c:?}");
    }
}

#[test]
fn an_actor_dead_after_streaming_part_of_a_task_leaves_no_trace_in_the_batch() {
    // 300 synthetic steps in 16 KiB chunks: two full chunks stream before the tail.
    let tasks = skill_tasks(1, 300, 120, 31);
    let want = worker::synthetic_trajectory(&tasks[0]);
    for transport in [TransportKind::Grpc, TransportKind::Iceoryx2] {
        let mut h = Harness::new(pool_config("tok"));
        let pool = h.pool.clone();
        let batch = h.rt.spawn({
            let tasks = tasks.clone();
            async move { tokio::time::timeout(LIMIT, pool.run(tasks)).await }
        });
        // The victim streams until 250 steps are settled, says so, then hangs (its process
        // "dies" below); it never sends the rest.
        let (hung_tx, hung_rx) = std::sync::mpsc::channel::<()>();
        let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
        let release_rx = Arc::new(std::sync::Mutex::new(release_rx));
        let victim: RolloutFn = Arc::new(move |task, _, progress| {
            let (hung_tx, release_rx) = (hung_tx.clone(), release_rx.clone());
            Ok(worker::synthetic_streaming(task, &mut |t, settled| {
                progress(t, settled);
                if settled == 250 {
                    let _ = hung_tx.send(());
                    let _ = release_rx.lock().unwrap().recv();
                }
            }))
        });
        let victim_rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let (_victim_stop, stop_rx) = watch::channel(false);
        let config = ActorConfig { worker_threads: 1, ..h.actor_config("victim", transport, Some("tok")) };
        victim_rt.spawn(worker::run(config, victim, stop_rx));
        hung_rx.recv_timeout(LIMIT).expect("the victim never reached step 250");
        wait_for("the streamed chunks", || h.pool.counters().chunks_accepted >= 2);
        assert_eq!(h.pool.counters().tasks_completed, 0);
        // The process dies: no more heartbeats, its connections and streams drop.
        victim_rt.shutdown_background();
        h.spawn_actor(h.actor_config("heir", transport, Some("tok")), worker::synthetic_rollout());
        let got = h.rt.block_on(batch).unwrap().expect("batch timed out").unwrap();
        assert_eq!(got[0], want, "{transport:?}: the batch holds something other than the clean rerun");
        let c = h.pool.counters();
        assert!(c.actors_lost >= 1 && c.tasks_reissued >= 1, "{transport:?}: {c:?}");
        assert_eq!(c.tasks_completed, 1, "{c:?}");
        // The hung rollout thread wakes up to a dead transport and ends.
        drop(release_tx);
    }
}

#[test]
fn a_dead_actor_is_noticed_between_batches() {
    let h = Harness::new(pool_config("tok"));
    let mut client = h.client();
    let reg = pb::RegisterRequest {
        actor_name: "ghost".into(),
        transport: TransportKind::Grpc.to_wire() as i32,
        ..Default::default()
    };
    let id = h.rt.block_on(client.register(request(reg, Some("tok")).unwrap())).unwrap().into_inner().actor_id;
    assert_eq!(h.pool.actors(), vec![(id, "ghost".to_string())]);
    // It never heartbeats and no batch runs: the pool still declares it dead.
    wait_for("the silent actor to be expired", || h.pool.actors().is_empty());
    assert_eq!(h.pool.counters().actors_lost, 1);
    // Its id is gone for good: a late heartbeat is told so (the actor then re-registers).
    let beat = pb::HeartbeatRequest { actor_id: id };
    let reply = h.rt.block_on(client.heartbeat(request(beat, Some("tok")).unwrap())).unwrap().into_inner();
    assert!(!reply.known);
}

/// Batches of units running at once are served together by the same actors, each
/// gets its own trajectories in its own order, and a task id already running is refused.
#[test]
fn concurrent_batches_share_the_actors_and_keep_their_own_results() {
    let mut h = Harness::new(pool_config("tok"));
    h.spawn_actor(h.actor_config("a", TransportKind::Grpc, Some("tok")), worker::synthetic_rollout());
    let first = skill_tasks(5, 200, 100, 31);
    // The same seeds' shapes under other ids: ids, not contents, tell the batches apart.
    let second: Vec<RolloutTask> = skill_tasks(4, 150, 50, 32)
        .into_iter()
        .map(|mut t| {
            t.task_id += 100;
            t
        })
        .collect();
    let want =
        |ts: &[RolloutTask]| -> Vec<[u8; 32]> { ts.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect() };
    let (got_first, got_second) = h.rt.block_on(async {
        let run = |tasks: Vec<RolloutTask>| {
            let pool = h.pool.clone();
            async move { tokio::time::timeout(LIMIT, pool.run(tasks)).await.expect("batch timed out") }
        };
        tokio::join!(run(first.clone()), run(second.clone()))
    });
    assert_eq!(digests(&got_first.unwrap()), want(&first));
    assert_eq!(digests(&got_second.unwrap()), want(&second));
    assert_eq!(h.pool.counters().tasks_completed, 9);
    assert_eq!(h.pool.counters().rejected(), 0);

    // A batch whose ids collide with one in flight is refused (no actors here: the first
    // batch stays in flight), and withdrawing the first frees its ids.
    let h = Harness::new(pool_config("tok"));
    let refused = h.rt.block_on(async {
        let pool = h.pool.clone();
        let waiting = tokio::spawn(async move { pool.run(skill_tasks(3, 20, 10, 33)).await });
        tokio::time::sleep(Duration::from_millis(50)).await;
        let refused = h.pool.run(skill_tasks(1, 10, 10, 34)).await;
        waiting.abort();
        let _ = waiting.await;
        refused
    });
    assert!(matches!(refused, Err(PoolError::DuplicateTask(0))), "{refused:?}");
    let mut h = h;
    h.spawn_actor(h.actor_config("b", TransportKind::Grpc, Some("tok")), worker::synthetic_rollout());
    let again = skill_tasks(1, 10, 10, 34);
    assert_eq!(digests(&h.run(again.clone()).unwrap()), want(&again));
}
