//! Pictures: the ant in a configuration, rendered by MuJoCo's own offscreen renderer (EGL;
//! Mesa's software rasteriser is enough, no display needed), and a top-down picture of a maze
//! with the path of the ant's centre of mass, drawn here pixel by pixel (walls, goal, path)
//! so that it works wherever the binary runs, with or without OpenGL.

use std::path::Path;

use metahrl_core::EnvConfig;
use metahrl_core::rng::Rng;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::env::maze::{Cell, Maze};
use crate::env::{Env, EnvError, EnvParams, MazeEnv, SkillEnv};
use crate::rollout::{ChooseBy, maze_episode};

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{0}")]
    Env(#[from] EnvError),
    #[error("MuJoCo offscreen rendering failed (it needs EGL, e.g. Debian's libegl1 and libegl-mesa0): {0}")]
    Gl(String),
    #[error("writing {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("encoding {path}: {source}")]
    Png { path: String, source: png::EncodingError },
    #[error("a skill policy does not fit: {0}")]
    Policy(String),
}

/// Renders the ant in `config` standing on the floor (after `settle_steps` steps of zero
/// control from the reset pose) to a `width x height` PNG at `out`.
pub fn render_ant(
    config: &EnvConfig,
    width: usize,
    height: usize,
    settle_steps: u32,
    out: &Path,
) -> Result<(), RenderError> {
    let params = EnvParams {
        reset: crate::env::ResetParams { qpos_noise: 0.0, qvel_noise: 0.0, ..Default::default() },
        ..EnvParams::default()
    };
    let mut env = SkillEnv::new(config, &params, metahrl_core::SkillDirection::PlusX, Default::default(), u32::MAX)?;
    env.reset(&mut Rng::new(0));
    for _ in 0..settle_steps {
        env.step(&[0.0; 8]);
    }
    let model = env.ant.model();
    let renderer = MjRenderer::new(model, width, height, 0).map_err(|e| RenderError::Gl(e.to_string()))?;
    let drawn = draw_ant(config, &env, renderer, out);
    release_egl_thread();
    drawn
}

/// [`render_ant`]'s frame, drawn with `renderer`, which is dropped before it returns.
fn draw_ant(config: &EnvConfig, env: &SkillEnv, mut renderer: MjRenderer, out: &Path) -> Result<(), RenderError> {
    let model = env.ant.model();
    let [x, y, _] = env.ant.torso_position();
    let cam = renderer.camera_mut();
    cam.lookat = [x, y, 0.3];
    cam.distance = 2.2 + config.torso_scale;
    cam.azimuth = 120.0;
    cam.elevation = -25.0;
    let mut data = MjData::new(model);
    data.qpos_mut().copy_from_slice(env.ant.data().qpos());
    data.forward();
    renderer.sync_data(&mut data).map_err(|e| RenderError::Gl(e.to_string()))?;
    renderer.render().map_err(|e| RenderError::Gl(e.to_string()))?;
    renderer.save_rgb(out).map_err(|e| RenderError::Gl(e.to_string()))
}

/// An RGB raster.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize, rgb: [u8; 3]) -> Self {
        Canvas { w, h, px: rgb.iter().copied().cycle().take(w * h * 3).collect() }
    }

    fn set(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&rgb);
        }
    }

    fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, rgb: [u8; 3]) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.set(x, y, rgb);
            }
        }
    }

    fn disk(&mut self, cx: f64, cy: f64, r: f64, rgb: [u8; 3]) {
        let ri = r.ceil() as i64;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                if (dx * dx + dy * dy) as f64 <= r * r {
                    self.set(cx.round() as i64 + dx, cy.round() as i64 + dy, rgb);
                }
            }
        }
    }

    fn line(&mut self, a: [f64; 2], b: [f64; 2], r: f64, rgb: [u8; 3]) {
        let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            self.disk(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), r, rgb);
        }
    }

    fn save(&self, out: &Path) -> Result<(), RenderError> {
        let path = out.display().to_string();
        let file = std::fs::File::create(out).map_err(|source| RenderError::Io { path: path.clone(), source })?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let png_err = |source| RenderError::Png { path: path.clone(), source };
        let mut writer = enc.write_header().map_err(png_err)?;
        writer.write_image_data(&self.px).map_err(png_err)
    }
}

/// Pixels per cell of the top-down picture.
pub const CELL_PX: usize = 80;

/// Draws `maze` from above (walls dark, goal green, start blue) with `path` (world x, y of
/// the centre of mass, in order) in red, ending in a dark red dot, and writes a PNG.
pub fn render_maze_path(maze: &Maze, path: &[[f64; 2]], out: &Path) -> Result<(), RenderError> {
    let (rows, cols) = (maze.rows(), maze.cols());
    let mut c = Canvas::new(cols * CELL_PX, rows * CELL_PX, [240, 240, 240]);
    // Row 0 is the lowest y, so it is drawn at the bottom of the image.
    let to_px = |p: [f64; 2]| {
        let u = p[0] / maze.scaling + maze.start.1 as f64 + 0.5;
        let v = p[1] / maze.scaling + maze.start.0 as f64 + 0.5;
        [u * CELL_PX as f64, (rows as f64 - v) * CELL_PX as f64]
    };
    for (i, row) in maze.cells.iter().enumerate() {
        for (j, &cell) in row.iter().enumerate() {
            let rgb = match cell {
                Cell::Wall => [70, 70, 90],
                Cell::Goal => [120, 200, 120],
                Cell::Free => continue,
            };
            let (x0, y0) = ((j * CELL_PX) as i64, ((rows - 1 - i) * CELL_PX) as i64);
            c.rect(x0, y0, x0 + CELL_PX as i64, y0 + CELL_PX as i64, rgb);
        }
    }
    let start = to_px(maze.cell_center(maze.start));
    c.disk(start[0], start[1], 8.0, [60, 90, 220]);
    for w in path.windows(2) {
        c.line(to_px(w[0]), to_px(w[1]), 1.5, [220, 40, 40]);
    }
    if let Some(&last) = path.last() {
        let p = to_px(last);
        c.disk(p[0], p[1], 5.0, [140, 0, 0]);
    }
    c.save(out)
}

/// The centre-of-mass path of an ant in `maze_id` driven by untrained stand-ins for the
/// hierarchy (four random 3x64 skill policies, switched uniformly at random every
/// `skill_horizon` steps), for `env_steps` steps or until the episode ends. Trained policies
/// give purposeful paths; this only shows the machinery.
pub fn random_hierarchy_path(
    config: &EnvConfig,
    maze: &metahrl_core::maze::MazeSpec,
    seed: u64,
    env_steps: u32,
    skill_horizon: u32,
) -> Result<(Maze, Vec<[f64; 2]>), RenderError> {
    use metahrl_core::layout::{ACT_DIM, HIDDEN, SKILL_OBS_DIM};
    use metahrl_core::policy::{Actor, Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};

    // The weights have their own stream; the episode's is the rollout's (episode 0 of `seed`).
    let mut rng = Rng::derived(seed, &[1]);
    let mut skills: Vec<Actor> = (0..4)
        .map(|_| {
            let shape = MlpShape::new(SKILL_OBS_DIM, &HIDDEN, ACT_DIM);
            let mut params = shape.init(&mut rng, 1.0);
            params.extend([-0.5f32; ACT_DIM]);
            let cshape = MlpShape::new(SKILL_OBS_DIM, &HIDDEN, 1);
            let critic = Mlp::new(cshape.clone(), vec![0.0; cshape.n_params()]).expect("zeros fit the shape");
            let policy =
                PolicyNet::new(shape, Head::Gaussian { act_dim: ACT_DIM }, params).expect("init fits the shape");
            Actor::new(policy, critic, ObsNormalizer::identity(SKILL_OBS_DIM)).expect("shapes are built to match")
        })
        .collect();
    let mut random = ChooseBy(|_: &MazeEnv, rng: &mut Rng| rng.below(4) as usize);
    let (_, maze, path) = maze_episode(config, maze, &mut skills, &mut random, seed, env_steps, skill_horizon)?;
    Ok((maze, path))
}

/// What [`draw_trained_episodes`] runs.
#[derive(Debug, Clone)]
pub struct TrainedEpisodes {
    pub config: EnvConfig,
    pub maze: metahrl_core::maze::MazeSpec,
    pub skills: [std::sync::Arc<metahrl_core::task::PolicyBundle>; 4],
    pub master: std::sync::Arc<metahrl_core::task::PolicyBundle>,
    pub seed: u64,
    /// At most this many episodes, until one reaches the goal and one does not.
    pub episodes: u32,
    pub max_steps: u32,
    pub skill_horizon: u32,
    /// Sequence the skills by the cell oracle ([`crate::hierarchy::Arm::CellOracle`]) instead
    /// of the master.
    pub oracle: bool,
    /// Where the first success and the first failure are drawn (`-success`/`-failure`, and
    /// `-oracle` with the oracle, before `.png`).
    pub out: std::path::PathBuf,
}

/// `metahrl render --master-dir`: episodes of a trained hierarchy (the master sampling skills
/// every `skill_horizon` steps, as in evaluation: the rollout is exactly the actors'), the
/// first success and the first failure drawn from above. `say` gets one line per episode and
/// per picture. Returns (successes, episodes run).
pub fn draw_trained_episodes(t: &TrainedEpisodes, mut say: impl FnMut(String)) -> Result<(u32, u32), RenderError> {
    use metahrl_core::task::{RolloutLength, RolloutTask, TaskKind};
    use metahrl_core::trajectory::EpisodeEnd;

    let out = |what: &str| {
        let stem = t.out.file_stem().map_or("maze".into(), |s| s.to_string_lossy().into_owned());
        let oracle = if t.oracle { "-oracle" } else { "" };
        t.out.with_file_name(format!("{stem}{oracle}-{what}.png"))
    };
    let (mut drawn_success, mut drawn_failure, mut successes) = (false, false, 0);
    let mut run = 0;
    while run < t.episodes && !(drawn_success && drawn_failure) {
        let task = RolloutTask {
            task_id: u64::from(run),
            seed: metahrl_core::rng::derive_seed(t.seed, &[u64::from(run)]),
            env: t.config,
            kind: TaskKind::Maze {
                maze: t.maze.clone(),
                skill_horizon: t.skill_horizon,
                skills: t.skills.clone(),
                deterministic_skills: false,
            },
            policy: t.master.clone(),
            length: RolloutLength::Episodes(1),
            max_episode_steps: t.max_steps,
            deterministic: false,
        };
        let (success, env_steps, grid, path, choices) = if t.oracle {
            let h = crate::hierarchy::Hierarchy {
                config: t.config,
                maze: t.maze.clone(),
                skills: t.skills.clone(),
                master: None,
                skill_horizon: t.skill_horizon,
                max_steps: t.max_steps,
            };
            let r = crate::hierarchy::run_episode(&h, crate::hierarchy::Arm::CellOracle, task.seed)
                .map_err(|e| RenderError::Policy(e.to_string()))?;
            (r.reached_goal(), r.env_steps, r.maze, r.path, r.choices)
        } else {
            let (traj, grid, path) =
                crate::rollout::trace_maze(&task).map_err(|e| RenderError::Policy(e.to_string()))?;
            let episode = traj.episodes.first().ok_or_else(|| RenderError::Policy("no episode".into()))?;
            let choices = traj.actions.iter().map(|&a| a as usize).collect();
            (episode.end == EpisodeEnd::Goal, episode.env_steps, grid, path, choices)
        };
        successes += u32::from(success);
        let choices: Vec<String> = choices.iter().map(|c: &usize| c.to_string()).collect();
        say(format!(
            "episode {run}: {} after {env_steps} env steps; skills chosen (0 +x, 1 -x, 2 +y, 3 -y): {}",
            if success { "goal" } else { "no goal" },
            choices.join(" ")
        ));
        let drawn = if success { &mut drawn_success } else { &mut drawn_failure };
        if !*drawn {
            let file = out(if success { "success" } else { "failure" });
            render_maze_path(&grid, &path, &file)?;
            say(format!("wrote {} (episode {run}, {} path points)", file.display(), path.len()));
            *drawn = true;
        }
        run += 1;
    }
    Ok((successes, run))
}

/// What [`render_skill_video`] films.
#[derive(Debug, Clone)]
pub struct SkillVideo {
    pub config: EnvConfig,
    pub skill: metahrl_core::SkillDirection,
    pub reward: metahrl_core::task::SkillRewardOptions,
    pub policy: std::sync::Arc<metahrl_core::task::PolicyBundle>,
    /// The episode is the rollout's of a task with this seed (its reset noise and actions).
    pub seed: u64,
    /// Time limit of the episode (env steps); it may end earlier, when the ant falls.
    pub max_steps: u32,
    /// One frame every this many env steps (0.02 s each).
    pub every: u32,
    pub width: usize,
    pub height: usize,
    pub out: std::path::PathBuf,
}

/// `metahrl render --video`: one episode of a trained skill policy, filmed by MuJoCo's
/// offscreen renderer with the camera following the torso, written as an animated PNG (APNG:
/// plays in every browser, no codec needed) at the episode's real speed. The episode is the
/// one a rollout of seed `seed` runs (`Rng::derived(seed, [0])`, sampled actions). Returns the
/// frames written and the episode's env steps.
pub fn render_skill_video(v: &SkillVideo) -> Result<(u32, u32), RenderError> {
    let mut actor =
        metahrl_core::policy::Actor::from_bundle(&v.policy).map_err(|e| RenderError::Policy(e.to_string()))?;
    let params = EnvParams::default();
    let mut env = SkillEnv::new(&v.config, &params, v.skill, v.reward, v.max_steps.max(1))?;
    let mut rng = Rng::derived(v.seed, &[0]);
    env.reset(&mut rng);
    // The camera's own copy of the model: the episode's ant is stepped while frames are drawn.
    let view = crate::env::compile_ant(&v.config, &params, &[])?;
    let model = view.model();
    let renderer = MjRenderer::new(model, v.width, v.height, 0).map_err(|e| RenderError::Gl(e.to_string()))?;
    let frames = film_episode(v, &mut actor, &mut env, &mut rng, model, renderer);
    release_egl_thread();
    let frames = frames?;
    let delay_ms = (f64::from(v.every.max(1)) * params.ant.timestep * 1000.0).round() as u16;
    write_apng(&v.out, &frames, v.width, v.height, delay_ms)?;
    Ok((frames.len() as u32, env.steps()))
}

/// The frames of [`render_skill_video`]'s episode, drawn with `renderer`, which is dropped
/// before it returns.
fn film_episode(
    v: &SkillVideo,
    actor: &mut metahrl_core::policy::Actor,
    env: &mut SkillEnv,
    rng: &mut Rng,
    model: &MjModel,
    mut renderer: MjRenderer,
) -> Result<Vec<Vec<u8>>, RenderError> {
    use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};

    let mut data = MjData::new(model);
    let mut frames: Vec<Vec<u8>> = Vec::new();
    let mut film = |env: &SkillEnv, renderer: &mut MjRenderer, data: &mut MjData<_>| -> Result<(), RenderError> {
        let [x, y, _] = env.ant.torso_position();
        let cam = renderer.camera_mut();
        cam.lookat = [x, y, 0.3];
        cam.distance = 3.0 + v.config.torso_scale;
        cam.azimuth = 120.0;
        cam.elevation = -25.0;
        data.qpos_mut().copy_from_slice(env.ant.data().qpos());
        data.forward();
        renderer.sync_data(data).map_err(|e| RenderError::Gl(e.to_string()))?;
        renderer.render().map_err(|e| RenderError::Gl(e.to_string()))?;
        frames.push(renderer.rgb_flat().ok_or_else(|| RenderError::Gl("RGB rendering is off".into()))?.to_vec());
        Ok(())
    };
    film(env, &mut renderer, &mut data)?;
    let (mut obs, mut action) = ([0f32; SKILL_OBS_DIM], [0f32; ACT_DIM]);
    env.observe(&mut obs);
    let every = v.every.max(1);
    loop {
        actor.act_gaussian(&obs, rng, false, &mut action);
        let step = env.step(&action);
        env.observe(&mut obs);
        if env.steps().is_multiple_of(every) || step.end.is_some() {
            film(env, &mut renderer, &mut data)?;
        }
        if step.end.is_some() {
            break;
        }
    }
    Ok(frames)
}

/// Releases the calling thread's EGL state, once its renderer is dropped.
///
/// Why: a renderer's context is current on the thread that drew with it, and EGL defers
/// deleting a context that is current until it stops being current. Dropping a `MjRenderer`
/// destroys its context while it is still current, so nothing was ever freed: each skill video
/// kept its context and Mesa's software rasteriser buffers (about 35 MB), and a coordinator
/// that films four skills per job grew by about 130 MB per job, for good. `eglReleaseThread`
/// makes no context current on the thread, which frees the deleted one.
fn release_egl_thread() {
    // SAFETY: libEGL is a C library with no initialisers of ours to run; the renderer just
    // dropped loaded the same library, so this only takes another reference to it.
    let lib = match unsafe { libloading::Library::new("libEGL.so.1") } {
        Ok(lib) => lib,
        Err(e) => {
            tracing::debug!(error = %e, "libEGL not loaded; no EGL thread state to release");
            return;
        }
    };
    // SAFETY: `eglReleaseThread` takes no arguments and returns an EGLBoolean (u32), as the
    // EGL 1.2+ specification declares it; the symbol lives as long as `lib`, which outlives
    // the call.
    unsafe {
        match lib.get::<unsafe extern "C" fn() -> u32>(b"eglReleaseThread\0") {
            Ok(release) => {
                if release() == 0 {
                    tracing::warn!("eglReleaseThread failed; the renderer's memory may stay allocated");
                }
            }
            Err(e) => tracing::debug!(error = %e, "libEGL has no eglReleaseThread"),
        }
    }
}

/// Frames of `width x height` RGB as an animated PNG that loops, `delay_ms` per frame.
fn write_apng(out: &Path, frames: &[Vec<u8>], width: usize, height: usize, delay_ms: u16) -> Result<(), RenderError> {
    let path = out.display().to_string();
    let png_err = |source| RenderError::Png { path: path.clone(), source };
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_animated(frames.len() as u32, 0).map_err(png_err)?;
        enc.set_frame_delay(delay_ms.max(1), 1000).map_err(png_err)?;
        let mut writer = enc.write_header().map_err(png_err)?;
        for f in frames {
            writer.write_image_data(f).map_err(png_err)?;
        }
        writer.finish().map_err(png_err)?;
    }
    metahrl_core::fs::write_atomic(out, &bytes).map_err(|source| RenderError::Io { path, source })
}
