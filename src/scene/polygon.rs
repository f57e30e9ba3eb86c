//! Floor-plan polygons: validation (simple, non-degenerate) and ear-clipping triangulation.
//! Plan coordinates are (x, z) in metres.

use glam::Vec2;

/// Twice the signed area of a plan polygon (positive for counter-clockwise in (x, z)).
pub fn signed_area2(points: &[Vec2]) -> f32 {
    (0..points.len())
        .map(|i| {
            let (a, b) = (points[i], points[(i + 1) % points.len()]);
            a.x * b.y - b.x * a.y
        })
        .sum()
}

fn cross(o: Vec2, a: Vec2, b: Vec2) -> f32 {
    (a - o).perp_dot(b - o)
}

/// Whether `p` lies in triangle `t` or on its edges, whichever its orientation.
pub fn in_triangle(p: Vec2, [a, b, c]: [Vec2; 3]) -> bool {
    let (d1, d2, d3) = (cross(a, b, p), cross(b, c, p), cross(c, a, p));
    (d1 >= 0.0 && d2 >= 0.0 && d3 >= 0.0) || (d1 <= 0.0 && d2 <= 0.0 && d3 <= 0.0)
}

fn segments_cross(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> bool {
    let (d1, d2) = (cross(a, b, c), cross(a, b, d));
    let (d3, d4) = (cross(c, d, a), cross(c, d, b));
    let eps = 1e-9;
    if ((d1 > eps && d2 < -eps) || (d1 < -eps && d2 > eps)) && ((d3 > eps && d4 < -eps) || (d3 < -eps && d4 > eps)) {
        return true;
    }
    // collinear overlap
    let on = |p: Vec2, q: Vec2, r: Vec2| cross(p, q, r).abs() <= eps && r.x >= p.x.min(q.x) && r.x <= p.x.max(q.x) && r.y >= p.y.min(q.y) && r.y <= p.y.max(q.y);
    on(a, b, c) || on(a, b, d) || on(c, d, a) || on(c, d, b)
}

/// Where the line through `p` along `d` meets the line through `q` along `e`; None
/// when they are (nearly) parallel.
pub fn intersect(p: Vec2, d: Vec2, q: Vec2, e: Vec2) -> Option<Vec2> {
    let denom = d.perp_dot(e);
    (denom.abs() > 1e-4).then(|| p + d * ((q - p).perp_dot(e) / denom))
}

/// Checks that `points` form a simple polygon with a real area: at least three
/// vertices, no repeated consecutive vertex, no self-intersection, area above 1 cm².
pub fn validate(points: &[Vec2]) -> Result<(), String> {
    if points.len() < 3 {
        return Err(format!("a polygon needs at least 3 points, got {}", points.len()));
    }
    let n = points.len();
    for i in 0..n {
        if (points[i] - points[(i + 1) % n]).length() < 1e-4 {
            return Err(format!("points {i} and {} coincide (degenerate polygon)", (i + 1) % n));
        }
    }
    for i in 0..n {
        for j in i + 1..n {
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            if adjacent {
                continue;
            }
            if segments_cross(points[i], points[(i + 1) % n], points[j], points[(j + 1) % n]) {
                return Err(format!("edges {i} and {j} intersect (self-intersecting polygon)"));
            }
        }
    }
    if signed_area2(points).abs() / 2.0 < 1e-4 {
        return Err("the polygon has no area (degenerate polygon)".into());
    }
    Ok(())
}

/// Triangulates a simple polygon by ear clipping. Returns index triples, each
/// counter-clockwise in (x, z) whatever the input orientation.
pub fn triangulate(points: &[Vec2]) -> Vec<[u32; 3]> {
    let mut idx: Vec<u32> = (0..points.len() as u32).collect();
    if signed_area2(points) < 0.0 {
        idx.reverse();
    }
    let mut out = Vec::with_capacity(points.len().saturating_sub(2));
    let p = |i: u32| points[i as usize];
    while idx.len() > 3 {
        let n = idx.len();
        let ear = (0..n).find(|&k| {
            let (a, b, c) = (idx[(k + n - 1) % n], idx[k], idx[(k + 1) % n]);
            if cross(p(a), p(b), p(c)) <= 1e-12 {
                return false;
            }
            // (a, b, c) is counter-clockwise here, so `in_triangle` is its one-sided test.
            !idx.iter().any(|&q| q != a && q != b && q != c && in_triangle(p(q), [p(a), p(b), p(c)]))
        });
        // A validated simple polygon always has an ear; fall back to a fan on numerical trouble.
        let k = ear.unwrap_or(1);
        out.push([idx[(k + n - 1) % n], idx[k], idx[(k + 1) % n]]);
        idx.remove(k);
    }
    if idx.len() == 3 {
        out.push([idx[0], idx[1], idx[2]]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn area_of(points: &[Vec2], tris: &[[u32; 3]]) -> f32 {
        tris.iter().map(|t| cross(points[t[0] as usize], points[t[1] as usize], points[t[2] as usize]) / 2.0).sum()
    }

    #[test]
    fn l_shape_triangulates_to_its_area() {
        let l = [(0., 0.), (4., 0.), (4., 1.), (1., 1.), (1., 3.), (0., 3.)].map(|(x, y)| Vec2::new(x, y));
        validate(&l).unwrap();
        let tris = triangulate(&l);
        assert_eq!(tris.len(), 4);
        assert!((area_of(&l, &tris) - 6.0).abs() < 1e-5);
        let mut rev = l;
        rev.reverse();
        assert!((area_of(&rev, &triangulate(&rev)) - 6.0).abs() < 1e-5);
    }

    #[test]
    fn rejects_bow_tie_and_degenerate() {
        let bow = [(0., 0.), (1., 1.), (1., 0.), (0., 1.)].map(|(x, y)| Vec2::new(x, y));
        assert!(validate(&bow).unwrap_err().contains("self-intersecting"));
        let line = [(0., 0.), (1., 0.), (2., 0.)].map(|(x, y)| Vec2::new(x, y));
        assert!(validate(&line).unwrap_err().contains("degenerate"));
        assert!(validate(&[Vec2::ZERO, Vec2::X]).is_err());
    }
}
