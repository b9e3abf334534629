//! Terrain from the maps' 32x32 pathing grids: a smoothed fine clearance field for collisions (staircase
//! walls become diagonals, so diagonal chokes such as corridor's are passable) and all-pairs shortest paths
//! between grid cells for routing around walls.

use glam::Vec2;

/// Fine sub-cells per grid cell.
const RES: usize = 4;
/// Clearance is only needed up to the largest radius plus a margin.
const MAX_CLEAR: f32 = 2.0;

pub struct Grid {
    pub w: usize,
    pub h: usize,
    /// Coarse walkability, `[y * w + x]`, y up.
    pub walk: Vec<bool>,
    /// Fine clearance (distance to the nearest wall, capped), `[(fy * w * RES) + fx]`.
    clear: Vec<f32>,
    /// `dist[target * n + cell]`: path cost (orthogonal 2, diagonal 3) from cell to target; u16::MAX unreachable.
    dist: Vec<u16>,
}

impl Grid {
    pub fn new(w: usize, h: usize, walk: Vec<bool>) -> Grid {
        let fw = w * RES;
        let fh = h * RES;
        let coarse = |x: i64, y: i64| -> bool {
            x >= 0
                && y >= 0
                && (x as usize) < w
                && (y as usize) < h
                && walk[y as usize * w + x as usize]
        };
        // Fine walkability: coarse cells, plus the half of a blocked cell facing a corner formed by two
        // perpendicular walkable neighbours (smooths staircases into diagonals).
        let mut fine = vec![false; fw * fh];
        for fy in 0..fh {
            for fx in 0..fw {
                let px = (fx as f32 + 0.5) / RES as f32;
                let py = (fy as f32 + 0.5) / RES as f32;
                let cx = px.floor() as i64;
                let cy = py.floor() as i64;
                let mut ok = coarse(cx, cy);
                if !ok {
                    let u = px - cx as f32;
                    let v = py - cy as f32;
                    for (sx, sy) in [(1i64, 1i64), (1, -1), (-1, 1), (-1, -1)] {
                        if coarse(cx + sx, cy) && coarse(cx, cy + sy) {
                            let inside = match (sx > 0, sy > 0) {
                                (true, true) => u + v > 1.0,
                                (true, false) => u > v,
                                (false, true) => v > u,
                                (false, false) => u + v < 1.0,
                            };
                            if inside {
                                ok = true;
                            }
                        }
                    }
                }
                fine[fy * fw + fx] = ok;
            }
        }
        let win = (MAX_CLEAR * RES as f32).ceil() as i64 + 1;
        let mut clear = vec![-0.25f32; fw * fh];
        let cell = 1.0 / RES as f32;
        for fy in 0..fh as i64 {
            for fx in 0..fw as i64 {
                if !fine[fy as usize * fw + fx as usize] {
                    continue;
                }
                let mut best = MAX_CLEAR * MAX_CLEAR;
                for dy in -win..=win {
                    for dx in -win..=win {
                        let (x, y) = (fx + dx, fy + dy);
                        let blocked = x < 0
                            || y < 0
                            || x >= fw as i64
                            || y >= fh as i64
                            || !fine[y as usize * fw + x as usize];
                        if blocked {
                            let d2 = ((dx * dx + dy * dy) as f32) * cell * cell;
                            if d2 < best {
                                best = d2;
                            }
                        }
                    }
                }
                clear[fy as usize * fw + fx as usize] = (best.sqrt() - 0.5 * cell).min(MAX_CLEAR);
            }
        }
        let n = w * h;
        let mut dist = vec![u16::MAX; n * n];
        let mut queue: std::collections::BinaryHeap<std::cmp::Reverse<(u16, u32)>> =
            Default::default();
        for t in 0..n {
            if !walk[t] {
                continue;
            }
            let d = &mut dist[t * n..(t + 1) * n];
            d[t] = 0;
            queue.push(std::cmp::Reverse((0, t as u32)));
            while let Some(std::cmp::Reverse((c, i))) = queue.pop() {
                let i = i as usize;
                if c > d[i] {
                    continue;
                }
                let (x, y) = ((i % w) as i64, (i / w) as i64);
                for dy in -1..=1i64 {
                    for dx in -1..=1i64 {
                        if (dx, dy) == (0, 0) || !coarse(x + dx, y + dy) {
                            continue;
                        }
                        let j = (y + dy) as usize * w + (x + dx) as usize;
                        let nc = c + if dx != 0 && dy != 0 { 3 } else { 2 };
                        if nc < d[j] {
                            d[j] = nc;
                            queue.push(std::cmp::Reverse((nc, j as u32)));
                        }
                    }
                }
            }
        }
        Grid {
            w,
            h,
            walk,
            clear,
            dist,
        }
    }

    pub fn walkable_cell(&self, x: i64, y: i64) -> bool {
        x >= 0
            && y >= 0
            && (x as usize) < self.w
            && (y as usize) < self.h
            && self.walk[y as usize * self.w + x as usize]
    }

    /// Coarse walkability of the cell containing `p` (SMAC's pathing-grid test).
    pub fn walkable(&self, p: Vec2) -> bool {
        self.walkable_cell(p.x.floor() as i64, p.y.floor() as i64)
    }

    fn fine_at(&self, fx: i64, fy: i64) -> f32 {
        let fw = (self.w * RES) as i64;
        let fh = (self.h * RES) as i64;
        if fx < 0 || fy < 0 || fx >= fw || fy >= fh {
            return -0.25;
        }
        self.clear[(fy * fw + fx) as usize]
    }

    /// Distance from `p` to the nearest wall (bilinear in the fine field; negative inside walls).
    pub fn clearance(&self, p: Vec2) -> f32 {
        let gx = p.x * RES as f32 - 0.5;
        let gy = p.y * RES as f32 - 0.5;
        let x0 = gx.floor();
        let y0 = gy.floor();
        let (tx, ty) = (gx - x0, gy - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let a = self.fine_at(x0, y0);
        let b = self.fine_at(x0 + 1, y0);
        let c = self.fine_at(x0, y0 + 1);
        let d = self.fine_at(x0 + 1, y0 + 1);
        (a * (1.0 - tx) + b * tx) * (1.0 - ty) + (c * (1.0 - tx) + d * tx) * ty
    }

    fn gradient(&self, p: Vec2) -> Vec2 {
        let h = 0.2;
        Vec2::new(
            self.clearance(p + Vec2::X * h) - self.clearance(p - Vec2::X * h),
            self.clearance(p + Vec2::Y * h) - self.clearance(p - Vec2::Y * h),
        )
    }

    /// Pushes a circle of radius `r` at `p` out of walls; `None` if it cannot be placed near `p`.
    pub fn resolve(&self, mut p: Vec2, r: f32) -> Option<Vec2> {
        for _ in 0..4 {
            let c = self.clearance(p);
            if c >= r - 1e-3 {
                return Some(p);
            }
            let g = self.gradient(p);
            if g.length_squared() < 1e-10 {
                return None;
            }
            p += g.normalize() * (r - c + 0.005);
        }
        (self.clearance(p) >= r - 0.02).then_some(p)
    }

    /// Whether a circle of radius `r` can slide straight from `a` to `b`.
    pub fn line_clear(&self, a: Vec2, b: Vec2, r: f32) -> bool {
        let d = b - a;
        let len = d.length();
        let steps = (len / 0.25).ceil().max(1.0) as usize;
        (1..=steps).all(|i| self.clearance(a + d * (i as f32 / steps as f32)) >= r * 0.8)
    }

    fn cell_of(&self, p: Vec2) -> Option<usize> {
        let (x, y) = (p.x.floor() as i64, p.y.floor() as i64);
        self.walkable_cell(x, y)
            .then(|| y as usize * self.w + x as usize)
    }

    /// The point a unit of radius `r` at `from` should head for to reach `to` around walls.
    pub fn waypoint(&self, from: Vec2, to: Vec2, r: f32) -> Vec2 {
        if self.line_clear(from, to, r) {
            return to;
        }
        let (Some(mut c), Some(t)) = (self.cell_of(from), self.cell_of(to)) else {
            return to;
        };
        let n = self.w * self.h;
        let d = &self.dist[t * n..(t + 1) * n];
        if d[c] == u16::MAX {
            return to;
        }
        // Follow the descent a few cells and aim at the farthest one in straight line (string pulling).
        let mut best = None;
        let mut first = None;
        for _ in 0..8 {
            if c == t {
                break;
            }
            let (x, y) = ((c % self.w) as i64, (c / self.w) as i64);
            let mut next = c;
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    if self.walkable_cell(x + dx, y + dy) {
                        let j = (y + dy) as usize * self.w + (x + dx) as usize;
                        if d[j] < d[next] {
                            next = j;
                        }
                    }
                }
            }
            if next == c {
                break;
            }
            c = next;
            let centre = Vec2::new((c % self.w) as f32 + 0.5, (c / self.w) as f32 + 0.5);
            first.get_or_insert(centre);
            if self.line_clear(from, centre, r) {
                best = Some(centre);
            } else if best.is_some() {
                break;
            }
        }
        best.or(first).unwrap_or(to)
    }
}
