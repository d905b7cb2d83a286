//! One flag name per idea across subcommands (`--data-dir`, `--threads`), the old
//! names kept as hidden aliases so existing scripts keep working.

use std::process::{Command, Output};

fn metahrl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_metahrl")).args(args).env("RUST_BACKTRACE", "0").output().expect("runs")
}

fn help(sub: &str) -> String {
    String::from_utf8_lossy(&metahrl(&[sub, "--help"]).stdout).into_owned()
}

#[test]
fn every_subcommand_says_data_dir_and_threads() {
    for (sub, flags) in [
        ("run", &["--data-dir", "--threads"][..]),
        ("report", &["--data-dir"]),
        ("coordinator", &["--data-dir", "--threads"]),
        ("learner", &["--data-dir", "--threads"]),
        ("actor", &["--threads"]),
        ("meta-test", &["--threads"]),
    ] {
        let help = help(sub);
        for flag in flags {
            assert!(help.contains(&format!("{flag} <")), "{sub} --help lacks {flag}:\n{help}");
        }
        for old in ["--artifacts <", "--workers <", "--local-workers <"] {
            assert!(!help.contains(old), "{sub} --help still shows {old}:\n{help}");
        }
    }
}

#[test]
fn the_old_names_still_work() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let d = dir.path().to_str().expect("a UTF-8 temp path");
    for flag in ["--artifacts", "--data-dir"] {
        let out = metahrl(&["report", flag, d]);
        assert!(out.status.success(), "report {flag}: {}", String::from_utf8_lossy(&out.stderr));
    }
    // Parsed, not run: a bad value of the alias is reported under the flag's name.
    for (sub, old) in [("actor", "--workers"), ("learner", "--local-workers"), ("coordinator", "--local-workers")] {
        let out = metahrl(&[sub, old, "many"]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains("invalid value 'many'"), "{sub} {old}: {stderr}");
    }
}
