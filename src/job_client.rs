//! `metahrl job`: a client of the coordinator's job API (`metahrl.v1.Coordinator`) that finds
//! the address and the token itself, so that nobody needs grpcurl, a header or `docker cp` to
//! submit a job, follow it, read its tables and copy its files.
//!
//! Where the address and token come from, first found wins: `--addr`/`--token`, then
//! `METAHRL_ADDR`/`METAHRL_TOKEN` in the environment, then the same names in `--env-file`
//! (`deploy/metahrl.env`, the compose deployment's, whose `METAHRL_TOKEN` is the job API's),
//! then `http://127.0.0.1:50051` (the coordinator's default listen address) and no token (a
//! coordinator run with `--no-auth`).
//!
//! Exit status: 0 when the command did what it says; for `watch`, the job's end: 0 succeeded,
//! 1 failed, 3 cancelled; 2 for a usage error, a connection that fails, or a call the server
//! refuses.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context as _, Result, anyhow, bail};
use clap::{Args, Subcommand};
use metahrl_coordinator::store::JobStatus;
use metahrl_proto::pb;
use metahrl_proto::pb::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;

/// The coordinator's default job API address (`CoordinatorConfig::listen`, the compose
/// file's published port).
pub const DEFAULT_ADDR: &str = "http://127.0.0.1:50051";

/// Exit status of `watch` for a job that failed.
pub const EXIT_FAILED: u8 = 1;
/// Exit status of every command for a usage error, a failed connection or a refused call.
pub const EXIT_ERROR: u8 = 2;
/// Exit status of `watch` for a job that was cancelled.
pub const EXIT_CANCELLED: u8 = 3;

/// The metrics a progress line shows, those of them the job has reported.
const KEY_METRICS: [&str; 3] = ["charts/episodic_return", "charts/success_rate", "eval/success_rate"];

#[derive(Args, Debug)]
#[command(after_help = "\
Address and token: --addr/--token, else METAHRL_ADDR/METAHRL_TOKEN, else those names in \
--env-file (deploy/metahrl.env), else http://127.0.0.1:50051 and no token.

Exit status: 0 done (watch: the job succeeded); 1 watch: the job failed; 3 watch: the job was \
cancelled; 2 usage error, connection error or a call the coordinator refused.")]
pub struct JobArgs {
    /// The coordinator's job API, e.g. http://127.0.0.1:50051 (http:// is added to host:port)
    /// [env METAHRL_ADDR, else METAHRL_ADDR in --env-file, else http://127.0.0.1:50051].
    #[arg(long, global = true, env = "METAHRL_ADDR")]
    pub addr: Option<String>,
    /// The job API's bearer token [env METAHRL_TOKEN, else METAHRL_TOKEN in --env-file, else
    /// none: for a coordinator run with --no-auth].
    #[arg(long, global = true, env = "METAHRL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// KEY=VALUE lines read for METAHRL_ADDR and METAHRL_TOKEN when neither the flag nor the
    /// environment gives them; a missing file is no error.
    #[arg(long, global = true, default_value = "deploy/metahrl.env")]
    pub env_file: PathBuf,
    #[command(subcommand)]
    pub command: JobCommand,
}

#[derive(Subcommand, Debug)]
pub enum JobCommand {
    /// Submit a job and print its id alone on stdout (`id=$(metahrl job submit tiny.json)`).
    Submit {
        /// A job file (`{"spec": {...}}`, `{"preset": "quick"}` or a bare spec, as in
        /// examples/ and deploy/tiny-job.json) or a built-in preset: quick, reproduce, paper.
        job: String,
    },
    /// Follow a job until it ends. At a terminal a progress bar; otherwise one line per
    /// change on stdout: `STATUS units=DONE/TOTAL env_steps=N stage=S [METRIC=VALUE ...]`.
    #[command(after_help = "Exit status: 0 the job succeeded, 1 it failed, 3 it was cancelled, \
2 usage or connection error (or the coordinator went away for over a minute).")]
    Watch {
        /// The job id (`job-000001`).
        id: String,
    },
    /// Print Table 1, Figure 2 and Table 2 as aligned text (partial while the job runs).
    Results {
        /// The job id (`job-000001`).
        id: String,
        /// Print the GetResults message as JSON instead: proto field names (snake_case, as in
        /// job files), every field including zeros.
        #[arg(long)]
        json: bool,
    },
    /// Copy the job's files over the API into DIR/ID (created; files there are replaced, others
    /// left), and print that directory. A running job's files may be fetched, each as it is
    /// when read.
    Fetch {
        /// The job id (`job-000001`).
        id: String,
        /// The directory to put the job's directory in.
        dir: PathBuf,
        /// Only this file or directory of the job's, e.g. report.md or policies/skills.
        #[arg(long)]
        path: Option<String>,
    },
    /// List the jobs, oldest first: id, status, units done/total, env steps, name.
    List,
    /// Cancel a job (a running one stops at its next step) and print its id and status.
    Cancel {
        /// The job id (`job-000001`).
        id: String,
    },
}

/// Runs one `metahrl job` command; errors are printed here, as the exit status says more
/// than anyhow's default of 1.
pub fn run(args: JobArgs) -> ExitCode {
    let name = match &args.command {
        JobCommand::Submit { .. } => "submit",
        JobCommand::Watch { .. } => "watch",
        JobCommand::Results { .. } => "results",
        JobCommand::Fetch { .. } => "fetch",
        JobCommand::List => "list",
        JobCommand::Cancel { .. } => "cancel",
    };
    let outcome = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
        .and_then(|rt| rt.block_on(dispatch(args)));
    match outcome {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("metahrl job {name}: error: {e:#}");
            ExitCode::from(EXIT_ERROR)
        }
    }
}

async fn dispatch(args: JobArgs) -> Result<u8> {
    let target = Target::resolve(args.addr, args.token, &args.env_file)?;
    let mut api = Api::connect(&target).await?;
    let mut out = std::io::stdout().lock();
    match args.command {
        JobCommand::Submit { job } => {
            let job = api.submit(&job).await?;
            eprintln!(
                "submitted {} ({}, {} planned env steps)",
                job.job_id,
                job.spec.as_ref().map_or("", |s| s.name.as_str()),
                job.planned_env_steps
            );
            writeln!(out, "{}", job.job_id)?;
            Ok(0)
        }
        JobCommand::Watch { id } => {
            use std::io::IsTerminal as _;
            let tty = std::io::stdout().is_terminal();
            let last = api.watch(&id, tty, &mut out).await?;
            if last.status == "failed" {
                let job = api.get(&id).await?;
                eprintln!("{id} failed: {}", job.error);
            }
            Ok(exit_code(&last.status))
        }
        JobCommand::Results { id, json } => {
            let results = api.results(&id).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string_pretty(&results_json(&results))?)?;
            } else {
                write!(out, "{}", results_text(&results))?;
            }
            Ok(0)
        }
        JobCommand::Fetch { id, dir, path } => {
            let dest = dir.join(&id);
            let (files, bytes) = api.fetch(&id, path.as_deref().unwrap_or(""), &dest).await?;
            eprintln!("fetched {files} files ({bytes} bytes) of {id}");
            writeln!(out, "{}", dest.display())?;
            Ok(0)
        }
        JobCommand::List => {
            for job in api.list().await? {
                writeln!(out, "{}", list_line(&job))?;
            }
            Ok(0)
        }
        JobCommand::Cancel { id } => {
            let job = api.cancel(&id).await?;
            writeln!(out, "{} {}", job.job_id, job.status)?;
            Ok(0)
        }
    }
}

/// `watch`'s exit status for a job's final status.
pub fn exit_code(status: &str) -> u8 {
    match JobStatus::from_name(status) {
        Some(JobStatus::Succeeded) => 0,
        Some(JobStatus::Failed) => EXIT_FAILED,
        Some(JobStatus::Cancelled) => EXIT_CANCELLED,
        _ => EXIT_ERROR,
    }
}

/// Where the job API is and how to authenticate.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    pub addr: String,
    pub token: Option<String>,
}

impl Target {
    /// The flags' (or environment's) values, else the env file's, else the defaults.
    pub fn resolve(addr: Option<String>, token: Option<String>, env_file: &Path) -> Result<Target> {
        let file = match std::fs::read_to_string(env_file) {
            Ok(text) => parse_env_file(&text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(e).with_context(|| format!("--env-file: reading {}", env_file.display())),
        };
        let from_file = |key: &str| file.iter().find(|(k, _)| k == key).map(|(_, v)| v.clone());
        let nonempty = |v: Option<String>| v.filter(|v| !v.trim().is_empty());
        let addr =
            nonempty(addr).or_else(|| nonempty(from_file("METAHRL_ADDR"))).unwrap_or_else(|| DEFAULT_ADDR.into());
        let token = nonempty(token).or_else(|| nonempty(from_file("METAHRL_TOKEN")));
        Ok(Target { addr: with_scheme(&addr), token })
    }
}

/// `host:port` as a URL: tonic needs the scheme.
fn with_scheme(addr: &str) -> String {
    let addr = addr.trim();
    if addr.contains("://") { addr.to_owned() } else { format!("http://{addr}") }
}

/// `KEY=VALUE` lines as compose's env files have them: `#` comments and blank lines skipped,
/// one pair of surrounding quotes removed.
pub fn parse_env_file(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| {
            let v = v.trim();
            let unquoted =
                ['"', '\''].iter().find_map(|q| v.strip_prefix(*q).and_then(|v| v.strip_suffix(*q))).unwrap_or(v);
            (k.trim().to_owned(), unquoted.to_owned())
        })
        .collect()
}

/// A refused call as an error: the method, the gRPC code and the server's message (which
/// names the field at fault).
fn refused(method: &'static str) -> impl Fn(tonic::Status) -> anyhow::Error {
    move |s| {
        let hint = match s.code() {
            tonic::Code::Unauthenticated => {
                " (give the job API's token: --token, METAHRL_TOKEN, or METAHRL_TOKEN in --env-file)"
            }
            tonic::Code::Unavailable => " (is the coordinator running there? --addr, METAHRL_ADDR)",
            _ => "",
        };
        anyhow!("{method}: {:?}: {}{hint}", s.code(), s.message())
    }
}

/// A connected client of the job API.
struct Api {
    client: CoordinatorClient<Channel>,
    addr: String,
    auth: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

impl Api {
    async fn connect(target: &Target) -> Result<Api> {
        let auth = match &target.token {
            Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| anyhow!("the token is not valid header text"))?),
            None => None,
        };
        let channel = tonic::transport::Endpoint::from_shared(target.addr.clone())
            .with_context(|| format!("--addr {:?} is not a URL", target.addr))?
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .with_context(|| format!("connecting to the job API at {}", target.addr))?;
        Ok(Api { client: CoordinatorClient::new(channel), addr: target.addr.clone(), auth })
    }

    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(message);
        if let Some(a) = &self.auth {
            r.metadata_mut().insert("authorization", a.clone());
        }
        r
    }

    /// A job file or a preset name: a preset goes by name (the server's presets are the ones
    /// that count); a file is parsed and validated here first, so that its errors name the
    /// file's fields before anything is sent.
    async fn submit(&mut self, job: &str) -> Result<pb::Job> {
        let request = if !job.ends_with(".json") && !Path::new(job).exists() {
            pb::SubmitJobRequest { spec: None, preset: job.to_owned() }
        } else {
            let text = std::fs::read_to_string(job).with_context(|| format!("reading {job}"))?;
            let value: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {job}"))?;
            match (value.get("spec"), value.get("preset")) {
                (None, Some(serde_json::Value::String(name))) => {
                    pb::SubmitJobRequest { spec: None, preset: name.clone() }
                }
                (None, Some(_)) => bail!("{job}: `preset` must be a preset's name"),
                (Some(_), Some(_)) => bail!("{job}: give either `spec` or `preset`, not both"),
                (spec, None) => {
                    let text = spec.map_or(text.clone(), |s| s.to_string());
                    let spec = metahrl_coordinator::JobSpec::from_json(&text).map_err(|e| anyhow!("{job}: {e}"))?;
                    pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&spec)), preset: String::new() }
                }
            }
        };
        let r = self.request(request);
        Ok(self.client.submit_job(r).await.map_err(refused("SubmitJob"))?.into_inner())
    }

    async fn get(&mut self, id: &str) -> Result<pb::Job> {
        let r = self.request(pb::GetJobRequest { job_id: id.to_owned() });
        Ok(self.client.get_job(r).await.map_err(refused("GetJob"))?.into_inner())
    }

    async fn results(&mut self, id: &str) -> Result<pb::JobResults> {
        let r = self.request(pb::GetResultsRequest { job_id: id.to_owned() });
        Ok(self.client.get_results(r).await.map_err(refused("GetResults"))?.into_inner())
    }

    async fn cancel(&mut self, id: &str) -> Result<pb::Job> {
        let r = self.request(pb::CancelJobRequest { job_id: id.to_owned() });
        Ok(self.client.cancel_job(r).await.map_err(refused("CancelJob"))?.into_inner())
    }

    /// Every job, all pages.
    async fn list(&mut self) -> Result<Vec<pb::Job>> {
        let (mut jobs, mut token) = (Vec::new(), String::new());
        loop {
            let r = self.request(pb::ListJobsRequest { page_size: 0, page_token: token });
            let page = self.client.list_jobs(r).await.map_err(refused("ListJobs"))?.into_inner();
            jobs.extend(page.jobs);
            if page.next_page_token.is_empty() {
                return Ok(jobs);
            }
            token = page.next_page_token;
        }
    }

    /// Follows the job to its end, drawing its progress (a bar at a terminal, else lines on
    /// `out`); returns the last message, whose status is final. A stream that breaks (the
    /// coordinator restarting) is opened again, for a minute at most without a message.
    async fn watch(&mut self, id: &str, tty: bool, out: &mut impl std::io::Write) -> Result<pb::JobProgress> {
        const PATIENCE: Duration = Duration::from_secs(60);
        let mut view = Progress::new(tty);
        let mut quiet_since = tokio::time::Instant::now();
        loop {
            let r = self.request(pb::WatchJobRequest { job_id: id.to_owned() });
            let broke = match self.client.watch_job(r).await {
                Ok(stream) => {
                    let mut stream = stream.into_inner();
                    loop {
                        match stream.message().await {
                            Ok(Some(p)) => {
                                quiet_since = tokio::time::Instant::now();
                                view.show(&p, out)?;
                                if is_terminal(&p.status) {
                                    view.finish(&p, out)?;
                                    return Ok(p);
                                }
                            }
                            Ok(None) => break anyhow!("the stream ended before the job did"),
                            Err(s) => break refused("WatchJob")(s),
                        }
                    }
                }
                // Refused outright (no such job, a bad token): asking again changes nothing.
                Err(s) if s.code() != tonic::Code::Unavailable => return Err(refused("WatchJob")(s)),
                Err(s) => refused("WatchJob")(s),
            };
            if quiet_since.elapsed() > PATIENCE {
                return Err(broke.context(format!("no progress from {} for {} s", self.addr, PATIENCE.as_secs())));
            }
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
    }

    /// Streams the job's files (all, or those under `path`) into `dest`; returns the files
    /// and bytes written.
    async fn fetch(&mut self, id: &str, path: &str, dest: &Path) -> Result<(usize, u64)> {
        let r = self.request(pb::FetchJobFilesRequest { job_id: id.to_owned(), path: path.to_owned() });
        let mut stream = self.client.fetch_job_files(r).await.map_err(refused("FetchJobFiles"))?.into_inner();
        std::fs::create_dir_all(dest).with_context(|| format!("creating {}", dest.display()))?;
        let mut writer = FileWriter::new(dest);
        while let Some(chunk) = stream.message().await.map_err(refused("FetchJobFiles"))? {
            writer.chunk(&chunk)?;
        }
        writer.done()
    }
}

/// Whether a message's status is one a job does not leave: the coordinator's own rule.
fn is_terminal(status: &str) -> bool {
    JobStatus::from_name(status).is_some_and(JobStatus::is_terminal)
}

/// Puts the chunks of `FetchJobFiles` into files under `root`: each file in a temporary file
/// beside its place, renamed there at its last chunk once its size and SHA-256 check, so that
/// a fetch that breaks leaves no half-written file under a real name.
struct FileWriter {
    root: PathBuf,
    current: Option<OpenFile>,
    files: usize,
    bytes: u64,
}

struct OpenFile {
    name: String,
    path: PathBuf,
    part: PathBuf,
    file: std::fs::File,
    written: u64,
    hash: sha2::Sha256,
}

impl FileWriter {
    fn new(root: &Path) -> Self {
        FileWriter { root: root.to_owned(), current: None, files: 0, bytes: 0 }
    }

    fn chunk(&mut self, c: &pb::JobFileChunk) -> Result<()> {
        use sha2::Digest as _;
        use std::io::Write as _;
        if self.current.as_ref().is_some_and(|f| f.name != c.path) {
            bail!("the server sent {} before the end of {}", c.path, self.current.as_ref().map_or("", |f| &f.name));
        }
        if self.current.is_none() {
            // The server keeps paths inside the job directory; so does this client, whatever
            // a server sends.
            let relative = metahrl_coordinator::job_files::relative_path(&c.path)
                .map_err(|why| anyhow!("the server sent a file path that is not the job's: {why}"))?;
            if relative.as_os_str().is_empty() {
                bail!("the server sent a chunk without a file path");
            }
            let path = self.root.join(&relative);
            let dir = path.parent().expect("a path under the root has a parent");
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let file_name = path.file_name().expect("a relative path with components has a file name");
            let part = dir.join(format!(".{}.part", file_name.to_string_lossy()));
            let file = std::fs::File::create(&part).with_context(|| format!("creating {}", part.display()))?;
            self.current =
                Some(OpenFile { name: c.path.clone(), path, part, file, written: 0, hash: Default::default() });
        }
        let f = self.current.as_mut().expect("set just above");
        if c.offset != f.written {
            bail!("{}: a chunk at offset {} where {} bytes were written", c.path, c.offset, f.written);
        }
        f.file.write_all(&c.data).with_context(|| format!("writing {}", f.part.display()))?;
        f.hash.update(&c.data);
        f.written += c.data.len() as u64;
        if !c.last {
            return Ok(());
        }
        let f = self.current.take().expect("set just above");
        let sha: String = f.hash.finalize().iter().map(|b| format!("{b:02x}")).collect();
        if sha != c.sha256 {
            let _ = std::fs::remove_file(&f.part);
            bail!("{}: SHA-256 {sha} of the bytes received, the server says {}", c.path, c.sha256);
        }
        drop(f.file);
        std::fs::rename(&f.part, &f.path).with_context(|| format!("renaming {} into place", f.part.display()))?;
        self.files += 1;
        self.bytes += f.written;
        Ok(())
    }

    fn done(mut self) -> Result<(usize, u64)> {
        if let Some(f) = self.current.take() {
            let _ = std::fs::remove_file(&f.part);
            bail!("the stream ended inside {}", f.name);
        }
        Ok((self.files, self.bytes))
    }
}

/// `watch`'s display: a bar at a terminal, one line per change otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    last_line: String,
}

impl Progress {
    fn new(tty: bool) -> Self {
        let bar = tty.then(|| {
            let bar = indicatif::ProgressBar::new(1);
            bar.set_style(
                indicatif::ProgressStyle::with_template("[{elapsed_precise}] [{bar:30}] {pos}/{len} units {msg}")
                    .expect("the template is a constant, checked by this module's tests")
                    .progress_chars("=> "),
            );
            bar
        });
        Progress { bar, last_line: String::new() }
    }

    fn show(&mut self, p: &pb::JobProgress, out: &mut impl std::io::Write) -> Result<()> {
        match &self.bar {
            Some(bar) => {
                bar.set_length(u64::from(p.units_total.max(1)));
                bar.set_position(u64::from(p.units_done));
                bar.set_message(bar_message(p));
            }
            None => {
                let line = progress_line(p);
                if line != self.last_line {
                    writeln!(out, "{line}")?;
                    out.flush()?;
                    self.last_line = line;
                }
            }
        }
        Ok(())
    }

    fn finish(&mut self, p: &pb::JobProgress, out: &mut impl std::io::Write) -> Result<()> {
        if let Some(bar) = self.bar.take() {
            bar.finish();
            writeln!(out, "{}", progress_line(p))?;
        }
        Ok(())
    }
}

/// The stages of the running units, each once (`skills+meta_test`), else the unit's.
fn stages(p: &pb::JobProgress) -> String {
    let mut names: Vec<&str> = Vec::new();
    for u in &p.running {
        if !names.contains(&u.stage.as_str()) {
            names.push(&u.stage);
        }
    }
    if names.is_empty() { p.stage.clone() } else { names.join("+") }
}

fn key_metrics(p: &pb::JobProgress) -> Vec<String> {
    KEY_METRICS
        .iter()
        .filter_map(|k| p.latest_metrics.iter().find(|m| m.name == *k))
        .map(|m| format!("{}={}", m.name, short(m.value)))
        .collect()
}

/// A metric for a person: four significant digits at most.
fn short(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (3 - v.abs().log10().floor() as i32).clamp(0, 6) as usize;
    format!("{v:.digits$}")
}

/// One line of `watch` off a terminal: `STATUS units=DONE/TOTAL env_steps=N stage=S
/// [METRIC=VALUE ...]` (stage left out when nothing runs).
pub fn progress_line(p: &pb::JobProgress) -> String {
    let mut parts = vec![p.status.clone(), format!("units={}/{}", p.units_done, p.units_total)];
    parts.push(format!("env_steps={}", p.env_steps));
    let stage = stages(p);
    if !stage.is_empty() && !is_terminal(&p.status) {
        parts.push(format!("stage={stage}"));
    }
    parts.extend(key_metrics(p));
    parts.join(" ")
}

fn bar_message(p: &pb::JobProgress) -> String {
    let mut parts = vec![p.status.clone(), format!("{} env steps", p.env_steps)];
    let stage = stages(p);
    if !stage.is_empty() {
        parts.push(stage);
    }
    parts.extend(key_metrics(p));
    parts.join(" | ")
}

fn list_line(j: &pb::Job) -> String {
    let p = j.progress.clone().unwrap_or_default();
    let name = j.spec.as_ref().map_or("", |s| s.name.as_str());
    format!("{}\t{}\t{}/{}\t{}\t{}", j.job_id, j.status, p.units_done, p.units_total, p.env_steps, name)
}

/// Columns of text, each as wide as its widest cell, numbers (cells that parse as one) to the
/// right.
fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut widths: Vec<usize> = header.iter().map(|h| h.len()).collect();
    for row in rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let numeric: Vec<bool> =
        (0..header.len()).map(|i| rows.iter().all(|r| r.get(i).is_some_and(|c| c.parse::<f64>().is_ok()))).collect();
    let line = |cells: Vec<&str>| {
        let padded: Vec<String> = cells
            .iter()
            .enumerate()
            .map(
                |(i, c)| if numeric[i] { format!("{c:>w$}", w = widths[i]) } else { format!("{c:<w$}", w = widths[i]) },
            )
            .collect();
        padded.join("  ").trim_end().to_owned() + "\n"
    };
    let mut out = line(header.to_vec());
    for row in rows {
        out += &line(row.iter().map(String::as_str).collect());
    }
    out
}

fn f2(v: f64) -> String {
    format!("{v:.2}")
}

/// `results` as text: a heading line, then Table 1, Figure 2 and Table 2.
pub fn results_text(r: &pb::JobResults) -> String {
    let digest = if r.results_digest.is_empty() { "none yet" } else { &r.results_digest };
    let mut out = format!("{} {}; results digest {digest}\n", r.job_id, r.status);
    out += "\nTable 1: reward after meta-test (mean and std over the evaluation episodes)\n";
    if r.table1.is_empty() {
        out += "(no rows yet)\n";
    } else {
        let rows: Vec<Vec<String>> = r
            .table1
            .iter()
            .map(|t| {
                vec![t.preset.clone(), t.skill.clone(), t.init.clone(), f2(t.mean), f2(t.std), t.episodes.to_string()]
            })
            .collect();
        out += &table(&["preset", "skill", "init", "mean", "std", "episodes"], &rows);
    }
    let updates = r.figure2.iter().map(|f| f.reward.len()).max().unwrap_or(0);
    out += &format!("\nFigure 2: mean reward after 0..{} updates\n", updates.saturating_sub(1));
    if r.figure2.is_empty() {
        out += "(no curves yet)\n";
    } else {
        let points: Vec<String> = (0..updates).map(|i| i.to_string()).collect();
        let mut header = vec!["preset", "skill", "init"];
        header.extend(points.iter().map(String::as_str));
        let rows: Vec<Vec<String>> = r
            .figure2
            .iter()
            .map(|f| {
                let mut row = vec![f.preset.clone(), f.skill.clone(), f.init.clone()];
                row.extend((0..updates).map(|i| f.reward.get(i).map_or_else(|| "-".into(), |v| f2(*v))));
                row
            })
            .collect();
        out += &table(&header, &rows);
    }
    out += "\nTable 2: maze success, and env steps to the goal over the successful episodes\n";
    if r.table2.is_empty() {
        out += "(no rows yet)\n";
    } else {
        let rows: Vec<Vec<String>> = r
            .table2
            .iter()
            .map(|t| {
                vec![
                    t.setting.clone(),
                    t.init.clone(),
                    f2(t.success_fraction),
                    t.successes.to_string(),
                    t.episodes.to_string(),
                    format!("{:.1}", t.steps_mean),
                    format!("{:.1}", t.steps_std),
                ]
            })
            .collect();
        out += &table(&["setting", "init", "success", "successes", "episodes", "steps_mean", "steps_std"], &rows);
    }
    out
}

/// A double as proto3 JSON has it: a number, or "NaN", "Infinity", "-Infinity".
fn number(v: f64) -> serde_json::Value {
    match serde_json::Number::from_f64(v) {
        Some(n) => serde_json::Value::Number(n),
        None if v.is_nan() => "NaN".into(),
        None if v > 0.0 => "Infinity".into(),
        None => "-Infinity".into(),
    }
}

fn numbers(v: &[f64]) -> serde_json::Value {
    v.iter().copied().map(number).collect()
}

fn env_json(e: Option<&pb::EnvConfig>) -> serde_json::Value {
    match e {
        None => serde_json::Value::Null,
        Some(e) => serde_json::json!({
            "friction": numbers(&e.friction),
            "torso_scale": number(e.torso_scale),
            "ankle_scale": numbers(&e.ankle_scale),
            "ctrl_range": number(e.ctrl_range),
        }),
    }
}

/// `results --json`: the GetResults message in proto3's JSON mapping, by hand (metahrl-proto
/// has no JSON codec), with the proto field names (snake_case, the job files' and the
/// hyperparameters' convention) and every field, zeros and empty lists included; this
/// module's tests check the names against the message descriptors.
pub fn results_json(r: &pb::JobResults) -> serde_json::Value {
    use serde_json::json;
    json!({
        "job_id": r.job_id,
        "status": r.status,
        "table1": r.table1.iter().map(|t| json!({
            "preset": t.preset,
            "skill": t.skill,
            "init": t.init,
            "mean": number(t.mean),
            "std": number(t.std),
            "episodes": t.episodes,
            "env": env_json(t.env.as_ref()),
        })).collect::<Vec<_>>(),
        "figure2": r.figure2.iter().map(|f| json!({
            "preset": f.preset,
            "skill": f.skill,
            "init": f.init,
            "reward": numbers(&f.reward),
        })).collect::<Vec<_>>(),
        "table2": r.table2.iter().map(|t| json!({
            "setting": t.setting,
            "init": t.init,
            "success_fraction": number(t.success_fraction),
            "steps_mean": number(t.steps_mean),
            "steps_std": number(t.steps_std),
            "episodes": t.episodes,
            "successes": t.successes,
            "env": env_json(t.env.as_ref()),
        })).collect::<Vec<_>>(),
        "results_digest": r.results_digest,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_follow_the_final_status() {
        assert_eq!([exit_code("succeeded"), exit_code("failed"), exit_code("cancelled")], [0, 1, 3]);
        assert_eq!(exit_code("running"), EXIT_ERROR);
    }

    #[test]
    fn flags_then_environment_then_the_env_file_then_defaults() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let file = dir.path().join("metahrl.env");
        std::fs::write(&file, "# comment\nMETAHRL_TOKEN='from-file'\nMETAHRL_ACTOR_TOKEN=other\nRUST_LOG=info\n")
            .expect("the temporary directory is writable");
        let t = Target::resolve(None, None, &file).unwrap();
        assert_eq!(t, Target { addr: DEFAULT_ADDR.into(), token: Some("from-file".into()) });
        let t = Target::resolve(Some("10.0.0.1:6000".into()), Some("flag".into()), &file).unwrap();
        assert_eq!(t, Target { addr: "http://10.0.0.1:6000".into(), token: Some("flag".into()) });
        std::fs::write(&file, "METAHRL_ADDR=http://coordinator:50051\n").expect("writable");
        let t = Target::resolve(None, None, &file).unwrap();
        assert_eq!(t, Target { addr: "http://coordinator:50051".into(), token: None });
        let t = Target::resolve(None, None, &dir.path().join("missing.env")).unwrap();
        assert_eq!(t, Target { addr: DEFAULT_ADDR.into(), token: None });
    }

    #[test]
    fn the_bar_template_parses() {
        drop(Progress::new(true));
    }

    /// The hand mapping names every field of the messages it maps, as the descriptors do: a
    /// field added to the proto and not here fails this test.
    #[test]
    fn results_json_names_every_field_of_the_proto() {
        use prost::Message as _;
        let set = prost_types::FileDescriptorSet::decode(metahrl_proto::FILE_DESCRIPTOR_SET)
            .expect("the crate's own descriptor set decodes");
        let fields = |message: &str| -> Vec<String> {
            let m = set
                .file
                .iter()
                .filter(|f| f.package() == "metahrl.v1")
                .flat_map(|f| &f.message_type)
                .find(|m| m.name() == message)
                .unwrap_or_else(|| panic!("no message {message}"));
            let mut names: Vec<String> = m.field.iter().map(|f| f.name().to_owned()).collect();
            names.sort();
            names
        };
        let keys = |v: &serde_json::Value| -> Vec<String> {
            let mut k: Vec<String> = v.as_object().expect("an object").keys().cloned().collect();
            k.sort();
            k
        };
        let env = pb::EnvConfig { friction: vec![1.0, f64::NAN], ..Default::default() };
        let r = pb::JobResults {
            table1: vec![pb::Table1Row { env: Some(env.clone()), ..Default::default() }],
            figure2: vec![pb::Figure2Curve::default()],
            table2: vec![pb::Table2Row { env: Some(env), ..Default::default() }],
            ..Default::default()
        };
        let v = results_json(&r);
        assert_eq!(keys(&v), fields("JobResults"));
        assert_eq!(keys(&v["table1"][0]), fields("Table1Row"));
        assert_eq!(keys(&v["figure2"][0]), fields("Figure2Curve"));
        assert_eq!(keys(&v["table2"][0]), fields("Table2Row"));
        assert_eq!(keys(&v["table2"][0]["env"]), fields("EnvConfig"));
        // Zeros are there, and a NaN is proto3 JSON's string.
        assert_eq!(v["table2"][0]["successes"], 0);
        assert_eq!(v["table1"][0]["env"]["friction"], serde_json::json!([1.0, "NaN"]));
    }

    #[test]
    fn tables_align_and_numbers_go_right() {
        let t = table(&["name", "value"], &[vec!["a".into(), "1.50".into()], vec!["longer".into(), "12.25".into()]]);
        assert_eq!(t, "name    value\na        1.50\nlonger  12.25\n");
    }

    #[test]
    fn a_progress_line_has_status_units_steps_stage_and_key_metrics() {
        let p = pb::JobProgress {
            status: "running".into(),
            units_done: 3,
            units_total: 10,
            env_steps: 123_456,
            running: vec![pb::RunningUnit { stage: "skills".into(), ..Default::default() }],
            latest_metrics: vec![
                pb::Metric { name: "charts/episodic_return".into(), value: 12.3456 },
                pb::Metric { name: "losses/approx_kl".into(), value: 0.01 },
            ],
            ..Default::default()
        };
        assert_eq!(progress_line(&p), "running units=3/10 env_steps=123456 stage=skills charts/episodic_return=12.35");
        let done = pb::JobProgress { status: "succeeded".into(), units_done: 10, ..p };
        assert!(progress_line(&done).starts_with("succeeded units=10/10 env_steps=123456 charts/"));
    }

    #[test]
    fn chunks_become_files_only_when_whole_and_checked() {
        use sha2::Digest as _;
        let dir = tempfile::tempdir().expect("a temporary directory");
        let sha = |b: &[u8]| -> String { sha2::Sha256::digest(b).iter().map(|x| format!("{x:02x}")).collect() };
        let chunk = |path: &str, offset: u64, data: &[u8], last: bool, sha256: String| pb::JobFileChunk {
            path: path.into(),
            offset,
            data: data.to_vec().into(),
            size: 6,
            last,
            sha256,
        };
        let mut w = FileWriter::new(dir.path());
        w.chunk(&chunk("a/b.txt", 0, b"abc", false, String::new())).unwrap();
        assert!(!dir.path().join("a/b.txt").exists(), "not under its name before its last chunk");
        w.chunk(&chunk("a/b.txt", 3, b"def", true, sha(b"abcdef"))).unwrap();
        assert_eq!(std::fs::read(dir.path().join("a/b.txt")).unwrap(), b"abcdef");
        assert_eq!(w.done().unwrap(), (1, 6));
        let mut w = FileWriter::new(dir.path());
        assert!(w.chunk(&chunk("../escape", 0, b"x", true, sha(b"x"))).is_err());
        assert!(w.chunk(&chunk("/abs", 0, b"x", true, sha(b"x"))).is_err());
        assert!(w.chunk(&chunk("c", 1, b"x", true, sha(b"x"))).is_err(), "a gap");
        let mut w = FileWriter::new(dir.path());
        assert!(w.chunk(&chunk("d", 0, b"x", true, sha(b"y"))).is_err(), "a wrong digest");
        assert!(!dir.path().join("d").exists());
        let mut w = FileWriter::new(dir.path());
        w.chunk(&chunk("e", 0, b"x", false, String::new())).unwrap();
        assert!(w.done().is_err(), "a stream that ends inside a file");
    }
}
