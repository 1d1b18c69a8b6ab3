//! Maze geometry shared by maze2d (point mass) and antmaze: the D4RL grids, cell ↔ world
//! maps, and the arena MJCF generated from the grid.
//!
//! The three layouts are the same wall grids in both families (D4RL's `U_MAZE`,
//! `BIG_MAZE_TEST`/`MEDIUM_MAZE`, `HARDEST_MAZE_TEST`/`LARGE_MAZE`); the families differ in
//! scale, frame and goal cell:
//! - maze2d: qpos = (row, col) frame offset by the particle body at (1.2, 1.2); wall (r, c) is a
//!   box at world (r + 1, c + 1) with half-size 0.5, so cell (r, c) is centred at qpos
//!   (r − 0.2, c − 0.2) (D4RL's 0.2 offset, kept as is).
//! - antmaze: cells are 4 m; world (x, y) = (col·4 − 4, row·4 − 4), so the start cell (1, 1)
//!   is the origin; walls 2 m high.

use rand::Rng;
use rand::rngs::SmallRng;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MazeLayout {
    UMaze,
    Medium,
    Large,
}

const UMAZE: &[&str] = &["#####", "#OOO#", "###O#", "#OOO#", "#####"];
const MEDIUM: &[&str] = &[
    "########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#", "#OOO#OO#", "########",
];
const LARGE: &[&str] = &[
    "############",
    "#OOOO#OOOOO#",
    "#O##O#O#O#O#",
    "#OOOOOO#OOO#",
    "#O####O###O#",
    "#OO#O#OOOOO#",
    "##O#O#O#O###",
    "#OO#OOO#OOO#",
    "############",
];

impl MazeLayout {
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "umaze" => Some(MazeLayout::UMaze),
            "medium" => Some(MazeLayout::Medium),
            "large" => Some(MazeLayout::Large),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            MazeLayout::UMaze => "umaze",
            MazeLayout::Medium => "medium",
            MazeLayout::Large => "large",
        }
    }

    pub fn grid(self) -> MazeGrid {
        let rows = match self {
            MazeLayout::UMaze => UMAZE,
            MazeLayout::Medium => MEDIUM,
            MazeLayout::Large => LARGE,
        };
        MazeGrid::parse(rows)
    }

    /// maze2d's fixed evaluation target cell (D4RL's `G`), in (row, col).
    pub fn maze2d_goal_cell(self) -> (usize, usize) {
        match self {
            MazeLayout::UMaze => (1, 1),
            MazeLayout::Medium => (6, 6),
            MazeLayout::Large => (7, 9),
        }
    }

    /// antmaze's evaluation goal cell (D4RL's `*_TEST` maps), in (row, col).
    pub fn antmaze_goal_cell(self) -> (usize, usize) {
        match self {
            MazeLayout::UMaze => (3, 1),
            MazeLayout::Medium => (6, 6),
            MazeLayout::Large => (7, 9),
        }
    }
}

/// A wall grid: `walls[r * cols + c]` is true for a wall.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MazeGrid {
    pub rows: usize,
    pub cols: usize,
    walls: Vec<bool>,
}

impl MazeGrid {
    /// Parses rows of `#` (wall) and `O` (free).
    pub fn parse(rows: &[&str]) -> Self {
        let cols = rows[0].len();
        let walls = rows
            .iter()
            .flat_map(|r| {
                assert_eq!(r.len(), cols, "maze rows must have equal length");
                r.chars().map(|c| c == '#')
            })
            .collect();
        Self {
            rows: rows.len(),
            cols,
            walls,
        }
    }

    pub fn is_wall(&self, row: usize, col: usize) -> bool {
        self.walls[row * self.cols + col]
    }

    /// Free cells in row-major order (D4RL sorts its reset locations the same way).
    pub fn free_cells(&self) -> Vec<(usize, usize)> {
        (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| (r, c)))
            .filter(|&(r, c)| !self.is_wall(r, c))
            .collect()
    }

    pub fn wall_cells(&self) -> Vec<(usize, usize)> {
        (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| (r, c)))
            .filter(|&(r, c)| self.is_wall(r, c))
            .collect()
    }
}

/// Frame of a maze family: how a cell maps to the xy the env reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MazeFrame {
    /// Cell size in world units.
    pub scale: f64,
    /// xy of cell (0, 0)'s centre.
    pub origin: [f64; 2],
    /// Whether x follows rows (maze2d: qpos = (row, col)) or columns (antmaze: x = col).
    pub x_is_row: bool,
}

impl MazeFrame {
    pub const MAZE2D: MazeFrame = MazeFrame {
        scale: 1.0,
        origin: [-0.2, -0.2],
        x_is_row: true,
    };
    pub const ANTMAZE: MazeFrame = MazeFrame {
        scale: 4.0,
        origin: [-4.0, -4.0],
        x_is_row: false,
    };

    pub fn cell_center(&self, (row, col): (usize, usize)) -> [f64; 2] {
        let (a, b) = if self.x_is_row {
            (row, col)
        } else {
            (col, row)
        };
        [
            self.origin[0] + a as f64 * self.scale,
            self.origin[1] + b as f64 * self.scale,
        ]
    }

    /// The cell containing xy (may be out of the grid: then `None`).
    pub fn cell_of(&self, grid: &MazeGrid, xy: [f64; 2]) -> Option<(usize, usize)> {
        let a = ((xy[0] - self.origin[0]) / self.scale + 0.5).floor();
        let b = ((xy[1] - self.origin[1]) / self.scale + 0.5).floor();
        let (row, col) = if self.x_is_row { (a, b) } else { (b, a) };
        if row < 0.0 || col < 0.0 || row as usize >= grid.rows || col as usize >= grid.cols {
            return None;
        }
        Some((row as usize, col as usize))
    }
}

/// maze2d's MJCF, as D4RL's `point_maze` builds it: Euler at 0.01 s, zero gravity, a
/// frictionless (condim 1) sphere of radius 0.1 on two slide joints (damping 1), motors with
/// gear 100 and ctrl in [−1, 1], one box per wall cell in row-major order.
pub fn maze2d_xml(grid: &MazeGrid) -> String {
    let mut walls = String::new();
    for (r, c) in grid.wall_cells() {
        walls.push_str(&format!(
            "    <geom conaffinity=\"1\" type=\"box\" name=\"wall_{r}_{c}\" rgba=\".7 .5 .3 1\" pos=\"{}.0 {}.0 0\" size=\"0.5 0.5 0.2\"/>\n",
            r + 1,
            c + 1
        ));
    }
    format!(
        r#"<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0" rgba="0.2 0.3 0.4 1"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" rgba="0.0 0.0 1.0 0.0" contype="1"/>
      <site name="particle_site" pos="0.0 0.0 0" size="0.2" rgba="0.3 0.6 0.3 1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
    <site name="target_site" pos="0.0 0.0 0" size="0.2" rgba=".6 .3 .3 1"/>
{walls}  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"#
    )
}

/// antmaze's MJCF: D4RL's ant model with one 4 × 4 × 2 m box per wall cell appended to the
/// worldbody, as D4RL's `MazeEnv` does (size scaling 4, maze height 0.5).
pub fn antmaze_xml(ant_xml: &str, grid: &MazeGrid) -> Option<String> {
    ant_arena_xml(ant_xml, grid, MazeFrame::ANTMAZE, 1.0)
}

/// The ant model with one box per wall cell of `grid` in `frame` (cells `frame.scale` wide),
/// `2 · half_height` tall, appended to the worldbody. D4RL's antmaze is scale 4 and half-height
/// 1; HIRO's Ant Maze (`hiro_antmaze.rs`) is scale 8.
pub fn ant_arena_xml(
    ant_xml: &str,
    grid: &MazeGrid,
    frame: MazeFrame,
    half_height: f64,
) -> Option<String> {
    let close = ant_xml.rfind("</worldbody>")?;
    let mut blocks = String::new();
    let half = frame.scale / 2.0;
    for (r, c) in grid.wall_cells() {
        let [x, y] = frame.cell_center((r, c));
        blocks.push_str(&format!(
            "    <geom name=\"block_{r}_{c}\" pos=\"{x:.6} {y:.6} {half_height:.6}\" size=\"{half:.6} {half:.6} {half_height:.6}\" type=\"box\" contype=\"1\" conaffinity=\"1\" rgba=\"0.7 0.5 0.3 1.0\"/>\n"
        ));
    }
    let mut xml = String::with_capacity(ant_xml.len() + blocks.len());
    xml.push_str(&ant_xml[..close]);
    xml.push_str(&blocks);
    xml.push_str(&ant_xml[close..]);
    Some(xml)
}

/// Uniform in [lo, hi), but returns lo when the interval is empty.
pub(crate) fn uniform(rng: &mut SmallRng, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

/// Shortest 4-connected path of free cells from `from` to `to` (both included), by BFS.
pub fn bfs_path(
    grid: &MazeGrid,
    from: (usize, usize),
    to: (usize, usize),
) -> Option<Vec<(usize, usize)>> {
    if grid.is_wall(from.0, from.1) || grid.is_wall(to.0, to.1) {
        return None;
    }
    let idx = |(r, c): (usize, usize)| r * grid.cols + c;
    let mut prev = vec![usize::MAX; grid.rows * grid.cols];
    let mut queue = std::collections::VecDeque::from([from]);
    prev[idx(from)] = idx(from);
    while let Some((r, c)) = queue.pop_front() {
        if (r, c) == to {
            let mut path = vec![to];
            let mut at = idx(to);
            while at != idx(from) {
                at = prev[at];
                path.push((at / grid.cols, at % grid.cols));
            }
            path.reverse();
            return Some(path);
        }
        let neighbours = [
            (r.wrapping_sub(1), c),
            (r + 1, c),
            (r, c.wrapping_sub(1)),
            (r, c + 1),
        ];
        for (nr, nc) in neighbours {
            if nr < grid.rows
                && nc < grid.cols
                && !grid.is_wall(nr, nc)
                && prev[idx((nr, nc))] == usize::MAX
            {
                prev[idx((nr, nc))] = idx((r, c));
                queue.push_back((nr, nc));
            }
        }
    }
    None
}

/// A scripted point-mass driver: follow BFS cell centres to the goal with D4RL's PD law
/// a = clip(10·(waypoint − pos) − 1·vel, −1, 1).
pub struct WaypointPd {
    pub grid: MazeGrid,
    pub frame: MazeFrame,
    pub kp: f64,
    pub kd: f64,
}

impl WaypointPd {
    pub fn new(grid: MazeGrid, frame: MazeFrame) -> Self {
        Self {
            grid,
            frame,
            kp: 10.0,
            kd: 1.0,
        }
    }

    /// The next point to steer to from `pos` towards `goal`.
    pub fn waypoint(&self, pos: [f64; 2], goal: [f64; 2]) -> [f64; 2] {
        let (Some(here), Some(there)) = (
            self.frame.cell_of(&self.grid, pos),
            self.frame.cell_of(&self.grid, goal),
        ) else {
            return goal;
        };
        match bfs_path(&self.grid, here, there) {
            Some(path) if path.len() > 1 => self.frame.cell_center(path[1]),
            _ => goal,
        }
    }

    pub fn action(&self, pos: [f64; 2], vel: [f64; 2], goal: [f64; 2]) -> [f32; 2] {
        let wp = self.waypoint(pos, goal);
        let mut a = [0.0f32; 2];
        for i in 0..2 {
            a[i] = (self.kp * (wp[i] - pos[i]) - self.kd * vel[i]).clamp(-1.0, 1.0) as f32;
        }
        a
    }
}

/// D4RL's antmaze waypoints for a goal-reaching ant: the centre of the next cell on the BFS
/// path from the ant's cell to the goal cell plus U(0, 1) per axis (drawn once per cell, as
/// D4RL's controller keeps the waypoints it planned), and in the goal cell the goal itself.
pub struct MazeWaypoints<'a> {
    grid: &'a MazeGrid,
    frame: MazeFrame,
    goal_cell: (usize, usize),
    goal: [f64; 2],
    jitter: std::collections::HashMap<(usize, usize), [f64; 2]>,
}

impl<'a> MazeWaypoints<'a> {
    pub fn new(grid: &'a MazeGrid, frame: MazeFrame, goal: [f64; 2]) -> Self {
        let goal_cell = frame.cell_of(grid, goal).unwrap_or((1, 1));
        Self {
            grid,
            frame,
            goal_cell,
            goal,
            jitter: Default::default(),
        }
    }

    /// Where to steer from `xy` (`fallback`: the cell to plan from when xy is off the grid).
    pub fn next(&mut self, xy: [f64; 2], fallback: (usize, usize), rng: &mut SmallRng) -> [f64; 2] {
        let here = self.frame.cell_of(self.grid, xy).unwrap_or(fallback);
        let path =
            bfs_path(self.grid, here, self.goal_cell).unwrap_or_else(|| vec![self.goal_cell]);
        if path.len() < 2 {
            return self.goal;
        }
        let next = path[1];
        let c = self.frame.cell_center(next);
        let j = *self
            .jitter
            .entry(next)
            .or_insert_with(|| [rng.random::<f64>(), rng.random::<f64>()]);
        [c[0] + j[0], c[1] + j[1]]
    }
}
