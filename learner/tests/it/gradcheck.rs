//! Gradients against central finite differences in f64 (relative error of the whole gradient
//! vector < 1e-5, most are far below), and the batched forward pass against core's reference.

use crate::common::rel_err;
use metahrl_core::policy::{Head, MlpShape, Scratch, categorical_log_prob, forward, gaussian_log_prob};
use metahrl_core::rng::Rng;
use metahrl_core::trajectory::{EpisodeEnd, EpisodeSummary};
use metahrl_learner::batch::Batch;
use metahrl_learner::inner::{KlScratch, Step, Taken, gaussian_kl};
use metahrl_learner::maml::{
    HvpMethod, MamlOrder, TaskData, Workspace, adapt, adapt_with, hvp, hvp_exact, inner_step, meta_gradient,
    meta_gradient_rule, meta_gradient_with, meta_objective, meta_objective_with, pg_loss, surrogate_loss,
};
use metahrl_learner::nn::{
    MlpTape, PolicySpec, PolicyTape, mlp_backward, mlp_forward, policy_backward, policy_log_prob,
};
use metahrl_learner::ppo::{Minibatch, PpoConfig, PpoScratch, ppo_loss};

fn randv(rng: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|_| rng.normal() * scale).collect()
}

/// Central differences of `f` at `x`, step `h`.
fn fd(x: &[f64], h: f64, mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let x0 = x[i];
            x[i] = x0 + h;
            let fp = f(&x);
            x[i] = x0 - h;
            let fm = f(&x);
            x[i] = x0;
            (fp - fm) / (2.0 * h)
        })
        .collect()
}

#[test]
fn batched_forward_matches_core_reference() {
    let shape = MlpShape::new(27, &[64, 64, 64], 8);
    let mut rng = Rng::new(1);
    let params = shape.init(&mut rng, 1.0);
    let n = 7;
    let input: Vec<f32> = (0..n * 27).map(|_| rng.normal() as f32).collect();
    let mut tape = MlpTape::<f32>::new();
    let out = mlp_forward(&shape, &params, &input, n, &mut tape).to_vec();
    let mut scratch = Scratch::for_shape(&shape);
    let mut worst = 0.0f32;
    for i in 0..n {
        let mut reference = [0.0f32; 8];
        forward(&shape, &params, &input[i * 27..(i + 1) * 27], &mut reference, &mut scratch);
        for (a, b) in out[i * 8..(i + 1) * 8].iter().zip(&reference) {
            worst = worst.max((a - b).abs());
        }
    }
    // Same math, different summation order (GEMM blocking): only rounding differs.
    assert!(worst < 1e-5, "batched forward differs from core by {worst}");
}

#[test]
fn log_probs_match_core_reference() {
    let mut rng = Rng::new(2);
    let shape = MlpShape::new(3, &[6], 4);
    let n = 5;
    let mut params: Vec<f64> = randv(&mut rng, shape.n_params() + 4, 0.5);
    params[shape.n_params()..].copy_from_slice(&[0.1, -0.3, 0.2, 0.0]);
    let obs = randv(&mut rng, n * 3, 1.0);
    let mut tape = PolicyTape::new();
    let mut mt = MlpTape::new();
    let means = mlp_forward(&shape, &params[..shape.n_params()], &obs, n, &mut mt).to_vec();
    // Gaussian.
    let spec = PolicySpec { shape: shape.clone(), head: Head::Gaussian { act_dim: 4 } };
    let acts = randv(&mut rng, n * 4, 1.0);
    let (lp, _) = policy_log_prob(&spec, &params, &obs, &acts, n, &mut tape);
    let f32v = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let ls = f32v(&params[shape.n_params()..]);
    for i in 0..n {
        let r = gaussian_log_prob(&f32v(&means[i * 4..i * 4 + 4]), &ls, &f32v(&acts[i * 4..i * 4 + 4]));
        assert!((lp[i] - r).abs() < 1e-5, "gaussian {i}: {} vs {r}", lp[i]);
    }
    // Categorical.
    let spec = PolicySpec { shape: shape.clone(), head: Head::Categorical { n: 4 } };
    let choice: Vec<f64> = (0..n).map(|i| (i % 4) as f64).collect();
    let (lp, _) = policy_log_prob(&spec, &params[..shape.n_params()], &obs, &choice, n, &mut tape);
    for i in 0..n {
        let r = categorical_log_prob(&f32v(&means[i * 4..i * 4 + 4]), i % 4);
        assert!((lp[i] - r).abs() < 1e-5, "categorical {i}: {} vs {r}", lp[i]);
    }
}

#[test]
fn mlp_gradient_matches_finite_differences() {
    let shape = MlpShape::new(3, &[5, 4], 2);
    let mut rng = Rng::new(3);
    let params = randv(&mut rng, shape.n_params(), 0.7);
    let n = 6;
    let input = randv(&mut rng, n * 3, 1.0);
    let c = randv(&mut rng, n * 2, 1.0);
    let mut tape = MlpTape::new();
    let loss = |p: &[f64], tape: &mut MlpTape<f64>| -> f64 {
        mlp_forward(&shape, p, &input, n, tape).iter().zip(&c).map(|(o, c)| o * c).sum()
    };
    loss(&params, &mut tape);
    let mut g = vec![0.0; params.len()];
    mlp_backward(&shape, &params, &mut tape, &c, &mut g);
    let num = fd(&params, 1e-6, |p| loss(p, &mut MlpTape::new()));
    let e = rel_err(&g, &num);
    assert!(e < 1e-7, "mlp gradient rel err {e}");
}

fn check_policy_grad(head: Head, actions: Vec<f64>, seed: u64) {
    let shape = MlpShape::new(3, &[5, 4], 3);
    let spec = PolicySpec { shape, head };
    let mut rng = Rng::new(seed);
    let params = randv(&mut rng, spec.n_params(), 0.6);
    let n = actions.len() / spec.action_width();
    let obs = randv(&mut rng, n * 3, 1.0);
    let w = randv(&mut rng, n, 1.0);
    let c_ent = 0.37;
    let loss = |p: &[f64], tape: &mut PolicyTape<f64>| -> f64 {
        let (lp, ent) = policy_log_prob(&spec, p, &obs, &actions, n, tape);
        lp.iter().zip(&w).map(|(l, w)| l * w).sum::<f64>() + c_ent * ent
    };
    let mut tape = PolicyTape::new();
    loss(&params, &mut tape);
    let mut g = vec![0.0; params.len()];
    policy_backward(&spec, &params, &mut tape, &w, c_ent, &mut g);
    let num = fd(&params, 1e-6, |p| loss(p, &mut PolicyTape::new()));
    let e = rel_err(&g, &num);
    assert!(e < 1e-7, "{head:?} log-prob + entropy gradient rel err {e}");
}

#[test]
fn gaussian_log_prob_gradient_matches_finite_differences() {
    let mut rng = Rng::new(4);
    check_policy_grad(Head::Gaussian { act_dim: 3 }, randv(&mut rng, 8 * 3, 1.0), 5);
}

#[test]
fn categorical_log_prob_gradient_matches_finite_differences() {
    check_policy_grad(Head::Categorical { n: 3 }, (0..8).map(|i| (i % 3) as f64).collect(), 6);
}

#[test]
fn ppo_loss_gradient_matches_finite_differences() {
    let shape = MlpShape::new(4, &[6, 5], 2);
    let spec = PolicySpec { shape, head: Head::Gaussian { act_dim: 2 } };
    let critic_shape = MlpShape::new(4, &[6, 5], 1);
    let mut rng = Rng::new(7);
    let policy = randv(&mut rng, spec.n_params(), 0.5);
    let critic = randv(&mut rng, critic_shape.n_params(), 0.5);
    let n = 16;
    let obs = randv(&mut rng, n * 4, 1.0);
    let actions = randv(&mut rng, n * 2, 1.0);
    // Old log-probs near the current ones, so some ratios are clipped and some are not.
    let mut tape = PolicyTape::new();
    let (lp, _) = policy_log_prob(&spec, &policy, &obs, &actions, n, &mut tape);
    let old: Vec<f64> = lp.iter().map(|l| l + rng.uniform(-0.4, 0.4)).collect();
    let mb = Minibatch {
        n,
        obs,
        actions,
        old_log_probs: old,
        advantages: randv(&mut rng, n, 1.0),
        returns: randv(&mut rng, n, 1.0),
    };
    let cfg = PpoConfig { ent_coef: 0.01, ..PpoConfig::default() };
    let np = policy.len();
    let eval = |x: &[f64], gp: &mut Vec<f64>, gv: &mut Vec<f64>| {
        let mut s = PpoScratch::default();
        ppo_loss(&cfg, &spec, &critic_shape, &x[..np], &x[np..], &mb, &mut s, gp, gv)
    };
    let x: Vec<f64> = policy.iter().chain(&critic).copied().collect();
    let (mut gp, mut gv) = (vec![0.0; np], vec![0.0; critic.len()]);
    let l = eval(&x, &mut gp, &mut gv);
    assert!(l.clip_frac > 0.0 && l.clip_frac < 1.0, "the check must cover both branches: {}", l.clip_frac);
    let g: Vec<f64> = gp.iter().chain(&gv).copied().collect();
    let num = fd(&x, 1e-6, |x| eval(x, &mut vec![0.0; np], &mut vec![0.0; critic.len()]).total);
    let e = rel_err(&g, &num);
    assert!(e < 1e-6, "ppo loss gradient rel err {e}");
}

/// A batch of `n` random steps in episodes of 4.
fn random_batch(rng: &mut Rng, n: usize, obs_dim: usize, act: usize) -> Batch<f64> {
    let episodes = (0..n / 4)
        .map(|k| EpisodeSummary {
            start: 4 * k as u32,
            len: 4,
            env_steps: 4,
            ret: 0.0,
            end: EpisodeEnd::TimeLimit,
            bootstrap_value: 0.0,
        })
        .collect();
    Batch {
        n,
        obs_dim,
        obs: randv(rng, n * obs_dim, 1.0),
        actions: randv(rng, n * act, 1.0),
        old_log_probs: vec![0.0; n],
        rewards: randv(rng, n, 1.0),
        values: vec![0.0; n],
        episodes,
        episode_returns: vec![],
        episode_lengths: vec![],
    }
}

fn tiny_task(spec: &PolicySpec, psi: &[f64], inner_steps: usize, alpha: f64, seed: u64) -> TaskData<f64> {
    let mut rng = Rng::new(seed);
    let inner = (0..inner_steps).map(|_| (random_batch(&mut rng, 12, 2, 2), randv(&mut rng, 12, 1.0))).collect();
    let mut task = TaskData { inner, outer: (random_batch(&mut rng, 12, 2, 2), randv(&mut rng, 12, 1.0)) };
    // Old log-probs: the adapted policy's, perturbed, so some outer ratios are clipped.
    let theta = adapt(spec, psi, &task, alpha, &mut Workspace::default()).pop().expect("chain is non-empty");
    let mut tape = PolicyTape::new();
    let b = &task.outer.0;
    let (lp, _) = policy_log_prob(spec, &theta, &b.obs, &b.actions, b.n, &mut tape);
    let old: Vec<f64> = lp.iter().map(|l| l + rng.uniform(-0.4, 0.4)).collect();
    task.outer.0.old_log_probs = old;
    task
}

fn tiny_spec() -> PolicySpec {
    PolicySpec { shape: MlpShape::new(2, &[5], 2), head: Head::Gaussian { act_dim: 2 } }
}

#[test]
fn second_order_meta_gradient_matches_finite_differences_of_the_whole_objective() {
    let spec = tiny_spec();
    // alpha as the spec's inner lr; much larger steps on unnormalised random advantages make the
    // objective so curved (log-std driven far down) that finite differences stop converging.
    let (alpha, clip) = (0.1, 0.2);
    for (inner_steps, seed) in [(1, 10), (2, 11), (2, 12), (3, 13)] {
        let mut rng = Rng::new(seed);
        let psi = randv(&mut rng, spec.n_params(), 0.6);
        let task = tiny_task(&spec, &psi, inner_steps, alpha, seed + 100);
        let h = f64::EPSILON.cbrt();
        let (g, stats) =
            meta_gradient(&spec, &psi, &task, alpha, clip, MamlOrder::SecondOrder, h, &mut Workspace::default());
        assert!(stats.clip_frac > 0.0 && stats.clip_frac < 1.0, "both branches: {}", stats.clip_frac);
        let num = fd(&psi, 1e-5, |p| meta_objective(&spec, p, &task, alpha, clip));
        let e = rel_err(&g, &num);
        assert!(e < 1e-5, "{inner_steps} inner steps: meta-gradient rel err {e}");
        // The exact R-operator products, the default.
        let (g_rop, _) = meta_gradient_with(
            &spec,
            &psi,
            &task,
            alpha,
            clip,
            MamlOrder::SecondOrder,
            HvpMethod::ROperator,
            0.0,
            &mut Workspace::default(),
        );
        let e = rel_err(&g_rop, &num);
        assert!(e < 1e-5, "{inner_steps} inner steps: R-operator meta-gradient rel err {e}");
        // The first-order gradient is visibly different (the Hessian term matters here).
        let (fo, _) =
            meta_gradient(&spec, &psi, &task, alpha, clip, MamlOrder::FirstOrder, h, &mut Workspace::default());
        assert!(rel_err(&fo, &num) > 1e-2, "first order should not match the full gradient");
    }
}

#[test]
fn first_order_differs_by_exactly_the_hessian_term() {
    let spec = tiny_spec();
    let (alpha, clip) = (0.3, 0.2);
    let mut rng = Rng::new(20);
    let psi = randv(&mut rng, spec.n_params(), 0.6);
    let task = tiny_task(&spec, &psi, 1, alpha, 21);
    let mut ws = Workspace::default();
    let h = f64::EPSILON.cbrt();
    let (so, _) = meta_gradient(&spec, &psi, &task, alpha, clip, MamlOrder::SecondOrder, h, &mut ws);
    let (fo, _) = meta_gradient(&spec, &psi, &task, alpha, clip, MamlOrder::FirstOrder, h, &mut ws);
    // First order is the post-adaptation gradient itself.
    let theta = adapt(&spec, &psi, &task, alpha, &mut ws).pop().expect("chain is non-empty");
    let mut v = vec![0.0; psi.len()];
    surrogate_loss(&spec, &theta, &task.outer.0, &task.outer.1, clip, &mut ws, &mut v);
    assert_eq!(fo, v, "first-order meta-gradient is grad L_out(theta')");
    // so - fo = -alpha H v, with H v from second differences of the scalar inner loss (no
    // gradient code involved): (H v)_i = d^2 L / d e_i d u * |v|.
    let (b, adv) = &task.inner[0];
    let inner = |p: &[f64]| pg_loss(&spec, p, b, adv, &mut Workspace::default(), &mut vec![0.0; p.len()]);
    let nv = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let u: Vec<f64> = v.iter().map(|x| x / nv).collect();
    let (hh, k) = (2e-4, 2e-4);
    let hv: Vec<f64> = (0..psi.len())
        .map(|i| {
            let at = |si: f64, sk: f64| {
                let p: Vec<f64> = psi
                    .iter()
                    .enumerate()
                    .map(|(j, &x)| x + sk * k * u[j] + if j == i { si * hh } else { 0.0 })
                    .collect();
                inner(&p)
            };
            (at(1.0, 1.0) - at(1.0, -1.0) - at(-1.0, 1.0) + at(-1.0, -1.0)) / (4.0 * hh * k) * nv
        })
        .collect();
    let diff: Vec<f64> = so.iter().zip(&fo).map(|(s, f)| s - f).collect();
    let expected: Vec<f64> = hv.iter().map(|x| -alpha * x).collect();
    let e = rel_err(&diff, &expected);
    assert!(e < 1e-5, "so - fo vs -alpha H v: rel err {e}");
}

/// The R-operator product against central differences of the gradient, both heads, and in f32
/// against f64 (no step size, so f32 stays close).
#[test]
fn r_operator_hessian_vector_product_matches_central_differences() {
    for (head, seed) in [(Head::Gaussian { act_dim: 3 }, 30), (Head::Categorical { n: 3 }, 31)] {
        let spec = PolicySpec { shape: MlpShape::new(4, &[6, 5], 3), head };
        let mut rng = Rng::new(seed);
        let theta = randv(&mut rng, spec.n_params(), 0.6);
        let mut b = random_batch(&mut rng, 16, 4, spec.action_width());
        if let Head::Categorical { n } = head {
            b.actions = (0..16).map(|i| (i % n) as f64).collect();
        }
        let adv = randv(&mut rng, 16, 1.0);
        let v = randv(&mut rng, spec.n_params(), 1.0);
        let mut ws = Workspace::default();
        let exact = hvp_exact(&spec, &theta, &b, &adv, &v, &mut ws);
        let oracle = hvp(&spec, &theta, &b, &adv, &v, f64::EPSILON.cbrt(), &mut ws);
        let e = rel_err(&exact, &oracle);
        assert!(e < 1e-7, "{head:?}: R-operator vs central differences rel err {e}");

        let f = |x: &[f64]| x.iter().map(|&y| y as f32).collect::<Vec<f32>>();
        let b32 = Batch::<f32> {
            n: b.n,
            obs_dim: b.obs_dim,
            obs: f(&b.obs),
            actions: f(&b.actions),
            old_log_probs: f(&b.old_log_probs),
            rewards: b.rewards.clone(),
            values: b.values.clone(),
            episodes: b.episodes.clone(),
            episode_returns: vec![],
            episode_lengths: vec![],
        };
        let hv32 = hvp_exact(&spec, &f(&theta), &b32, &f(&adv), &f(&v), &mut Workspace::default());
        let hv32: Vec<f64> = hv32.iter().map(|&x| x as f64).collect();
        let e = rel_err(&hv32, &exact);
        assert!(e < 1e-4, "{head:?}: f32 R-operator vs f64 rel err {e}");
    }
}

/// [`tiny_task`] whose outer old log-probs are those of the chain the rule `step` adapts.
fn tiny_task_with(spec: &PolicySpec, psi: &[f64], inner_steps: usize, step: Step<'_, f64>, seed: u64) -> TaskData<f64> {
    let mut task = tiny_task(spec, psi, inner_steps, 0.1, seed);
    let mut rng = Rng::new(seed ^ 0x5eed);
    let theta = adapt_with(spec, psi, &task, step, &mut Workspace::default()).pop().expect("chain is non-empty");
    let b = &task.outer.0;
    let mut tape = PolicyTape::new();
    let (lp, _) = policy_log_prob(spec, &theta, &b.obs, &b.actions, b.n, &mut tape);
    task.outer.0.old_log_probs = lp.iter().map(|l| l + rng.uniform(-0.4, 0.4)).collect();
    task
}

#[test]
fn gaussian_kl_and_its_gradients_match_finite_differences() {
    let spec = tiny_spec();
    let mut rng = Rng::new(40);
    let from = randv(&mut rng, spec.n_params(), 0.6);
    let to: Vec<f64> = from.iter().map(|x| x + 0.2 * rng.normal()).collect();
    let b = random_batch(&mut rng, 12, 2, 2);
    let mut s = KlScratch::default();
    let zero = gaussian_kl(&spec, &from, &from, &b.obs, b.n, &mut s, None, None);
    assert!(zero.abs() < 1e-15, "KL of a policy to itself: {zero}");
    let (mut g1, mut g2) = (vec![0.0; from.len()], vec![0.0; from.len()]);
    let kl = gaussian_kl(&spec, &from, &to, &b.obs, b.n, &mut s, Some(&mut g1), Some(&mut g2));
    assert!(kl > 0.0, "{kl}");
    let num1 = fd(&from, 1e-6, |p| gaussian_kl(&spec, p, &to, &b.obs, b.n, &mut KlScratch::default(), None, None));
    let num2 = fd(&to, 1e-6, |p| gaussian_kl(&spec, &from, p, &b.obs, b.n, &mut KlScratch::default(), None, None));
    let (e1, e2) = (rel_err(&g1, &num1), rel_err(&g2, &num2));
    assert!(e1 < 1e-7 && e2 < 1e-7, "KL gradient rel err {e1} (from), {e2} (to)");
}

#[test]
fn kl_normalized_step_lands_on_its_target() {
    let spec = tiny_spec();
    for (kl_target, seed) in [(0.01, 41), (0.05, 42), (0.3, 43)] {
        let mut rng = Rng::new(seed);
        let psi = randv(&mut rng, spec.n_params(), 0.6);
        let b = random_batch(&mut rng, 12, 2, 2);
        let adv = randv(&mut rng, 12, 1.0);
        let mut ws = Workspace::default();
        let step = Step::KlNormalized { kl_target, max_lr: 10.0 };
        let (theta, taken) = inner_step(&spec, &psi, &b, &adv, step, &mut ws);
        let Taken::Kl { lr, capped: false } = taken else { panic!("{kl_target}: the target is reachable: {taken:?}") };
        let kl = gaussian_kl(&spec, &psi, &theta, &b.obs, b.n, &mut KlScratch::default(), None, None);
        assert!((kl - kl_target).abs() < 1e-12 * kl_target, "target {kl_target}: KL {kl} at lr {lr}");
        // A cap below the root is taken as the cap, and the KL stays under the target.
        let (capped, taken) =
            inner_step(&spec, &psi, &b, &adv, Step::KlNormalized { kl_target, max_lr: lr / 2.0 }, &mut ws);
        assert_eq!(taken, Taken::Kl { lr: lr / 2.0, capped: true });
        let kl = gaussian_kl(&spec, &psi, &capped, &b.obs, b.n, &mut KlScratch::default(), None, None);
        assert!(kl < kl_target, "capped step's KL {kl}");
    }
}

/// The KL-normalised and Meta-SGD rules, like the vanilla step above: the second-order
/// meta-gradient (both Hessian-vector products) against central differences of the whole
/// objective, through 1 to 3 inner steps; Meta-SGD also in its rates.
#[test]
fn inner_rules_meta_gradients_match_finite_differences_of_the_whole_objective() {
    let spec = tiny_spec();
    let clip = 0.2;
    for (inner_steps, seed) in [(1, 50), (2, 51), (3, 52)] {
        let mut rng = Rng::new(seed);
        let psi = randv(&mut rng, spec.n_params(), 0.6);
        // A target the first step reaches and one it does not (capped: the rate is constant).
        for (kl_target, max_lr) in [(0.02, 10.0), (0.05, 10.0), (0.02, 0.03)] {
            let step = Step::KlNormalized { kl_target, max_lr };
            let task = tiny_task_with(&spec, &psi, inner_steps, step, seed + 100);
            let (b, adv) = &task.inner[0];
            let (_, first) = inner_step(&spec, &psi, b, adv, step, &mut Workspace::default());
            assert_eq!(matches!(first, Taken::Kl { capped: true, .. }), max_lr < 1.0, "{first:?}");
            let num = fd(&psi, 1e-5, |p| meta_objective_with(&spec, p, &task, step, clip));
            for method in [HvpMethod::ROperator, HvpMethod::CentralDifferences] {
                let (g, g_lrs, stats) = meta_gradient_rule(
                    &spec,
                    &psi,
                    &task,
                    step,
                    clip,
                    MamlOrder::SecondOrder,
                    method,
                    f64::EPSILON.cbrt(),
                    &mut Workspace::default(),
                );
                assert!(g_lrs.is_empty());
                assert!(stats.clip_frac > 0.0 && stats.clip_frac < 1.0, "both branches: {}", stats.clip_frac);
                let e = rel_err(&g, &num);
                assert!(e < 1e-5, "KL {kl_target} cap {max_lr}, {inner_steps} steps, {method:?}: rel err {e}");
            }
            // Holding the rate fixed (first order's treatment of it) is visibly wrong.
            let (fo, _, _) = meta_gradient_rule(
                &spec,
                &psi,
                &task,
                step,
                clip,
                MamlOrder::FirstOrder,
                HvpMethod::ROperator,
                0.0,
                &mut Workspace::default(),
            );
            assert!(rel_err(&fo, &num) > 1e-2, "first order should not match the full gradient");
        }

        let lrs: Vec<f64> = (0..spec.n_params()).map(|_| rng.uniform(0.05, 0.15)).collect();
        let task = tiny_task_with(&spec, &psi, inner_steps, Step::MetaSgd(&lrs), seed + 200);
        let (g, g_lrs, stats) = meta_gradient_rule(
            &spec,
            &psi,
            &task,
            Step::MetaSgd(&lrs),
            clip,
            MamlOrder::SecondOrder,
            HvpMethod::ROperator,
            0.0,
            &mut Workspace::default(),
        );
        assert!(stats.clip_frac > 0.0 && stats.clip_frac < 1.0, "both branches: {}", stats.clip_frac);
        let num = fd(&psi, 1e-5, |p| meta_objective_with(&spec, p, &task, Step::MetaSgd(&lrs), clip));
        let e = rel_err(&g, &num);
        assert!(e < 1e-5, "Meta-SGD, {inner_steps} steps: psi rel err {e}");
        let num = fd(&lrs, 1e-5, |a| meta_objective_with(&spec, &psi, &task, Step::MetaSgd(a), clip));
        let e = rel_err(&g_lrs, &num);
        assert!(e < 1e-5, "Meta-SGD, {inner_steps} steps: rates rel err {e}");
        // Equal rates are the vanilla rule, to rounding.
        let same = vec![0.1; spec.n_params()];
        let (gs, _, _) = meta_gradient_rule(
            &spec,
            &psi,
            &task,
            Step::MetaSgd(&same),
            clip,
            MamlOrder::SecondOrder,
            HvpMethod::ROperator,
            0.0,
            &mut Workspace::default(),
        );
        let (gv, _) = meta_gradient_with(
            &spec,
            &psi,
            &task,
            0.1,
            clip,
            MamlOrder::SecondOrder,
            HvpMethod::ROperator,
            0.0,
            &mut Workspace::default(),
        );
        assert!(rel_err(&gs, &gv) < 1e-12, "Meta-SGD at equal rates vs vanilla");
    }
}
