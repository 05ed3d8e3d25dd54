//! A route through the forest at flight height: the way a pilot who sees the gaps between the
//! trees would thread through them. Privileged (it reads the world's obstacles), used by the expert
//! only to choose which gap to steer for; the steering itself stays visual (yaw toward a gap,
//! keep the truck centred when the way to it is open).
//!
//! The map is a grid over the task area: cells within an obstacle's radius (at flight height)
//! plus the vehicle's radius and a small margin are blocked; a wider soft zone around each obstacle
//! costs extra, so routes prefer wide gaps but can use tight ones. Routes come from A* (8-connected,
//! octile heuristic).

use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::perception::obstacle_radius_at;
use crate::world::{HitKind, World};

/// Route map parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RouteConfig {
    /// Grid cell size, m (default 0.5).
    pub cell_m: f64,
    /// Obstacles block cells within their radius plus this, m (vehicle radius + margin; 0.55).
    pub hard_inflate_m: f64,
    /// Cells within radius plus this cost extra, m (default 1.6).
    pub soft_inflate_m: f64,
    /// Extra cost per cell in the soft zone, in cell steps at its inner edge (default 6).
    pub soft_cost: f64,
    /// Vertical band around the flight height over which an obstacle's radius is taken, m
    /// (canopies: up to 1.5 times it above).
    pub band_m: f64,
    /// The expert steers for the route point this far ahead, m (default 5).
    pub lookahead_m: f64,
    /// Re-planning interval, s (default 1).
    pub replan_s: f64,
}

impl Default for RouteConfig {
    fn default() -> Self {
        RouteConfig {
            cell_m: 0.5,
            hard_inflate_m: 0.55,
            soft_inflate_m: 1.6,
            soft_cost: 6.0,
            band_m: 0.6,
            lookahead_m: 5.0,
            replan_s: 1.0,
        }
    }
}

/// Cost grid at one flight height above terrain.
#[derive(Clone, Debug)]
pub struct RouteMap {
    cfg: RouteConfig,
    x0: f64,
    y0: f64,
    n: usize,
    /// Per cell: 255 = blocked, else extra cost units (x 1/16 cell step).
    cost: Vec<u8>,
}

const BLOCKED: u8 = 255;
/// Integer cost of one straight cell step.
const STEP: u32 = 16;
const DIAG: u32 = 23;

impl RouteMap {
    /// Builds the map for flying `agl_m` above the terrain over the world's task area (plus 20 m).
    pub fn build(world: &World, agl_m: f64, cfg: RouteConfig) -> RouteMap {
        let half = world.config.half_extent_m + 20.0;
        let cell = cfg.cell_m.clamp(0.1, 5.0);
        let n = ((2.0 * half) / cell).ceil() as usize;
        let (x0, y0) = (-half, -half);
        let mut cost = vec![0u8; n * n];
        let mut mark = |cx: f64, cy: f64, r: f64| {
            if r <= 0.0 {
                return;
            }
            let r_hard = r + cfg.hard_inflate_m;
            let r_soft = r + cfg.soft_inflate_m;
            let i0 = (((cx - r_soft - x0) / cell).floor().max(0.0)) as usize;
            let i1 =
                (((cx + r_soft - x0) / cell).ceil().max(0.0) as usize).min(n.saturating_sub(1));
            let j0 = (((cy - r_soft - y0) / cell).floor().max(0.0)) as usize;
            let j1 =
                (((cy + r_soft - y0) / cell).ceil().max(0.0) as usize).min(n.saturating_sub(1));
            for i in i0..=i1 {
                for j in j0..=j1 {
                    let px = x0 + (i as f64 + 0.5) * cell;
                    let py = y0 + (j as f64 + 0.5) * cell;
                    let d = (px - cx).hypot(py - cy);
                    let c = &mut cost[i * n + j];
                    if d < r_hard {
                        *c = BLOCKED;
                    } else if d < r_soft && *c != BLOCKED {
                        let f = 1.0 - (d - r_hard) / (r_soft - r_hard).max(1e-6);
                        let extra =
                            (f * cfg.soft_cost * STEP as f64).round().clamp(0.0, 254.0) as u8;
                        *c = (*c).max(extra);
                    }
                }
            }
        };
        for (k, t) in world.trees.iter().enumerate() {
            let u = t.base_height_m + agl_m;
            let r = [u - cfg.band_m, u, u + cfg.band_m, u + 1.5 * cfg.band_m]
                .iter()
                .map(|&h| obstacle_radius_at(world, HitKind::Tree, k, h))
                .fold(0.0, f64::max);
            mark(t.north_m, t.east_m, r);
        }
        for (k, rk) in world.rocks.iter().enumerate() {
            let u = world.ground_height_m(rk.center_ned.x, rk.center_ned.y) + agl_m;
            let r = [u - cfg.band_m, u, u + cfg.band_m]
                .iter()
                .map(|&h| obstacle_radius_at(world, HitKind::Rock, k, h))
                .fold(0.0, f64::max);
            mark(rk.center_ned.x, rk.center_ned.y, r);
        }
        RouteMap {
            cfg,
            x0,
            y0,
            n,
            cost,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &RouteConfig {
        &self.cfg
    }

    fn cell_of(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let i = ((x - self.x0) / self.cfg.cell_m).floor();
        let j = ((y - self.y0) / self.cfg.cell_m).floor();
        if i < 0.0
            || j < 0.0
            || i >= self.n as f64
            || j >= self.n as f64
            || !i.is_finite()
            || !j.is_finite()
        {
            return None;
        }
        Some((i as usize, j as usize))
    }

    fn centre(&self, i: usize, j: usize) -> (f64, f64) {
        (
            self.x0 + (i as f64 + 0.5) * self.cfg.cell_m,
            self.y0 + (j as f64 + 0.5) * self.cfg.cell_m,
        )
    }

    /// Whether the cell containing (north, east) is blocked (outside the map counts as blocked).
    pub fn blocked(&self, north_m: f64, east_m: f64) -> bool {
        self.cell_of(north_m, east_m)
            .is_none_or(|(i, j)| self.cost[i * self.n + j] == BLOCKED)
    }

    /// A* route from `from` to within `goal_radius_m` of `to` (north, east). Blocked cells around
    /// the start (the vehicle may already be inside an obstacle's margin) are passable for the first
    /// couple of metres. Returns cell-centre waypoints from start to goal.
    pub fn plan(
        &self,
        from: (f64, f64),
        to: (f64, f64),
        goal_radius_m: f64,
    ) -> Option<Vec<(f64, f64)>> {
        let (si, sj) = self.cell_of(from.0, from.1)?;
        let (gi, gj) = self.cell_of(to.0, to.1)?;
        let n = self.n;
        let goal_r_cells = (goal_radius_m / self.cfg.cell_m).max(1.0);
        let escape_cells = (2.0 / self.cfg.cell_m) as i64;
        let h = |i: usize, j: usize| -> u32 {
            let di = (i as i64 - gi as i64).unsigned_abs() as u32;
            let dj = (j as i64 - gj as i64).unsigned_abs() as u32;
            let (a, b) = if di > dj { (di, dj) } else { (dj, di) };
            STEP * (a - b) + DIAG * b
        };
        let mut g = vec![u32::MAX; n * n];
        let mut parent = vec![u32::MAX; n * n];
        let mut open = BinaryHeap::new();
        let s = si * n + sj;
        g[s] = 0;
        open.push(Reverse((h(si, sj), s as u32)));
        let mut found = None;
        let mut expanded = 0usize;
        while let Some(Reverse((_, idx))) = open.pop() {
            let idx = idx as usize;
            let (i, j) = (idx / n, idx % n);
            let di = i as f64 - gi as f64;
            let dj = j as f64 - gj as f64;
            if (di * di + dj * dj).sqrt() <= goal_r_cells {
                found = Some(idx);
                break;
            }
            expanded += 1;
            if expanded > 400_000 {
                break;
            }
            let gc = g[idx];
            for (oi, oj, step) in [
                (-1i64, 0i64, STEP),
                (1, 0, STEP),
                (0, -1, STEP),
                (0, 1, STEP),
                (-1, -1, DIAG),
                (-1, 1, DIAG),
                (1, -1, DIAG),
                (1, 1, DIAG),
            ] {
                let ni = i as i64 + oi;
                let nj = j as i64 + oj;
                if ni < 0 || nj < 0 || ni >= n as i64 || nj >= n as i64 {
                    continue;
                }
                let nidx = ni as usize * n + nj as usize;
                let c = self.cost[nidx];
                let near_start = (ni - si as i64).abs() <= escape_cells
                    && (nj - sj as i64).abs() <= escape_cells;
                if c == BLOCKED && !near_start {
                    continue;
                }
                let extra = if c == BLOCKED { 6 * STEP } else { c as u32 };
                let ng = gc + step + extra * step / STEP;
                if ng < g[nidx] {
                    g[nidx] = ng;
                    parent[nidx] = idx as u32;
                    open.push(Reverse((ng + h(ni as usize, nj as usize), nidx as u32)));
                }
            }
        }
        let mut idx = found?;
        let mut path = vec![self.centre(idx / n, idx % n)];
        while idx != s {
            let p = parent[idx];
            if p == u32::MAX {
                return None;
            }
            idx = p as usize;
            path.push(self.centre(idx / n, idx % n));
        }
        path.reverse();
        Some(path)
    }
}

/// The point `lookahead_m` along `path` past the path point nearest to `pos` (north, east).
pub fn lookahead_point(
    path: &[(f64, f64)],
    pos: (f64, f64),
    lookahead_m: f64,
) -> Option<(f64, f64)> {
    if path.is_empty() {
        return None;
    }
    let d2 = |a: (f64, f64)| (a.0 - pos.0).powi(2) + (a.1 - pos.1).powi(2);
    let mut k = 0;
    let mut best = f64::INFINITY;
    for (i, &p) in path.iter().enumerate() {
        let d = d2(p);
        if d < best {
            best = d;
            k = i;
        }
    }
    let mut acc = 0.0;
    for w in path[k..].windows(2) {
        acc += (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1);
        if acc >= lookahead_m {
            return Some(w[1]);
        }
    }
    path.last().copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn empty_map(n: usize, cell: f64) -> RouteMap {
        RouteMap {
            cfg: RouteConfig {
                cell_m: cell,
                ..Default::default()
            },
            x0: 0.0,
            y0: 0.0,
            n,
            cost: vec![0; n * n],
        }
    }

    #[test]
    fn straight_route_on_open_ground() {
        let m = empty_map(100, 0.5);
        let p = m.plan((5.0, 25.0), (45.0, 25.0), 1.0).unwrap();
        assert!(p.iter().all(|q| (q.1 - 25.0).abs() < 0.6));
        let len: f64 = p
            .windows(2)
            .map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1))
            .sum();
        assert!(len > 38.0 && len < 40.5, "{len}");
    }

    #[test]
    fn route_goes_around_a_wall_through_its_gap() {
        let mut m = empty_map(100, 0.5);
        // A wall across north = 25 m with a gap at east 40..42 m.
        for j in 0..100 {
            let east = (j as f64 + 0.5) * 0.5;
            if !(40.0..42.0).contains(&east) {
                for i in 48..52 {
                    m.cost[i * 100 + j] = BLOCKED;
                }
            }
        }
        let p = m.plan((5.0, 10.0), (45.0, 10.0), 1.0).unwrap();
        assert!(p.iter().all(|q| !m.blocked(q.0, q.1)));
        assert!(
            p.iter()
                .any(|q| (q.0 - 25.0).abs() < 1.0 && q.1 > 39.5 && q.1 < 42.5),
            "through the gap"
        );
        let la = lookahead_point(&p, (5.0, 10.0), 5.0).unwrap();
        let d = (la.0 - 5.0).hypot(la.1 - 10.0);
        assert!(d > 3.5 && d < 6.5, "lookahead {d}");
    }

    #[test]
    fn no_route_through_a_closed_wall() {
        let mut m = empty_map(60, 0.5);
        for j in 0..60 {
            for i in 28..32 {
                m.cost[i * 60 + j] = BLOCKED;
            }
        }
        assert!(m.plan((3.0, 15.0), (27.0, 15.0), 1.0).is_none());
    }
}
