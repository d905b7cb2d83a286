//! `metahrl-learner`: the paper's algorithms as plain synchronous code over flat parameter
//! vectors. The learner never steps a simulator; it asks a sampler for trajectories.
