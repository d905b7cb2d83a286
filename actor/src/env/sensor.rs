//! The maze's range sensor: `n` rays over a span centred on the torso heading, two channels
//! (walls, goal). Ray k points at `heading - span/2 + (2k+1)/(2n) span`; each ray finds its
//! nearest hit among wall cells and the goal cell by walking the grid cell by cell (exact for
//! the axis-aligned cells, and a handful of cells per ray, so cheap enough for every step).
//!
//! Output layout: `out[k]` is ray k's wall channel, `out[n + k]` its goal channel; the channel
//! that was hit reads `(range - d) / range`, the other 0; a ray with no hit within range reads 0, 0.

use metahrl_core::layout::N_RAYS;

use super::maze::{Cell, Maze};

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    pub range: f64,
    /// Angular span of the fan, radians.
    pub span: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams { range: 10.0, span: std::f64::consts::PI }
    }
}

/// What a ray hit first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hit {
    Wall(f64),
    Goal(f64),
}

/// The ray fan; per-ray angle offsets precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct RaySensor {
    pub params: SensorParams,
    offsets: [f64; N_RAYS],
}

impl RaySensor {
    pub fn new(params: SensorParams) -> Result<Self, String> {
        if !(params.range.is_finite() && params.range > 0.0) {
            return Err(format!("sensor.range = {}: must be positive", params.range));
        }
        if !(params.span.is_finite() && params.span >= 0.0) {
            return Err(format!("sensor.span = {}: must not be negative", params.span));
        }
        let n = N_RAYS as f64;
        let mut offsets = [0.0; N_RAYS];
        for (k, o) in offsets.iter_mut().enumerate() {
            *o = -params.span / 2.0 + (2 * k + 1) as f64 / (2.0 * n) * params.span;
        }
        Ok(RaySensor { params, offsets })
    }

    /// Angle of ray k relative to the heading.
    pub fn offset(&self, k: usize) -> f64 {
        self.offsets[k]
    }

    /// Readings from (x, y) with the given heading into `out` (`2 * N_RAYS` values).
    pub fn read(&self, maze: &Maze, x: f64, y: f64, heading: f64, out: &mut [f32]) {
        let range = self.params.range;
        let (wall, goal) = out.split_at_mut(N_RAYS);
        for (k, &off) in self.offsets.iter().enumerate() {
            let (w, g) = match cast(maze, x, y, heading + off, range) {
                Some(Hit::Wall(d)) => ((range - d) / range, 0.0),
                Some(Hit::Goal(d)) => (0.0, (range - d) / range),
                None => (0.0, 0.0),
            };
            wall[k] = w as f32;
            goal[k] = g as f32;
        }
    }
}

/// The nearest wall or goal cell along the ray from (x, y) at `angle`, within `range`
/// (grid traversal in cell units; distances in world units).
pub fn cast(maze: &Maze, x: f64, y: f64, angle: f64, range: f64) -> Option<Hit> {
    let s = maze.scaling;
    let (dx, dy) = (angle.cos(), angle.sin());
    // Continuous grid coordinates: cell (i, j) covers u in [j, j+1), v in [i, i+1).
    let u = x / s + maze.start.1 as f64 + 0.5;
    let v = y / s + maze.start.0 as f64 + 0.5;
    let (rows, cols) = (maze.rows() as i64, maze.cols() as i64);
    let (mut j, mut i) = (u.floor() as i64, v.floor() as i64);
    let hit = |i: i64, j: i64, t: f64| -> Option<Option<Hit>> {
        if i < 0 || j < 0 || i >= rows || j >= cols {
            return None;
        }
        match maze.cells[i as usize][j as usize] {
            Cell::Wall => Some(Some(Hit::Wall(t))),
            Cell::Goal => Some(Some(Hit::Goal(t))),
            Cell::Free => Some(None),
        }
    };
    let axis = |p: f64, cell: i64, d: f64| -> (i64, f64, f64) {
        // (step, distance to the first boundary, distance between boundaries), in world units.
        if d > 0.0 {
            (1, ((cell + 1) as f64 - p) * s / d, s / d)
        } else if d < 0.0 {
            (-1, (cell as f64 - p) * s / d, -s / d)
        } else {
            (0, f64::INFINITY, f64::INFINITY)
        }
    };
    let (step_j, mut t_j, dt_j) = axis(u, j, dx);
    let (step_i, mut t_i, dt_i) = axis(v, i, dy);
    let outside = i < 0 || j < 0 || i >= rows || j >= cols;
    if !outside && let Some(Some(h)) = hit(i, j, 0.0) {
        return Some(h);
    }
    // A ray starting outside the grid may still enter it: walk until range either way.
    loop {
        let t = if t_j < t_i {
            j += step_j;
            let t = t_j;
            t_j += dt_j;
            t
        } else {
            i += step_i;
            let t = t_i;
            t_i += dt_i;
            t
        };
        if t > range {
            return None;
        }
        if let Some(Some(h)) = hit(i, j, t) {
            return Some(h);
        }
    }
}
