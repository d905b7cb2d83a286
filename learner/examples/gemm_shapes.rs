//! Profiling aid: GFLOP/s of the learner's GEMM at the MAML step's shapes (f32, 4000 samples),
//! best of 5: `cargo run --release -p metahrl-learner --example gemm_shapes`. Read the rates
//! against each other, not against a target: the machine is shared.

use std::time::Instant;

use metahrl_learner::gemm::gemm;

fn main() {
    let n = 4000;
    // (label, m, k, n, A read transposed as dZ^T is).
    let shapes: Vec<(&str, usize, usize, usize, bool)> = vec![
        ("fwd 27->64", n, 27, 64, false),
        ("fwd 64->64", n, 64, 64, false),
        ("fwd 64->8", n, 64, 8, false),
        ("dW 64x64 (A^T)", 64, n, 64, true),
        ("dW 64x27 (A^T)", 64, n, 27, true),
        ("dW 8x64 (A^T)", 8, n, 64, true),
        ("dA 64->64", n, 64, 64, false),
        ("dA 8->64", n, 8, 64, false),
    ];
    for (label, m, k, nn, trans) in shapes {
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * nn];
        let mut c = vec![0f32; m * nn];
        let (rsa, csa) = if trans { (1, m) } else { (k, 1) };
        let reps = (2e9 / (2.0 * (m * k * nn) as f64)) as usize + 1;
        let mut best = f64::MAX;
        for _ in 0..5 {
            let t = Instant::now();
            for _ in 0..reps {
                gemm(m, k, nn, &a, rsa, csa, &b, nn, &mut c, nn, true);
            }
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!("{label:16} {:6.1} GFLOP/s", 2.0 * (m * k * nn * reps) as f64 / best / 1e9);
    }
}
