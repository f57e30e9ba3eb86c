//! Centre lines of plan regions: the medial axis of a floor area given as triangles (an
//! IFC space's footprint, the union of a storey's corridor spaces), as polylines with the
//! clearance to the region's edge along them and the junctions where three or more meet.
//!
//! The region is rasterised on a square grid, its exact Euclidean distance transform
//! computed (Felzenszwalb & Huttenlocher, "Distance Transforms of Sampled Functions",
//! 2012), and the raster thinned to a one-cell skeleton (Zhang & Suen, "A fast parallel
//! algorithm for thinning digital patterns", CACM 1984). The skeleton becomes a graph —
//! cells joined to their 4-neighbours, and diagonally only where no 4-path joins them —
//! whose chains between end and branch cells are the lines. Spurs that only reach into a
//! corner (shorter than twice the clearance where they branch off, as the corner branches
//! of a rectangle's medial axis) are pruned, shortest first, so a corridor's centre line
//! runs along its middle and stops half its width short of its ends; each line is then
//! simplified (Douglas–Peucker, one cell of tolerance). Plan coordinates are (x, z) metres.

use super::polygon::in_triangle;
use glam::Vec2;
use serde::Serialize;

/// Most raster cells; a larger region is rasterised with coarser cells.
const MAX_CELLS: usize = 4_000_000;
/// Holes in the region up to this area (m²) are filled before thinning: slivers between
/// the triangles of an exported footprint, columns standing in a hall. A centre line
/// would otherwise loop around each.
const MAX_HOLE_M2: f32 = 1.0;

/// A centre line: its points and the distance from each to the region's edge.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CentreLine {
    /// Plan points `(x, z)`, in order; a closed line (a ring corridor) ends where it starts.
    pub points: Vec<Vec2>,
    /// Clearance at each point: the radius of the largest disc about it inside the region (m).
    pub clearance: Vec<f32>,
}

impl CentreLine {
    /// Length in metres.
    pub fn length(&self) -> f32 {
        self.points.windows(2).map(|w| w[0].distance(w[1])).sum()
    }

    /// Whether the line is a loop (its ends coincide).
    pub fn is_closed(&self) -> bool {
        self.points.len() > 2 && self.points[0].distance(self.points[self.points.len() - 1]) < 1e-4
    }
}

/// Where three or more centre lines meet.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Junction {
    /// Plan position `(x, z)`.
    pub at: Vec2,
    /// Radius of the largest disc about it inside the region (m).
    pub clearance: f32,
    /// Number of lines that meet there.
    pub degree: usize,
}

/// The medial axis of a region: its lines and junctions.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Skeleton {
    /// The centre lines.
    pub lines: Vec<CentreLine>,
    /// Their junctions.
    pub junctions: Vec<Junction>,
}

/// The raster of a region: `inside` cells of side `cell` from `origin` (the lower corner).
struct Grid {
    origin: Vec2,
    cell: f32,
    nx: usize,
    nz: usize,
}

impl Grid {
    /// A grid of `cell` metres (coarser if it would need more than `MAX_CELLS`) over the
    /// bounds of `triangles` with two empty cells around; `None` if they have no finite point.
    fn around(triangles: &[[Vec2; 3]], cell: f32) -> Option<Grid> {
        let (lo, hi) = triangles.iter().flatten().filter(|p| p.is_finite()).fold(None, |b: Option<(Vec2, Vec2)>, p| Some(b.map_or((*p, *p), |(lo, hi)| (lo.min(*p), hi.max(*p)))))?;
        let size = hi - lo;
        let cell = cell.max(1e-3).max(((size.x * size.y) / MAX_CELLS as f32).sqrt() * 1.01);
        Some(Grid { origin: lo - Vec2::splat(2.0 * cell), cell, nx: (size.x / cell).ceil() as usize + 4, nz: (size.y / cell).ceil() as usize + 4 })
    }

    /// The cells whose centres lie in one of `triangles`.
    fn raster(&self, triangles: &[[Vec2; 3]]) -> Vec<bool> {
        let mut inside = vec![false; self.nx * self.nz];
        for t in triangles.iter().filter(|t| t.iter().all(|p| p.is_finite())) {
            let (lo, hi) = (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]));
            let to_cell = |v: f32, o: f32, n: usize| (((v - o) / self.cell - 0.5).max(0.0) as usize).min(n - 1);
            let (x0, x1) = (to_cell(lo.x, self.origin.x, self.nx), to_cell(hi.x, self.origin.x, self.nx) + 1);
            let (z0, z1) = (to_cell(lo.y, self.origin.y, self.nz), to_cell(hi.y, self.origin.y, self.nz) + 1);
            for z in z0..=z1.min(self.nz - 1) {
                for x in x0..=x1.min(self.nx - 1) {
                    let i = z * self.nx + x;
                    if !inside[i] && in_triangle(self.centre(i), *t) {
                        inside[i] = true;
                    }
                }
            }
        }
        inside
    }

    fn centre(&self, i: usize) -> Vec2 {
        self.origin + (Vec2::new((i % self.nx) as f32, (i / self.nx) as f32) + 0.5) * self.cell
    }

    /// The 8 neighbours of cell `i` in Zhang–Suen order (N, NE, E, SE, S, SW, W, NW), or
    /// `None` on the border (which the padding keeps empty).
    fn ring(&self, i: usize) -> Option<[usize; 8]> {
        let (x, z) = (i % self.nx, i / self.nx);
        if x == 0 || z == 0 || x + 1 >= self.nx || z + 1 >= self.nz {
            return None;
        }
        let n = self.nx;
        Some([i - n, i - n + 1, i + 1, i + n + 1, i + n, i + n - 1, i - 1, i - n - 1])
    }
}

/// The skeleton of the union of `triangles`, less what `within` (when given) does not
/// also cover, on a grid of `cell` metres (coarser if the region would need more than 4
/// million cells). Empty for an empty region. `within` is where one can stand: a space's
/// footprint less the openings of its floor slab (a gallery's void).
pub fn skeleton(triangles: &[[Vec2; 3]], within: Option<&[[Vec2; 3]]>, cell: f32) -> Skeleton {
    let Some(grid) = Grid::around(triangles, cell) else { return Skeleton::default() };
    let cell = grid.cell;
    let mut inside = grid.raster(triangles);
    if let Some(within) = within {
        for (cell, keep) in inside.iter_mut().zip(grid.raster(within)) {
            *cell &= keep;
        }
    }
    fill_holes(&grid, &mut inside, (MAX_HOLE_M2 / (cell * cell)) as usize);
    let clearance = distance_to_outside(&inside, grid.nx, grid.nz);
    let on = thin(&grid, inside);
    let mut graph = Graph::trace(&grid, &on);
    graph.prune(|i| clearance[i] * cell, cell);
    graph.contract_links(|i| clearance[i] * cell, cell);
    graph.into_skeleton(&grid, |i| clearance[i] * cell)
}

/// The area (m²) of the union of `triangles` that `within` also covers, on a grid of
/// `cell` metres: how much of a space one can stand in.
pub fn covered_area(triangles: &[[Vec2; 3]], within: &[[Vec2; 3]], cell: f32) -> f32 {
    let Some(grid) = Grid::around(triangles, cell) else { return 0.0 };
    let both = grid.raster(triangles).into_iter().zip(grid.raster(within)).filter(|(a, b)| *a && *b).count();
    both as f32 * grid.cell * grid.cell
}

/// Fills every hole of the raster (outside cells not 4-connected to its border) of at
/// most `max_cells` cells.
fn fill_holes(grid: &Grid, inside: &mut [bool], max_cells: usize) {
    let mut seen = vec![false; inside.len()];
    let mut stack = Vec::new();
    for start in 0..inside.len() {
        if inside[start] || seen[start] {
            continue;
        }
        // One 4-connected component of outside cells; whether it reaches the border.
        let (mut cells, mut border) = (Vec::new(), false);
        seen[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            cells.push(i);
            let Some(r) = grid.ring(i) else {
                border = true;
                continue;
            };
            for j in [r[0], r[2], r[4], r[6]] {
                if !inside[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if !border && cells.len() <= max_cells {
            for i in cells {
                inside[i] = true;
            }
        }
    }
}

/// Distance (in cells) from each cell centre to the nearest cell outside the region: the
/// exact Euclidean transform, by rows then columns of the 1-D lower envelope of parabolas.
fn distance_to_outside(inside: &[bool], nx: usize, nz: usize) -> Vec<f32> {
    const FAR: f32 = 1e20;
    let mut d: Vec<f32> = inside.iter().map(|&v| if v { FAR } else { 0.0 }).collect();
    let mut line = Vec::new();
    for z in 0..nz {
        line.clear();
        line.extend_from_slice(&d[z * nx..(z + 1) * nx]);
        envelope(&mut line);
        d[z * nx..(z + 1) * nx].copy_from_slice(&line);
    }
    for x in 0..nx {
        line.clear();
        line.extend((0..nz).map(|z| d[z * nx + x]));
        envelope(&mut line);
        for (z, v) in line.iter().enumerate() {
            d[z * nx + x] = *v;
        }
    }
    d.iter().map(|v| v.sqrt()).collect()
}

/// The 1-D squared distance transform of `f` in place: `min_q (p − q)² + f(q)`, from the
/// lower envelope of the parabolas rooted at each `q` (computed in f64: `f` holds 1e20
/// for "no outside cell seen yet").
fn envelope(f: &mut [f32]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let g: Vec<f64> = f.iter().map(|&v| f64::from(v)).collect();
    let (mut v, mut z) = (vec![0usize; n], vec![0f64; n + 1]);
    let mut k = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    let meet = |q: usize, p: usize| ((g[q] + (q * q) as f64) - (g[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
    for q in 1..n {
        let mut s = meet(q, v[k]);
        while s <= z[k] {
            k -= 1;
            s = meet(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, out) in f.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        *out = ((q as f64 - p as f64).powi(2) + g[p]) as f32;
    }
}

/// Zhang–Suen thinning of the raster to a one-cell-wide skeleton with the region's topology.
fn thin(grid: &Grid, mut on: Vec<bool>) -> Vec<bool> {
    let mut remove = Vec::new();
    loop {
        let mut changed = false;
        for pass in 0..2 {
            remove.clear();
            for i in (0..on.len()).filter(|&i| on[i]) {
                let Some(ring) = grid.ring(i) else { continue };
                let p = ring.map(|j| on[j]);
                let b = p.iter().filter(|v| **v).count();
                let a = (0..8).filter(|&k| !p[k] && p[(k + 1) % 8]).count();
                let (n, e, s, w) = (p[0], p[2], p[4], p[6]);
                let keep = if pass == 0 { e && s && (n || w) } else { n && w && (e || s) };
                if (2..=6).contains(&b) && a == 1 && !keep {
                    remove.push(i);
                }
            }
            changed |= !remove.is_empty();
            for &i in &remove {
                on[i] = false;
            }
        }
        if !changed {
            return on;
        }
    }
}

/// A skeleton as a graph: branch and end cells joined by chains of cells.
struct Graph {
    /// Each edge's cells, from one node's cell to the other's (equal for a loop).
    edges: Vec<Vec<usize>>,
    /// Whether each edge is still in the graph.
    alive: Vec<bool>,
}

impl Graph {
    /// The skeleton's neighbours of cell `i`: 4-neighbours, and diagonal ones that no
    /// skeleton 4-neighbour of both already joins.
    fn neighbours(grid: &Grid, on: &[bool], i: usize) -> Vec<usize> {
        let Some(r) = grid.ring(i) else { return Vec::new() };
        let mut out: Vec<usize> = [r[0], r[2], r[4], r[6]].into_iter().filter(|&j| on[j]).collect();
        for (d, a, b) in [(r[1], r[0], r[2]), (r[3], r[2], r[4]), (r[5], r[4], r[6]), (r[7], r[6], r[0])] {
            if on[d] && !on[a] && !on[b] {
                out.push(d);
            }
        }
        out
    }

    /// The chains between nodes (cells with other than two neighbours), and every loop
    /// without a node as one edge from one of its cells back to it.
    fn trace(grid: &Grid, on: &[bool]) -> Graph {
        let cells: Vec<usize> = (0..on.len()).filter(|&i| on[i]).collect();
        let adjacency: std::collections::HashMap<usize, Vec<usize>> = cells.iter().map(|&i| (i, Self::neighbours(grid, on, i))).collect();
        let is_node = |i: usize| adjacency[&i].len() != 2;
        let mut used: std::collections::HashSet<(usize, usize)> = std::collections::HashSet::new();
        let mut edges = Vec::new();
        let walk = |start: usize, first: usize, used: &mut std::collections::HashSet<(usize, usize)>| {
            let mut chain = vec![start, first];
            used.insert((start, first));
            used.insert((first, start));
            let (mut prev, mut at) = (start, first);
            while !is_node(at) && at != start {
                let Some(&next) = adjacency[&at].iter().find(|&&n| n != prev && !used.contains(&(at, n))) else { break };
                used.insert((at, next));
                used.insert((next, at));
                chain.push(next);
                (prev, at) = (at, next);
            }
            chain
        };
        for &i in cells.iter().filter(|&&i| is_node(i)) {
            for &j in &adjacency[&i] {
                if !used.contains(&(i, j)) {
                    edges.push(walk(i, j, &mut used));
                }
            }
        }
        for &i in cells.iter().filter(|&&i| !is_node(i)) {
            if let Some(&j) = adjacency[&i].iter().find(|&&j| !used.contains(&(i, j))) {
                edges.push(walk(i, j, &mut used));
            }
        }
        let alive = vec![true; edges.len()];
        Graph { edges, alive }
    }

    /// Number of live edge ends at cell `c`.
    fn degree(&self, c: usize) -> usize {
        self.live().map(|e| usize::from(self.edges[e][0] == c) + usize::from(*self.edges[e].last().expect("an edge has cells") == c)).sum()
    }

    fn live(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.edges.len()).filter(|&e| self.alive[e])
    }

    fn length(&self, e: usize, cell: f32) -> f32 {
        self.edges[e].len().saturating_sub(1) as f32 * cell
    }

    /// Removes, shortest first, every spur (an edge with a free end) shorter than twice
    /// the clearance where it branches off plus two cells, and joins the two edges left at
    /// a node of degree two.
    fn prune(&mut self, clearance: impl Fn(usize) -> f32, cell: f32) {
        loop {
            let mut spurs: Vec<(f32, usize)> = Vec::new();
            for e in self.live() {
                let (a, b) = (self.edges[e][0], *self.edges[e].last().expect("an edge has cells"));
                if a == b {
                    continue;
                }
                let (da, db) = (self.degree(a), self.degree(b));
                let branch = match (da, db) {
                    (1, d) if d >= 3 => b,
                    (d, 1) if d >= 3 => a,
                    _ => continue,
                };
                let len = self.length(e, cell);
                if len < 2.0 * clearance(branch) + 2.0 * cell {
                    spurs.push((len, e));
                }
            }
            let Some(&(_, e)) = spurs.iter().min_by(|x, y| x.0.total_cmp(&y.0)) else { break };
            self.alive[e] = false;
            self.join_through_degree_two();
        }
        self.join_through_degree_two();
    }

    /// Merges branch nodes joined by an edge shorter than either's clearance (where
    /// corridors meet in a hall, thinning leaves a few nodes a few cells apart): the edge
    /// goes, and the lines that ended at its far node run on to its near one; loops that
    /// short are dropped.
    fn contract_links(&mut self, clearance: impl Fn(usize) -> f32, cell: f32) {
        loop {
            let link = self.live().find(|&e| {
                let (a, b) = (self.edges[e][0], *self.edges[e].last().expect("an edge has cells"));
                self.degree(a) >= 3 && self.degree(b) >= 3 && self.length(e, cell) < clearance(a).min(clearance(b))
            });
            let Some(e) = link else {
                self.join_through_degree_two();
                return;
            };
            self.alive[e] = false;
            if self.edges[e][0] == *self.edges[e].last().expect("an edge has cells") {
                // A loop of a few cells left where several nodes merged.
                continue;
            }
            let chain = self.edges[e].clone();
            let far = *chain.last().expect("an edge has cells");
            for f in self.live().collect::<Vec<_>>() {
                let edge = &mut self.edges[f];
                if *edge.last().expect("an edge has cells") == far {
                    edge.extend(chain.iter().rev().skip(1));
                }
                if edge[0] == far {
                    edge.reverse();
                    edge.extend(chain.iter().rev().skip(1));
                }
            }
        }
    }

    /// Joins pairs of distinct edges that meet at a node no other edge reaches.
    fn join_through_degree_two(&mut self) {
        loop {
            let ends: Vec<(usize, usize)> = self.live().flat_map(|e| [(self.edges[e][0], e), (*self.edges[e].last().expect("an edge has cells"), e)]).collect();
            let mut joined = false;
            for &(c, e) in &ends {
                let at: Vec<usize> = ends.iter().filter(|(d, _)| *d == c).map(|(_, f)| *f).collect();
                if at.len() != 2 || at[0] == at[1] {
                    continue;
                }
                let f = if at[0] == e { at[1] } else { at[0] };
                let mut a = std::mem::take(&mut self.edges[e]);
                let mut b = std::mem::take(&mut self.edges[f]);
                if a[0] == c {
                    a.reverse();
                }
                if *b.last().expect("an edge has cells") == c {
                    b.reverse();
                }
                a.extend_from_slice(&b[1..]);
                self.edges[e] = a;
                self.alive[f] = false;
                joined = true;
                break;
            }
            if !joined {
                return;
            }
        }
    }

    /// The live edges as simplified plan lines, and their nodes of degree ≥ 3.
    fn into_skeleton(self, grid: &Grid, clearance: impl Fn(usize) -> f32) -> Skeleton {
        let mut out = Skeleton::default();
        let mut nodes: Vec<usize> = Vec::new();
        for e in self.live() {
            let cells = &self.edges[e];
            for c in [cells[0], cells[cells.len() - 1]] {
                if !nodes.contains(&c) && self.degree(c) >= 3 {
                    nodes.push(c);
                }
            }
            let keep = simplify(&cells.iter().map(|&c| grid.centre(c)).collect::<Vec<_>>(), grid.cell);
            out.lines.push(CentreLine { points: keep.iter().map(|&k| grid.centre(cells[k])).collect(), clearance: keep.iter().map(|&k| clearance(cells[k])).collect() });
        }
        out.junctions = nodes.into_iter().map(|c| Junction { at: grid.centre(c), clearance: clearance(c), degree: self.degree(c) }).collect();
        out
    }
}

/// Indices of the points of `line` Douglas–Peucker keeps at tolerance `tol` (both ends
/// always; a closed line also its point farthest from the start).
fn simplify(line: &[Vec2], tol: f32) -> Vec<usize> {
    fn recurse(line: &[Vec2], a: usize, b: usize, tol: f32, keep: &mut Vec<usize>) {
        let (pa, pb) = (line[a], line[b]);
        let off = |p: Vec2| if pa.distance(pb) < 1e-6 { p.distance(pa) } else { (pb - pa).perp_dot(p - pa).abs() / pa.distance(pb) };
        if let Some((k, d)) = (a + 1..b).map(|k| (k, off(line[k]))).max_by(|x, y| x.1.total_cmp(&y.1)) {
            if d > tol {
                recurse(line, a, k, tol, keep);
                keep.push(k);
                recurse(line, k, b, tol, keep);
            }
        }
    }
    let n = line.len();
    if n < 2 {
        return (0..n).collect();
    }
    let mut keep = vec![0];
    recurse(line, 0, n - 1, tol, &mut keep);
    keep.push(n - 1);
    keep
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(x0: f32, z0: f32, x1: f32, z1: f32) -> [[Vec2; 3]; 2] {
        let (a, b, c, d) = (Vec2::new(x0, z0), Vec2::new(x1, z0), Vec2::new(x1, z1), Vec2::new(x0, z1));
        [[a, b, c], [a, c, d]]
    }

    #[test]
    fn distance_transform_is_exact() {
        // A 7×5 block inside a 9×7 grid: distances to the nearest outside cell centre.
        let (nx, nz) = (9, 7);
        let inside: Vec<bool> = (0..nx * nz).map(|i| (1..8).contains(&(i % nx)) && (1..6).contains(&(i / nx))).collect();
        let d = distance_to_outside(&inside, nx, nz);
        assert_eq!(d[3 * nx + 4], 3.0);
        assert_eq!(d[2 * nx + 2], 2.0);
        assert_eq!(d[nx + 1], 1.0);
        assert_eq!(d[0], 0.0);
        // A single outside cell in an inside field: distances are true Euclidean ones.
        let (nx, nz) = (8, 8);
        let inside: Vec<bool> = (0..nx * nz).map(|i| i != 0).collect();
        let d = distance_to_outside(&inside, nx, nz);
        assert!((d[3 * nx + 4] - 5.0).abs() < 1e-6, "{}", d[3 * nx + 4]);
        assert!((d[nx + 1] - 2f32.sqrt()).abs() < 1e-6);
    }

    #[test]
    fn a_corridor_has_one_line_down_its_middle() {
        // 10 m × 2 m: the medial axis's middle segment runs from x = 1 to 9 at z = 1.
        let s = skeleton(&rect(0.0, 0.0, 10.0, 2.0), None, 0.05);
        assert_eq!(s.lines.len(), 1, "{s:?}");
        assert!(s.junctions.is_empty());
        let line = &s.lines[0];
        assert!(line.points.iter().all(|p| (p.y - 1.0).abs() < 0.06), "{:?}", line.points);
        assert!((line.length() - 8.0).abs() < 0.4, "length {}", line.length());
        assert!(line.clearance.iter().all(|c| (c - 1.0).abs() < 0.06), "{:?}", line.clearance);
        assert!(!line.is_closed());
    }

    #[test]
    fn a_t_junction_has_three_lines_meeting_at_its_centre() {
        // A 12 × 2 bar along x and a 2 m wide stem from its middle down to z = 8.
        let mut tris = rect(0.0, 0.0, 12.0, 2.0).to_vec();
        tris.extend(rect(5.0, 2.0, 7.0, 8.0));
        let s = skeleton(&tris, None, 0.05);
        assert_eq!(s.junctions.len(), 1, "{:?}", s.junctions);
        let j = s.junctions[0];
        assert_eq!(j.degree, 3);
        assert!(j.at.distance(Vec2::new(6.0, 1.0)) < 0.3, "junction at {:?}", j.at);
        assert_eq!(s.lines.len(), 3);
        // The stem's line ends a clearance (1 m) short of the stem's end at z = 8.
        let stem_end = s.lines.iter().flat_map(|l| [l.points[0], *l.points.last().unwrap()]).max_by(|a, b| a.y.total_cmp(&b.y)).unwrap();
        assert!((stem_end.y - 7.0).abs() < 0.3 && (stem_end.x - 6.0).abs() < 0.1, "{stem_end:?}");
    }

    #[test]
    fn two_crossing_corridors_meet_in_one_junction() {
        // Two 2 m wide corridors crossing at (6, 6), each 12 m long.
        let mut tris = rect(0.0, 5.0, 12.0, 7.0).to_vec();
        tris.extend(rect(5.0, 0.0, 7.0, 5.0));
        tris.extend(rect(5.0, 7.0, 7.0, 12.0));
        let s = skeleton(&tris, None, 0.05);
        assert_eq!(s.junctions.len(), 1, "{:?}", s.junctions);
        assert_eq!(s.junctions[0].degree, 4);
        assert!(s.junctions[0].at.distance(Vec2::new(6.0, 6.0)) < 0.2, "{:?}", s.junctions[0]);
        assert_eq!(s.lines.len(), 4);
        // Every arm runs from the crossing to 1 m short of its end: 5 m.
        for l in &s.lines {
            assert!((l.length() - 5.0).abs() < 0.3, "arm of {} m", l.length());
        }
    }

    #[test]
    fn corridors_meeting_in_a_hall_meet_in_one_junction() {
        // A square and a nearly square 8 m hall with a 2 m corridor leaving each corner
        // sideways: thinning leaves two to four branch nodes within a few cells of the
        // centre; they are one junction of the four corridors.
        for h in [8.0, 8.4] {
            let mut tris = rect(0.0, 0.0, 8.0, h).to_vec();
            for r in [rect(-6.0, h - 2.0, 0.0, h), rect(-6.0, 0.0, 0.0, 2.0), rect(8.0, h - 2.0, 14.0, h), rect(8.0, 0.0, 14.0, 2.0)] {
                tris.extend(r);
            }
            let s = skeleton(&tris, None, 0.05);
            assert_eq!(s.junctions.len(), 1, "hall 8 × {h}: {:?}", s.junctions);
            assert_eq!(s.junctions[0].degree, 4, "hall 8 × {h}");
            assert!(s.junctions[0].at.distance(Vec2::new(4.0, h / 2.0)) < 0.5, "hall 8 × {h}: {:?}", s.junctions[0]);
            assert_eq!(s.lines.len(), 4, "hall 8 × {h}");
        }
    }

    #[test]
    fn a_ring_corridor_is_one_closed_loop() {
        // 12 × 8 outer, 8 × 4 courtyard: a 2 m wide ring whose centre line is the
        // rectangle (1, 1)–(11, 7), 32 m around.
        let outer = [rect(0.0, 0.0, 12.0, 2.0), rect(0.0, 6.0, 12.0, 8.0), rect(0.0, 2.0, 2.0, 6.0), rect(10.0, 2.0, 12.0, 6.0)];
        let tris: Vec<[Vec2; 3]> = outer.iter().flatten().copied().collect();
        let s = skeleton(&tris, None, 0.05);
        assert_eq!(s.lines.len(), 1, "{s:?}");
        assert!(s.junctions.is_empty(), "{:?}", s.junctions);
        let line = &s.lines[0];
        assert!(line.is_closed());
        assert!((line.length() - 32.0).abs() < 1.0, "length {}", line.length());
        assert!(line.points.iter().all(|p| (p.x - 1.0).abs() < 0.1 || (p.x - 11.0).abs() < 0.1 || (p.y - 1.0).abs() < 0.1 || (p.y - 7.0).abs() < 0.1), "{:?}", line.points);
    }

    #[test]
    fn small_holes_are_filled_large_ones_kept() {
        // A 6 × 6 hall with a 0.4 m column in the middle: the column is filled, so the
        // medial axis is the square's (no loop around the column); a 4 × 4 courtyard
        // (16 m²) is a real hole and the axis loops around it.
        let mut tris = rect(0.0, 0.0, 6.0, 2.8).to_vec();
        tris.extend(rect(0.0, 3.2, 6.0, 6.0));
        tris.extend(rect(0.0, 2.8, 2.8, 3.2));
        tris.extend(rect(3.2, 2.8, 6.0, 3.2));
        let s = skeleton(&tris, None, 0.05);
        assert!(s.lines.iter().all(|l| !l.is_closed()), "{s:?}");
        let ring = [rect(0.0, 0.0, 12.0, 2.0), rect(0.0, 6.0, 12.0, 8.0), rect(0.0, 2.0, 2.0, 6.0), rect(10.0, 2.0, 12.0, 6.0)];
        let s = skeleton(&ring.iter().flatten().copied().collect::<Vec<_>>(), None, 0.05);
        assert!(s.lines.iter().any(CentreLine::is_closed));
    }

    #[test]
    fn a_mask_cuts_the_region() {
        // A 12 × 8 hall whose floor has an 8 × 4 void in the middle: standing room is the
        // ring around the void, so the centre line is the ring's loop.
        let hall = rect(0.0, 0.0, 12.0, 8.0);
        let ring = [rect(0.0, 0.0, 12.0, 2.0), rect(0.0, 6.0, 12.0, 8.0), rect(0.0, 2.0, 2.0, 6.0), rect(10.0, 2.0, 12.0, 6.0)];
        let floor: Vec<[Vec2; 3]> = ring.iter().flatten().copied().collect();
        let s = skeleton(&hall, Some(&floor), 0.05);
        assert_eq!(s.lines.len(), 1, "{s:?}");
        assert!(s.lines[0].is_closed() && (s.lines[0].length() - 32.0).abs() < 1.0);
        let open = skeleton(&hall, None, 0.05);
        assert!(open.lines.iter().all(|l| !l.is_closed()));
    }

    #[test]
    fn covered_area_is_the_intersection() {
        // A 4 × 3 room, floor only on its left 2.5 m: 7.5 m².
        let a = covered_area(&rect(0.0, 0.0, 4.0, 3.0), &rect(-1.0, -1.0, 2.5, 5.0), 0.05);
        assert!((a - 7.5).abs() < 0.1, "{a}");
        assert_eq!(covered_area(&rect(0.0, 0.0, 4.0, 3.0), &rect(5.0, 0.0, 6.0, 1.0), 0.05), 0.0);
    }

    #[test]
    fn nothing_gives_an_empty_skeleton() {
        assert_eq!(skeleton(&[], None, 0.1), Skeleton::default());
        let degenerate = [[Vec2::ZERO, Vec2::ZERO, Vec2::ZERO]];
        assert!(skeleton(&degenerate, None, 0.1).lines.len() <= 1);
    }
}
