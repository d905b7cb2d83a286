//! `metahrl-coordinator`: takes jobs, runs the paper's stages, tracks actors, writes reports.
