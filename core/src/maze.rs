//! The Locomotion + Maze task's grid, as data: which layout, how large its cells and walls are,
//! the parsed grid in world coordinates, its shortest path, and the two oracles that choose a
//! skill from the ant's position along that path.
//!
//! Everything here is geometry and pure functions of it, so the job (validation), the wire
//! (tasks), the actors (walls, success, sensors) and the benches (oracles) share one reading.
//!
//! Coordinates: rows run along +y, columns along +x; cell (i, j) is centred at
//! `((j - j_r) s, (i - i_r) s)` where `(i_r, j_r)` is the start cell, so the ant starts at the
//! origin.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::task::SkillDirection;

/// Maze 1 of the paper's Figure 1, first row at the lowest y.
pub const MAZE1: &str = "1 1 1 1 1\n1 r 0 0 1\n1 1 1 0 1\n1 g 0 0 1\n1 1 1 1 1";

/// Largest accepted grid side (cells), so that a job cannot ask for a million wall boxes.
pub const MAX_GRID_SIDE: usize = 64;
/// Accepted cell sizes and wall heights (m): a cell must hold the ant, and neither may be absurd.
pub const CELL_SIZE_RANGE: [f64; 2] = [0.5, 100.0];
pub const WALL_HEIGHT_RANGE: [f64; 2] = [0.05, 100.0];

/// Which grid a maze task uses.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MazeLayout {
    /// The paper's Figure 1 maze ([`MAZE1`]).
    Maze1,
    /// Maze 1 reflected: its rows reversed, so start and goal swap ends (the paper's Maze 2).
    Maze2,
    /// A user's own grid, one string per row (the first row at the lowest y), cells separated
    /// by spaces: `1` wall, `0` free, `r` the start, `g` the goal.
    Grid(Vec<String>),
}

impl MazeLayout {
    /// A short label for reports: `maze1`, `maze2` or `grid RxC`.
    pub fn label(&self) -> String {
        match self {
            MazeLayout::Maze1 => "maze1".into(),
            MazeLayout::Maze2 => "maze2".into(),
            MazeLayout::Grid(rows) => {
                format!("grid {}x{}", rows.len(), rows.first().map_or(0, |r| r.split_whitespace().count()))
            }
        }
    }
}

/// A maze task's grid and geometry. The defaults are the authors' final setting: Maze 1, 2 m
/// cells, 1 m walls (rllab's `MazeEnv` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MazeSpec {
    pub layout: MazeLayout,
    /// Side of one square cell, m (rllab's `maze_scaling`).
    pub cell_size: f64,
    /// Height of the wall boxes, m.
    pub wall_height: f64,
    /// When a skill choice of the hierarchy ends before its h steps (none: always after h, as
    /// in the paper's Algorithm 2). Part of the maze task rather than of its geometry; a skill
    /// arena, which has no choices, ignores it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skill_stall: Option<SkillStall>,
}

impl Default for MazeSpec {
    fn default() -> Self {
        MazeSpec { layout: MazeLayout::Maze1, cell_size: 2.0, wall_height: 1.0, skill_stall: None }
    }
}

/// A skill choice that has stopped paying ends early: once the chosen skill has run `window`
/// env steps, the choice ends as soon as the ant's centre of mass has advanced less than
/// `min_progress_m` along the skill's direction over the last `window` steps (a skill pressed
/// against a wall, or walking into a corner), and the chooser decides again.
///
/// This gives a long h its exploration (a choice carries the ant far across open floor) without
/// its cost at a wall, where a skill that cannot advance would otherwise spend the rest of its
/// h steps there. The master's decisions then last a varying number of env steps; its return
/// is still discounted per decision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillStall {
    /// Env steps over which progress is measured, and the least a choice lasts.
    pub window: u32,
    /// Least advance along the skill's direction over `window` steps, m.
    pub min_progress_m: f64,
}

/// Accepted stall windows (env steps) and progress thresholds (m).
pub const STALL_WINDOW_RANGE: [u32; 2] = [1, 10_000];
pub const STALL_PROGRESS_RANGE: [f64; 2] = [1e-3, 100.0];

impl SkillStall {
    /// The field (relative to the maze: `skill_stall.window`) and reason of a rule out of range.
    pub fn check(&self) -> Result<(), MazeError> {
        let [lo, hi] = STALL_WINDOW_RANGE;
        if !(lo..=hi).contains(&self.window) {
            return Err(MazeError::new(
                "skill_stall.window",
                format!("{} is outside {lo}..={hi} env steps", self.window),
            ));
        }
        let [lo, hi] = STALL_PROGRESS_RANGE;
        let v = self.min_progress_m;
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            return Err(MazeError::new("skill_stall.min_progress_m", format!("{v} is outside {lo}..={hi} m")));
        }
        Ok(())
    }
}

/// The stall rule applied to one choice as it runs. It keeps the ant's last `window + 1`
/// positions along the chosen skill's direction, so that every hierarchical loop (the rollout's
/// and Python's env) ends a choice on the same step.
#[derive(Debug, Clone)]
pub struct StallWatch {
    rule: SkillStall,
    direction: SkillDirection,
    along: VecDeque<f64>,
}

impl StallWatch {
    pub fn new(rule: SkillStall) -> Self {
        StallWatch { rule, direction: SkillDirection::PlusX, along: VecDeque::with_capacity(rule.window as usize + 1) }
    }

    /// Starts a choice of the skill toward `direction`, with the ant's centre of mass at `xy`.
    pub fn begin(&mut self, direction: SkillDirection, xy: [f64; 2]) {
        self.direction = direction;
        self.along.clear();
        self.along.push_back(direction.along(xy[0], xy[1]));
    }

    /// Records where the ant is after one more env step of the choice; true once the choice has
    /// run `window` steps and advanced less than `min_progress_m` over the last `window`.
    pub fn stalled_after(&mut self, xy: [f64; 2]) -> bool {
        let w = self.rule.window as usize;
        if self.along.len() > w {
            self.along.pop_front();
        }
        self.along.push_back(self.direction.along(xy[0], xy[1]));
        match (self.along.front(), self.along.back()) {
            (Some(first), Some(last)) if self.along.len() > w => last - first < self.rule.min_progress_m,
            _ => false,
        }
    }
}

impl MazeSpec {
    pub fn is_default(&self) -> bool {
        *self == MazeSpec::default()
    }

    /// `maze1, 2 m cells, 1 m walls`: the geometry named in every report, with the stall rule
    /// when there is one (`..., a choice ends on under 0.5 m in 100 steps`).
    pub fn label(&self) -> String {
        let mut label = format!("{}, {} m cells, {} m walls", self.layout.label(), self.cell_size, self.wall_height);
        if let Some(s) = &self.skill_stall {
            label.push_str(&format!(", a choice ends on under {} m in {} steps", s.min_progress_m, s.window));
        }
        label
    }

    /// Checks the geometry and the stall rule and parses the grid; the error names the field
    /// (`cell_size`, `layout.grid[2]`, `skill_stall.window`).
    pub fn validate(&self) -> Result<(), MazeError> {
        if let Some(s) = &self.skill_stall {
            s.check()?;
        }
        self.grid().map(|_| ())
    }

    /// The parsed grid in world coordinates.
    pub fn grid(&self) -> Result<Maze, MazeError> {
        for (field, v, [lo, hi]) in
            [("cell_size", self.cell_size, CELL_SIZE_RANGE), ("wall_height", self.wall_height, WALL_HEIGHT_RANGE)]
        {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(MazeError::new(field, format!("{v} is outside {lo}..={hi} m")));
            }
        }
        let maze = match &self.layout {
            MazeLayout::Maze1 => Maze::parse(MAZE1, self.cell_size),
            MazeLayout::Maze2 => Maze::parse(MAZE1, self.cell_size).map(|m| m.reflected()),
            MazeLayout::Grid(rows) => Maze::parse_rows(rows.iter().map(String::as_str), self.cell_size)
                .map_err(|e| MazeError::new(format!("layout.grid{}", e.field), e.reason)),
        }?;
        Ok(maze)
    }
}

/// A maze that cannot be built; `field` is relative to the maze (`cell_size`, `layout.grid[1]`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct MazeError {
    pub field: String,
    pub reason: String,
}

impl MazeError {
    fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        MazeError { field: field.into(), reason: reason.into() }
    }
}

/// One grid cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    Free,
    Wall,
    Goal,
}

/// A parsed maze in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Maze {
    /// `cells[i][j]`: row i (along +y), column j (along +x).
    pub cells: Vec<Vec<Cell>>,
    pub start: (usize, usize),
    pub goal: (usize, usize),
    pub scaling: f64,
}

impl Maze {
    /// Parses newline-separated rows ([`Maze::parse_rows`]).
    pub fn parse(text: &str, scaling: f64) -> Result<Maze, MazeError> {
        Self::parse_rows(text.lines().filter(|l| !l.trim().is_empty()), scaling)
            .map_err(|e| MazeError::new(format!("row{}", e.field), e.reason))
    }

    /// Parses rows of whitespace-separated cells: exactly one `r` and one `g`, every row as
    /// long as the first, the goal reachable from the start. An error's field is the row
    /// index in brackets (`[2]`), or empty for the grid as a whole.
    pub fn parse_rows<'a>(rows: impl IntoIterator<Item = &'a str>, scaling: f64) -> Result<Maze, MazeError> {
        if !(scaling.is_finite() && scaling > 0.0) {
            return Err(MazeError::new("", format!("cell size {scaling}: must be positive")));
        }
        let (mut start, mut goal) = (None, None);
        let mut cells: Vec<Vec<Cell>> = Vec::new();
        for (i, line) in rows.into_iter().enumerate() {
            let at = format!("[{i}]");
            if i >= MAX_GRID_SIDE {
                return Err(MazeError::new(at, format!("the grid has more than {MAX_GRID_SIDE} rows")));
            }
            let mut row = Vec::new();
            for (j, tok) in line.split_whitespace().enumerate() {
                let cell = match tok {
                    "1" => Cell::Wall,
                    "0" => Cell::Free,
                    "r" if start.replace((i, j)).is_some() => {
                        return Err(MazeError::new(at, "a second start cell `r` (exactly one is allowed)"));
                    }
                    "r" => Cell::Free,
                    "g" if goal.replace((i, j)).is_some() => {
                        return Err(MazeError::new(at, "a second goal cell `g` (exactly one is allowed)"));
                    }
                    "g" => Cell::Goal,
                    other => {
                        return Err(MazeError::new(
                            at,
                            format!("column {j}: unknown cell {other:?} (use 1, 0, r or g)"),
                        ));
                    }
                };
                row.push(cell);
            }
            if row.len() > MAX_GRID_SIDE {
                return Err(MazeError::new(at, format!("{} cells (at most {MAX_GRID_SIDE})", row.len())));
            }
            if let Some(first) = cells.first().map(Vec::len)
                && first != row.len()
            {
                return Err(MazeError::new(at, format!("has {} cells, row 0 has {first}", row.len())));
            }
            cells.push(row);
        }
        let start = start.ok_or_else(|| MazeError::new("", "no start cell `r`"))?;
        let goal = goal.ok_or_else(|| MazeError::new("", "no goal cell `g`"))?;
        let maze = Maze { cells, start, goal, scaling };
        if maze.shortest_path().is_none() {
            return Err(MazeError::new("", "the goal cannot be reached from the start"));
        }
        Ok(maze)
    }

    /// The maze with its rows reversed (start and goal swap ends).
    pub fn reflected(&self) -> Maze {
        let n = self.cells.len();
        let mut cells = self.cells.clone();
        cells.reverse();
        Maze {
            cells,
            start: (n - 1 - self.start.0, self.start.1),
            goal: (n - 1 - self.goal.0, self.goal.1),
            scaling: self.scaling,
        }
    }

    pub fn rows(&self) -> usize {
        self.cells.len()
    }

    pub fn cols(&self) -> usize {
        self.cells.first().map_or(0, Vec::len)
    }

    /// World (x, y) of a cell's centre.
    pub fn cell_center(&self, (i, j): (usize, usize)) -> [f64; 2] {
        let s = self.scaling;
        [(j as f64 - self.start.1 as f64) * s, (i as f64 - self.start.0 as f64) * s]
    }

    /// The cell containing world point (x, y), if inside the grid.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let s = self.scaling;
        let u = (x / s + self.start.1 as f64 + 0.5).floor();
        let v = (y / s + self.start.0 as f64 + 0.5).floor();
        (u >= 0.0 && v >= 0.0 && (v as usize) < self.rows() && (u as usize) < self.cols())
            .then_some((v as usize, u as usize))
    }

    /// Whether (x, y) lies inside the goal cell's square (edges included).
    pub fn in_goal(&self, x: f64, y: f64) -> bool {
        let [gx, gy] = self.cell_center(self.goal);
        let h = self.scaling / 2.0;
        (x - gx).abs() <= h && (y - gy).abs() <= h
    }

    /// Free (or goal) cells next to `c`, four-connected.
    pub fn neighbours(&self, (i, j): (usize, usize)) -> Vec<(usize, usize)> {
        let mut out = Vec::with_capacity(4);
        for (di, dj) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
            let (a, b) = (i as i64 + di, j as i64 + dj);
            if a >= 0 && b >= 0 && (a as usize) < self.rows() && (b as usize) < self.cols() {
                let c = (a as usize, b as usize);
                if self.cells[c.0][c.1] != Cell::Wall {
                    out.push(c);
                }
            }
        }
        out
    }

    /// Steps (cells) from every cell that can reach the goal, breadth first; `None` for walls
    /// and cut-off cells. Indexed `[i][j]`.
    pub fn distances_to_goal(&self) -> Vec<Vec<Option<u32>>> {
        let mut dist = vec![vec![None; self.cols()]; self.rows()];
        dist[self.goal.0][self.goal.1] = Some(0);
        let mut queue = VecDeque::from([self.goal]);
        while let Some(c) = queue.pop_front() {
            let d = dist[c.0][c.1].expect("queued cells have a distance");
            for n in self.neighbours(c) {
                if dist[n.0][n.1].is_none() {
                    dist[n.0][n.1] = Some(d + 1);
                    queue.push_back(n);
                }
            }
        }
        dist
    }

    /// The cells of a shortest path from the start to the goal, both included (ties broken in
    /// [`Maze::neighbours`]' order), or `None` if the goal cannot be reached.
    pub fn shortest_path(&self) -> Option<Vec<(usize, usize)>> {
        let dist = self.distances_to_goal();
        let mut here = self.start;
        let mut d = dist[here.0][here.1]?;
        let mut path = vec![here];
        while d > 0 {
            here = self.neighbours(here).into_iter().find(|n| dist[n.0][n.1] == Some(d - 1))?;
            d -= 1;
            path.push(here);
        }
        Some(path)
    }
}

/// The skill (0 +x, 1 -x, 2 +y, 3 -y) that points from `from` toward `to`: along the axis of
/// the larger offset.
pub fn skill_toward(from: [f64; 2], to: [f64; 2]) -> usize {
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    match (dx.abs() >= dy.abs(), dx >= 0.0, dy >= 0.0) {
        (true, true, _) => 0,
        (true, false, _) => 1,
        (false, _, true) => 2,
        (false, _, false) => 3,
    }
}

/// The cell oracle: from the ant's cell, the skill toward the centre of the next cell on a
/// shortest path to the goal (toward the goal's centre from the goal cell or outside the grid
/// of reachable cells). It knows the ant's position, which the master does not: it measures
/// whether the skills can carry the ant to the goal when chosen well.
pub fn cell_oracle(maze: &Maze, dist: &[Vec<Option<u32>>], at: [f64; 2]) -> usize {
    let next = maze
        .cell_at(at[0], at[1])
        .and_then(|here| {
            maze.neighbours(here).into_iter().filter_map(|c| dist[c.0][c.1].map(|d| (d, c))).min().map(|(_, c)| c)
        })
        .unwrap_or(maze.goal);
    skill_toward(at, maze.cell_center(next))
}

/// The waypoint oracle's state: the centres of the path's cells (on the corridors' centre
/// lines), and which one the ant is heading for. It picks the skill toward the current
/// waypoint and moves on to the next one as soon as the ant has come within `reach` of it
/// along the leg's axis, so it can decide again mid-way through a skill's h steps: it separates
/// a limit of timing (h too long for the cells) from a limit of the skills.
#[derive(Debug, Clone, PartialEq)]
pub struct WaypointOracle {
    pub waypoints: Vec<[f64; 2]>,
    /// Index into `waypoints` of the one being approached.
    pub next: usize,
    /// Distance (m, along the leg's axis) at which a waypoint counts as reached.
    pub reach: f64,
}

impl WaypointOracle {
    /// Waypoints of `maze`'s shortest path after the start cell; reached at a tenth of a cell.
    pub fn new(maze: &Maze) -> Self {
        let path = maze.shortest_path().unwrap_or_else(|| vec![maze.goal]);
        let waypoints = path.iter().skip(1).map(|&c| maze.cell_center(c)).collect();
        WaypointOracle { waypoints, next: 0, reach: 0.1 * maze.scaling }
    }

    /// Advances past every waypoint the ant at `at` has reached; true if it moved on.
    pub fn advance(&mut self, at: [f64; 2]) -> bool {
        let before = self.next;
        while self.next + 1 < self.waypoints.len() {
            let w = self.waypoints[self.next];
            let from = if self.next == 0 { [0.0, 0.0] } else { self.waypoints[self.next - 1] };
            // The leg's axis: the one along which the path moves from the previous waypoint.
            let along_x = (w[0] - from[0]).abs() >= (w[1] - from[1]).abs();
            let (remaining, sign) = if along_x {
                (w[0] - at[0], (w[0] - from[0]).signum())
            } else {
                (w[1] - at[1], (w[1] - from[1]).signum())
            };
            // Reached when within `reach` of the waypoint, or past it, along the leg's axis.
            if remaining * sign <= self.reach {
                self.next += 1;
            } else {
                break;
            }
        }
        self.next != before
    }

    /// The skill toward the current waypoint.
    pub fn choose(&mut self, at: [f64; 2]) -> usize {
        self.advance(at);
        skill_toward(at, self.waypoints[self.next])
    }
}

/// The waypoint oracle with a rule for turns: where its next skill leaves the axis of the
/// skill the ant is walking with, it first orders the opposite skill, a brake, until the ant
/// moves along its walk at no more than `slow`, and orders the turn only then. The waypoint
/// oracle orders low friction's first turn with the ant still walking at 1 m/s or more, and a
/// skill taking over at speed on that floor often stalls: this oracle measures how much turning
/// from near a stop gives, by a rule a master could learn, since it uses only the four skills
/// and the ant's velocity, which the master observes.
#[derive(Debug, Clone, PartialEq)]
pub struct BrakingOracle {
    pub waypoints: WaypointOracle,
    /// Speed (m/s) along the walk at or under which a turn is ordered.
    pub slow: f64,
    /// The last skill ordered other than a brake.
    walking: Option<usize>,
    braking: bool,
}

impl BrakingOracle {
    /// The speed under which the measurements of the first corner count a turn as slow.
    pub const SLOW: f64 = 0.25;

    pub fn new(maze: &Maze) -> Self {
        BrakingOracle { waypoints: WaypointOracle::new(maze), slow: Self::SLOW, walking: None, braking: false }
    }

    fn speed_along(skill: usize, velocity: [f64; 2]) -> f64 {
        SkillDirection::ALL[skill].along(velocity[0], velocity[1])
    }

    /// The skill for the ant at `at` moving at `velocity`: the waypoint oracle's, or a brake.
    pub fn choose(&mut self, at: [f64; 2], velocity: [f64; 2]) -> usize {
        let next = self.waypoints.choose(at);
        // Skills 0 and 1 are the x axis, 2 and 3 the y axis; `^ 1` is the opposite direction.
        match self.walking {
            Some(walk) if next / 2 != walk / 2 && Self::speed_along(walk, velocity) > self.slow => {
                self.braking = true;
                walk ^ 1
            }
            _ => {
                self.braking = false;
                self.walking = Some(next);
                next
            }
        }
    }

    /// Whether to decide again now: a brake as soon as the ant is slow, a walk when the
    /// waypoint oracle would.
    pub fn decide_again(&mut self, at: [f64; 2], velocity: [f64; 2]) -> bool {
        let moved_on = self.waypoints.advance(at);
        match (self.braking, self.walking) {
            (true, Some(walk)) => Self::speed_along(walk, velocity) <= self.slow,
            _ => moved_on,
        }
    }
}

/// How far along `path` the point `at` is: the index of its cell in the path, if it is on it.
pub fn path_index(maze: &Maze, path: &[(usize, usize)], at: [f64; 2]) -> Option<usize> {
    let c = maze.cell_at(at[0], at[1])?;
    path.iter().position(|&p| p == c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn maze1() -> Maze {
        MazeSpec::default().grid().unwrap()
    }

    #[test]
    fn maze1_path_goes_round_two_corners() {
        let m = maze1();
        assert_eq!(m.shortest_path().unwrap(), vec![(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]);
        assert_eq!(m.cell_center((3, 1)), [0.0, 4.0]);
        let m2 = MazeSpec { layout: MazeLayout::Maze2, ..MazeSpec::default() }.grid().unwrap();
        assert_eq!(m2.cell_center(m2.goal), [0.0, -4.0]);
    }

    #[test]
    fn waypoint_oracle_follows_maze1() {
        let m = maze1();
        let mut o = WaypointOracle::new(&m);
        // Hand-placed positions along the path and the skill each should get.
        let route = [
            ([0.0, 0.0], 0),   // start: +x toward (2, 0)
            ([1.5, 0.1], 0),   // still short of (2, 0) by more than 0.2
            ([1.85, 0.1], 0),  // (2, 0) reached: on to (4, 0), still +x
            ([3.85, -0.2], 2), // corner reached: +y toward (4, 2)
            ([4.3, 1.0], 2),   // drifted in x, still +y
            ([4.1, 3.9], 1),   // second corner (4, 4) reached: -x toward (2, 4)
            ([1.0, 4.2], 1),   // (2, 4) passed: -x toward the goal (0, 4)
        ];
        for (at, skill) in route {
            assert_eq!(o.choose(at), skill, "at {at:?}");
        }
        assert_eq!(o.next, o.waypoints.len() - 1);
    }

    #[test]
    fn the_braking_oracle_turns_only_from_near_a_stop() {
        let m = maze1();
        let mut o = BrakingOracle::new(&m);
        let still = [0.0, 0.0];
        assert_eq!(o.choose([0.0, 0.0], still), 0, "start: the waypoint oracle's +x");
        assert!(!o.decide_again([1.0, 0.0], [2.0, 0.0]), "walking on to the first waypoint");
        assert!(o.decide_again([1.85, 0.0], [2.0, 0.0]), "the first waypoint reached");
        assert_eq!(o.choose([1.85, 0.0], [2.0, 0.0]), 0, "on along the same axis: no brake");
        // At the corner (4, 0), walking +x at 2 m/s: brake with -x, whatever the lateral speed.
        assert!(o.decide_again([3.85, 0.0], [2.0, 0.0]), "the corner's waypoint reached");
        assert_eq!(o.choose([3.85, 0.0], [2.0, 1.0]), 1);
        assert!(!o.decide_again([4.3, 0.0], [0.3, 0.0]), "still faster than 0.25 m/s along +x");
        assert!(o.decide_again([4.4, 0.0], [0.2, 0.0]), "slow: decide again");
        assert_eq!(o.choose([4.4, 0.0], [0.2, 0.0]), 2, "then the turn, +y");
        // Walking back along -x at speed is not walking along +x: no brake is needed.
        let mut back = BrakingOracle::new(&m);
        assert_eq!(back.choose([0.0, 0.0], still), 0);
        assert_eq!(back.choose([3.85, 0.0], [-1.0, 0.0]), 2);
        // The second corner (4, 4), walking +y: brake with -y, then -x.
        assert!(!o.decide_again([4.0, 1.0], [0.0, 1.5]), "walking up the second corridor");
        assert_eq!(o.choose([4.0, 3.9], [0.0, 1.5]), 3);
        assert_eq!(o.choose([4.0, 4.2], [0.1, 0.1]), 1);
    }

    #[test]
    fn cell_oracle_looks_one_cell_ahead() {
        let m = maze1();
        let d = m.distances_to_goal();
        assert_eq!(cell_oracle(&m, &d, [0.0, 0.0]), 0);
        assert_eq!(cell_oracle(&m, &d, [4.5, 0.0]), 2, "in the corner cell: toward (4, 2)");
        assert_eq!(cell_oracle(&m, &d, [4.0, 4.0]), 1);
    }

    #[test]
    fn a_stall_is_too_little_progress_over_the_last_window() {
        let stall = SkillStall { window: 3, min_progress_m: 0.5 };
        // Whether the watch, begun at the first position, calls each later step a stall.
        let verdicts = |direction: SkillDirection, path: &[f64]| {
            let mut watch = StallWatch::new(stall);
            let xy = |a: f64| match direction {
                SkillDirection::PlusX => [a, 7.0],
                SkillDirection::MinusX => [-a, 7.0],
                SkillDirection::PlusY => [7.0, a],
                SkillDirection::MinusY => [7.0, -a],
            };
            watch.begin(direction, xy(path[0]));
            path[1..].iter().map(|&a| watch.stalled_after(xy(a))).collect::<Vec<_>>()
        };
        for direction in SkillDirection::ALL {
            // Under `window` steps in, a choice never stalls, however still the ant.
            assert_eq!(verdicts(direction, &[0.0, 0.0, 0.0]), [false, false]);
            assert_eq!(verdicts(direction, &[0.0, 0.1, 0.2, 0.3]), [false, false, true]);
            assert_eq!(verdicts(direction, &[0.0, 0.2, 0.4, 0.6, 0.8]), [false; 4]);
            // Only the last `window` steps count: a fast start does not carry a stuck end.
            assert_eq!(verdicts(direction, &[0.0, 2.0, 4.0, 4.1, 4.2, 4.3]), [false, false, false, false, true]);
            // Going backwards is no progress.
            assert_eq!(verdicts(direction, &[0.0, -1.0, -2.0, -3.0]), [false, false, true]);
        }
        // A new choice forgets the last one's positions.
        let mut watch = StallWatch::new(stall);
        watch.begin(SkillDirection::PlusX, [0.0, 0.0]);
        assert!(!watch.stalled_after([0.0, 0.0]) && !watch.stalled_after([0.0, 0.0]));
        watch.begin(SkillDirection::PlusY, [0.0, 0.0]);
        assert!(!watch.stalled_after([0.0, 1.0]) && !watch.stalled_after([0.0, 2.0]));
        assert!(!watch.stalled_after([0.0, 3.0]));
        for (bad, field) in [
            (SkillStall { window: 0, min_progress_m: 0.5 }, "skill_stall.window"),
            (SkillStall { window: 3, min_progress_m: 0.0 }, "skill_stall.min_progress_m"),
            (SkillStall { window: 3, min_progress_m: f64::NAN }, "skill_stall.min_progress_m"),
        ] {
            let maze = MazeSpec { skill_stall: Some(bad), ..MazeSpec::default() };
            assert_eq!(maze.validate().unwrap_err().field, field);
        }
        let maze = MazeSpec { skill_stall: Some(stall), ..MazeSpec::default() };
        assert_eq!(maze.label(), "maze1, 2 m cells, 1 m walls, a choice ends on under 0.5 m in 3 steps");
        assert_eq!(MazeSpec::default().label(), "maze1, 2 m cells, 1 m walls");
    }

    #[test]
    fn bad_grids_name_the_row() {
        let grid = |rows: &[&str]| MazeSpec {
            layout: MazeLayout::Grid(rows.iter().map(|s| s.to_string()).collect()),
            ..MazeSpec::default()
        };
        let cases: [(&[&str], &str); 5] = [
            (&["1 1 1", "1 0 g", "1 1 1"], "no start"),
            (&["r 0 g", "0 0 g"], "second goal"),
            (&["r 0 g", "0 0"], "row 0 has 3"),
            (&["r 1 g"], "cannot be reached"),
            (&["r x g"], "unknown cell"),
        ];
        for (rows, want) in cases {
            let e = grid(rows).validate().unwrap_err();
            assert!(e.field.starts_with("layout.grid"), "{e}");
            assert!(e.reason.contains(want), "{rows:?}: {e}");
        }
        assert_eq!(grid(&["r 0 g", "0 0"]).validate().unwrap_err().field, "layout.grid[1]");
        let zero = MazeSpec { cell_size: 0.0, ..MazeSpec::default() };
        assert_eq!(zero.validate().unwrap_err().field, "cell_size");
        let tall = MazeSpec { wall_height: f64::NAN, ..MazeSpec::default() };
        assert_eq!(tall.validate().unwrap_err().field, "wall_height");
    }

    #[test]
    fn layouts_serialise_plainly() {
        let s: MazeSpec = serde_json::from_str(r#"{"layout": {"grid": ["r 0 g"]}, "cell_size": 3}"#).unwrap();
        assert_eq!(s.layout, MazeLayout::Grid(vec!["r 0 g".into()]));
        assert_eq!(s.wall_height, 1.0);
        let d: MazeSpec = serde_json::from_str(r#"{"layout": "maze2"}"#).unwrap();
        assert_eq!(d.layout, MazeLayout::Maze2);
        assert!(serde_json::from_str::<MazeSpec>(r#"{"cells": 3}"#).is_err());
    }
}
