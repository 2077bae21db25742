//! The static map every robot knows ([`config::Map`](crate::config::Map)) as
//! geometry: convex shapes, the distance from a point to them and whether they
//! block a line of sight. The world uses it to occlude readings and to measure
//! how close robots came to the walls; the robots plan around it.

use crate::Vec2;
use crate::config::Map;
use crate::math::{atan2, hypot};

/// Shortest edge a shape may have, m: below it an edge has no direction to
/// take a normal from.
pub const MIN_EDGE: f64 = 1e-6;

/// Most sides of a polygon whose sight-line tests [`Shape::hides`] hoists.
const MAX_HOISTED_EDGES: usize = 8;

/// One convex piece of the map: a polygon given anticlockwise, or a segment
/// (a wall of no thickness, two vertices).
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    /// Vertices, m: two for a segment, three or more (anticlockwise) for a polygon.
    vertices: Vec<Vec2>,
    /// The corners of the vertices' bounding box, m (lowest x and y, highest): a line of sight
    /// that stays off it cannot meet the shape, which most of a planner's tests are.
    bounds: [Vec2; 2],
}

/// Where a point lies relative to a [`Shape`]: its signed distance (m;
/// negative inside), the outward unit normal there and the nearest point of
/// the shape's boundary (m). The half-plane `normal . (x - nearest) >= 0`
/// contains no point of the shape (a supporting line: the shape is convex).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nearest {
    /// Signed distance from the point to the shape, m (negative inside).
    pub distance: f64,
    /// Unit normal of the supporting line, pointing away from the shape.
    pub normal: Vec2,
    /// A point of the shape's boundary on that line, m.
    pub point: Vec2,
}

impl Shape {
    /// A wall from `a` to `b` (m), `thickness` m across: a rectangle, or the
    /// segment itself when the thickness is 0. `None` when `a == b`.
    pub fn wall(a: Vec2, b: Vec2, thickness: f64) -> Option<Self> {
        let along = b - a;
        if along.norm() < MIN_EDGE {
            return None;
        }
        // Thinner than an edge may be: a line.
        if thickness < MIN_EDGE {
            return Some(Shape::of(vec![a, b]));
        }
        let half = Vec2::new(-along.y, along.x).normalize() * (thickness / 2.0);
        Some(Shape::of(vec![a - half, b - half, b + half, a + half]))
    }

    /// A convex polygon of `points` (m, either orientation); `None` when it is
    /// not strictly convex (fewer than three points, a repeated or collinear
    /// vertex, a reflex angle or a self-intersection).
    pub fn polygon(points: &[Vec2]) -> Option<Self> {
        let n = points.len();
        if n < 3 {
            return None;
        }
        let turn = |i: usize| {
            let (a, b, c) = (points[i], points[(i + 1) % n], points[(i + 2) % n]);
            (b - a).perp(&(c - b))
        };
        // Every turn strictly the same way (a straight angle is refused: its turn is 0), and no
        // side too short to have a direction.
        let anticlockwise = turn(0) > 0.0;
        if (0..n).any(|i| if anticlockwise { turn(i) <= 0.0 } else { turn(i) >= 0.0 })
            || (0..n).any(|i| (points[(i + 1) % n] - points[i]).norm() < MIN_EDGE)
        {
            return None;
        }
        // Every turn the same way and the angles summing to one full turn: not self-intersecting.
        let winding: f64 = (0..n)
            .map(|i| {
                let (a, b, c) = (points[i], points[(i + 1) % n], points[(i + 2) % n]);
                atan2((b - a).perp(&(c - b)), (b - a).dot(&(c - b)))
            })
            .sum();
        if (winding.abs() - std::f64::consts::TAU).abs() > 1e-6 {
            return None;
        }
        let mut vertices = points.to_vec();
        if !anticlockwise {
            vertices.reverse();
        }
        Some(Shape::of(vertices))
    }

    /// The vertices, m (anticlockwise for a polygon).
    pub fn vertices(&self) -> &[Vec2] {
        &self.vertices
    }

    /// Edges as (start, end) pairs: one for a segment, one per side for a polygon.
    fn edges(&self) -> impl Iterator<Item = (Vec2, Vec2)> + '_ {
        let n = self.vertices.len();
        let count = if n == 2 { 1 } else { n };
        (0..count).map(move |i| (self.vertices[i], self.vertices[(i + 1) % n]))
    }

    /// The signed distance from `p` to the shape, and the supporting line there.
    pub fn nearest(&self, p: Vec2) -> Nearest {
        let mut best: Option<Nearest> = None;
        for (a, b) in self.edges() {
            let c = closest_on_segment(p, a, b);
            let d = (p - c).norm();
            if best.is_none_or(|n| d < n.distance) {
                let along = b - a;
                // On the boundary itself the edge's outward normal (a segment: its left side).
                let outward = Vec2::new(along.y, -along.x).normalize();
                let normal = if d > 1e-12 {
                    (p - c) / d
                } else if self.vertices.len() == 2 {
                    -outward
                } else {
                    outward
                };
                best = Some(Nearest { distance: d, normal, point: c });
            }
        }
        let outside = best.expect("a shape has an edge");
        if self.vertices.len() == 2 || !self.contains(p) {
            return outside;
        }
        // Inside: the edge the point is least deep behind; its line supports the shape.
        self.edges()
            .map(|(a, b)| {
                let along = b - a;
                let normal = Vec2::new(along.y, -along.x).normalize();
                let depth = normal.dot(&(p - a));
                Nearest { distance: depth, normal, point: p - normal * depth }
            })
            .fold(
                None,
                |acc: Option<Nearest>, n| if acc.is_none_or(|a| n.distance > a.distance) { Some(n) } else { acc },
            )
            .unwrap_or(outside)
    }

    /// The closest pair between the segment from `a` to `b` (m) and the
    /// shape, as the line through the shape's point normal to the pair: it
    /// supports the shape, and the whole segment lies `distance` beyond it
    /// (closest points of two disjoint convex sets). `None` when they meet.
    pub fn nearest_to_segment(&self, a: Vec2, b: Vec2) -> Option<Nearest> {
        if self.blocks(a, b) {
            return None;
        }
        // Disjoint convex polygons are closest at a vertex of one of them.
        let ends = [a, b].map(|p| {
            let n = self.nearest(p);
            (n.distance, p, n.point)
        });
        let corners = self.vertices.iter().map(|&v| {
            let s = if a == b { a } else { closest_on_segment(v, a, b) };
            ((s - v).norm(), s, v)
        });
        let (distance, on_segment, on_shape) =
            ends.into_iter().chain(corners).fold((f64::INFINITY, a, a), |best, c| if c.0 < best.0 { c } else { best });
        (distance > 0.0).then(|| Nearest { distance, normal: (on_segment - on_shape) / distance, point: on_shape })
    }

    /// Whether `p` lies inside or on a polygon (never for a segment).
    fn contains(&self, p: Vec2) -> bool {
        self.vertices.len() > 2 && self.edges().all(|(a, b)| (b - a).perp(&(p - a)) >= 0.0)
    }

    /// The shape of `vertices` (checked by the caller), with its bounding box.
    fn of(vertices: Vec<Vec2>) -> Self {
        let lo = vertices.iter().fold(Vec2::repeat(f64::INFINITY), |m, v| m.inf(v));
        let hi = vertices.iter().fold(Vec2::repeat(f64::NEG_INFINITY), |m, v| m.sup(v));
        Shape { vertices, bounds: [lo, hi] }
    }

    /// A lower bound on the distance from the segment `a b` to the shape, m:
    /// the distance between their bounding boxes (0 when those meet).
    pub fn box_distance(&self, a: Vec2, b: Vec2) -> f64 {
        let (dx, dy) = self.box_gaps(a, b);
        // The boxes overlap along one axis more often than not: `hypot` (a libm call) only when
        // they do not, the same numbers either way (hypot(0, y) = |y|).
        if dx == 0.0 {
            dy.abs()
        } else if dy == 0.0 {
            dx.abs()
        } else {
            hypot(dx, dy)
        }
    }

    /// Whether the bounding boxes of the segment `a b` and the shape lie apart
    /// and at least `d` (m) from each other: `box_distance(a, b) > 0` and
    /// `box_distance(a, b) >= d`, the same answer, with the square root only
    /// when the larger axis gap alone does not settle it.
    pub fn box_apart_by(&self, a: Vec2, b: Vec2, d: f64) -> bool {
        let (dx, dy) = self.box_gaps(a, b);
        let larger = dx.max(dy);
        if larger <= 0.0 {
            return false;
        }
        // hypot(dx, dy) >= max(dx, dy), and equals it when either is 0.
        if larger >= d {
            return true;
        }
        dx != 0.0 && dy != 0.0 && hypot(dx, dy) >= d
    }

    /// The gaps between the bounding boxes of the segment `a b` and the shape
    /// along x and y, m (0 where they overlap).
    fn box_gaps(&self, a: Vec2, b: Vec2) -> (f64, f64) {
        let [lo, hi] = self.bounds;
        let dx = (lo.x - a.x.max(b.x)).max(a.x.min(b.x) - hi.x).max(0.0);
        let dy = (lo.y - a.y.max(b.y)).max(a.y.min(b.y) - hi.y).max(0.0);
        (dx, dy)
    }

    /// Whether the segment from `a` to `b` (m) meets the shape.
    pub fn blocks(&self, a: Vec2, b: Vec2) -> bool {
        !self.off_box(a, b) && self.meets(a, b)
    }

    /// Whether the segment `a b` stays off the bounding box (strictly: a
    /// touch is left to the exact tests).
    fn off_box(&self, a: Vec2, b: Vec2) -> bool {
        let [lo, hi] = self.bounds;
        a.x.max(b.x) < lo.x || a.x.min(b.x) > hi.x || a.y.max(b.y) < lo.y || a.y.min(b.y) > hi.y
    }

    /// Sets `hidden[i]` for each of `targets` (m) whose sight line from
    /// `from` meets the shape, and leaves the others: [`Self::blocks`] for
    /// many targets at once, the same operations, with what depends only on
    /// `from` worked out once.
    pub fn hides(&self, from: Vec2, targets: &[Vec2], hidden: &mut [bool]) {
        let open = targets.iter().zip(hidden.iter_mut()).filter(|(t, h)| !**h && !self.off_box(from, **t));
        if self.vertices.len() == 2 || self.vertices.len() > MAX_HOISTED_EDGES {
            for (&t, h) in open {
                *h = self.meets(from, t);
            }
            return;
        }
        // What depends on `from` only, worked out once.
        let mut sides = [(Vec2::zeros(), 0.0); MAX_HOISTED_EDGES];
        for (side, hoisted) in sides.iter_mut().zip(self.sides_from(from)) {
            *side = hoisted;
        }
        let sides = &sides[..self.vertices.len()];
        for (&t, h) in open {
            *h = clips(sides.iter().copied(), t - from);
        }
    }

    /// [`Self::blocks`] without the bounding box's early answer.
    fn meets(&self, a: Vec2, b: Vec2) -> bool {
        if self.vertices.len() == 2 {
            return segments_meet(a, b, self.vertices[0], self.vertices[1]);
        }
        clips(self.sides_from(a), b - a)
    }

    /// Each side's normal (pointing in) and the clip numerator of a segment
    /// starting at `a`, which depend on `a` only (a polygon's).
    fn sides_from(&self, a: Vec2) -> impl Iterator<Item = (Vec2, f64)> + '_ {
        self.edges().map(move |(v, w)| {
            let along = w - v;
            let normal = Vec2::new(along.y, -along.x);
            (normal, -normal.dot(&(a - v)))
        })
    }
}

/// Cyrus-Beck: whether some of the segment `a + s d`, s in [0, 1], lies in
/// every side's inner half-plane (`sides`: [`Shape::sides_from`] `a`).
fn clips(sides: impl IntoIterator<Item = (Vec2, f64)>, d: Vec2) -> bool {
    let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
    for (normal, num) in sides {
        let den = normal.dot(&d);
        if den == 0.0 {
            if num < 0.0 {
                return false;
            }
        } else if den > 0.0 {
            hi = hi.min(num / den);
        } else {
            lo = lo.max(num / den);
        }
        if lo > hi {
            return false;
        }
    }
    true
}

/// The point of segment `a b` nearest to `p`.
fn closest_on_segment(p: Vec2, a: Vec2, b: Vec2) -> Vec2 {
    let d = b - a;
    let t = ((p - a).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
    a + d * t
}

/// Whether segments `p q` and `r s` share a point.
fn segments_meet(p: Vec2, q: Vec2, r: Vec2, s: Vec2) -> bool {
    let orient = |a: Vec2, b: Vec2, c: Vec2| (b - a).perp(&(c - a));
    let on = |a: Vec2, b: Vec2, c: Vec2| {
        c.x >= a.x.min(b.x) && c.x <= a.x.max(b.x) && c.y >= a.y.min(b.y) && c.y <= a.y.max(b.y)
    };
    let (d1, d2, d3, d4) = (orient(r, s, p), orient(r, s, q), orient(p, q, r), orient(p, q, s));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0)) {
        return true;
    }
    (d1 == 0.0 && on(r, s, p)) || (d2 == 0.0 && on(r, s, q)) || (d3 == 0.0 && on(p, q, r)) || (d4 == 0.0 && on(p, q, s))
}

/// The map as geometry: its shapes (walls first, then polygons, in the
/// scenario's order) and the clearance robots keep from them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Geometry {
    /// The shapes.
    pub shapes: Vec<Shape>,
    /// Distance robots keep from every shape, m.
    pub clearance: f64,
}

impl Geometry {
    /// The geometry of a scenario's `[map]`. Shapes the map's validation
    /// refuses (a wall of zero length, a polygon that is not convex) are left
    /// out: a validated scenario has none.
    pub fn of(map: &Map) -> Self {
        let walls = map.walls.iter().filter_map(|w| Shape::wall(Vec2::from(w.from), Vec2::from(w.to), w.thickness));
        let polygons = map
            .polygons
            .iter()
            .filter_map(|p| Shape::polygon(&p.points.iter().map(|&q| Vec2::from(q)).collect::<Vec<_>>()));
        Geometry { shapes: walls.chain(polygons).collect(), clearance: map.clearance }
    }

    /// Whether there is no map (an open plane).
    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }

    /// Distance from `p` to the nearest shape, m (negative inside one;
    /// infinite with no map).
    pub fn distance(&self, p: Vec2) -> f64 {
        self.shapes.iter().map(|s| s.nearest(p).distance).fold(f64::INFINITY, f64::min)
    }

    /// [`Self::distance`] where it is below `limit` (m); otherwise some
    /// distance of at least `limit`. Shapes whose boxes lie `limit` or more
    /// from `p` are not looked at: where the robot is clear of the map, that is
    /// most of them.
    pub fn distance_below(&self, p: Vec2, limit: f64) -> f64 {
        let mut least = limit;
        for s in &self.shapes {
            if s.box_apart_by(p, p, least) {
                continue;
            }
            least = least.min(s.nearest(p).distance);
        }
        least
    }

    /// Distance from the segment `a b` (m) to the nearest shape, m: 0 when it
    /// meets one, negative when `b` lies inside one (infinite with no map).
    pub fn segment_distance(&self, a: Vec2, b: Vec2) -> f64 {
        self.segment_distance_below(a, b, f64::INFINITY)
    }

    /// [`Self::segment_distance`] where it is below `limit` (m); otherwise
    /// some distance of at least `limit`, found without looking at the shapes
    /// whose boxes lie that far from the segment.
    pub fn segment_distance_below(&self, a: Vec2, b: Vec2, limit: f64) -> f64 {
        let mut least = limit;
        for s in &self.shapes {
            // A shape whose box is apart from the segment's, and farther than the least so far,
            // cannot be the nearest (nor contain `b`).
            if s.box_apart_by(a, b, least) {
                continue;
            }
            let d = s.nearest_to_segment(a, b).map_or_else(|| s.nearest(b).distance.min(0.0), |n| n.distance);
            least = least.min(d);
        }
        least
    }

    /// Whether some shape meets the line of sight from `a` to `b`.
    pub fn blocks(&self, a: Vec2, b: Vec2) -> bool {
        self.shapes.iter().any(|s| s.blocks(a, b))
    }

    /// The shapes that may block a line of sight from `from` to any of
    /// `targets` (m): those whose boxes meet the box of all of them. Each
    /// sight line lies in that box, so no other shape can meet one.
    pub fn in_the_way(&self, from: Vec2, targets: &[Vec2]) -> impl Iterator<Item = &Shape> + '_ {
        let lo = targets.iter().fold(from, |m, t| m.inf(t));
        let hi = targets.iter().fold(from, |m, t| m.sup(t));
        self.shapes.iter().filter(move |s| s.box_distance(lo, hi) == 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{cos, sin};

    fn square() -> Shape {
        Shape::polygon(&[Vec2::new(0.0, 0.0), Vec2::new(0.0, 2.0), Vec2::new(2.0, 2.0), Vec2::new(2.0, 0.0)]).unwrap()
    }

    #[test]
    fn a_shape_hides_from_many_targets_at_once_what_it_blocks_one_by_one() {
        // Targets round a square and a thick wall, some on their edges and corners, some already
        // hidden (left as they are), from outside, from a corner's side and from inside.
        let shapes = [square(), Shape::wall(Vec2::new(4.0, -1.0), Vec2::new(4.0, 3.0), 0.5).unwrap()];
        for from in [Vec2::new(-3.0, 1.0), Vec2::new(1.0, -2.5), Vec2::new(6.0, 6.0), Vec2::new(1.0, 1.0)] {
            let targets: Vec<Vec2> =
                (0..77).map(|i| Vec2::new((i % 11) as f64 * 0.75 - 1.5, (i / 11) as f64 * 0.75 - 1.0)).collect();
            for s in &shapes {
                let mut hidden: Vec<bool> = (0..targets.len()).map(|i| i % 13 == 0).collect();
                s.hides(from, &targets, &mut hidden);
                for (i, (t, h)) in targets.iter().zip(&hidden).enumerate() {
                    assert_eq!(*h, i % 13 == 0 || s.blocks(from, *t), "{s:?} from {from} to {t}");
                }
            }
        }
    }

    #[test]
    fn polygons_must_be_strictly_convex_and_come_out_anticlockwise() {
        let s = square();
        assert!(s.contains(Vec2::new(1.0, 1.0)), "clockwise input was reversed");
        let dart = [Vec2::new(0.0, 0.0), Vec2::new(2.0, 1.0), Vec2::new(0.0, 2.0), Vec2::new(1.0, 1.0)];
        assert!(Shape::polygon(&dart).is_none(), "a reflex angle");
        let line = [Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0), Vec2::new(2.0, 0.0)];
        assert!(Shape::polygon(&line).is_none(), "collinear");
        // A midpoint on a side (a straight angle), either way round; a repeated corner.
        let flat = [Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0), Vec2::new(2.0, 0.0), Vec2::new(1.0, 1.0)];
        assert!(Shape::polygon(&flat).is_none(), "straight angle, anticlockwise");
        let mut reversed = flat;
        reversed.reverse();
        assert!(Shape::polygon(&reversed).is_none(), "straight angle, clockwise");
        let twice = [Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0), Vec2::new(1.0, 0.0), Vec2::new(0.0, 1.0)];
        assert!(Shape::polygon(&twice).is_none(), "a repeated corner");
        assert_eq!(Shape::wall(Vec2::zeros(), Vec2::x(), 1e-300).unwrap().vertices().len(), 2, "a line");
        let star: Vec<Vec2> =
            (0..5).map(|i| f64::from(i * 2) * std::f64::consts::TAU / 5.0).map(|a| Vec2::new(cos(a), sin(a))).collect();
        assert!(Shape::polygon(&star).is_none(), "a pentagram turns one way but twice round");
        assert!(Shape::polygon(&[Vec2::zeros(), Vec2::x()]).is_none());
        assert!(Shape::wall(Vec2::x(), Vec2::x(), 1.0).is_none());
    }

    #[test]
    fn signed_distance_and_its_supporting_line() {
        let s = square();
        let out = s.nearest(Vec2::new(5.0, 6.0));
        assert!((out.distance - 5.0).abs() < 1e-12 && (out.point - Vec2::new(2.0, 2.0)).norm() < 1e-12);
        assert!((out.normal - Vec2::new(0.6, 0.8)).norm() < 1e-12);
        let side = s.nearest(Vec2::new(1.0, -3.0));
        assert_eq!((side.distance, side.normal), (3.0, Vec2::new(0.0, -1.0)));
        let inside = s.nearest(Vec2::new(1.5, 1.0));
        assert!((inside.distance + 0.5).abs() < 1e-12 && inside.normal == Vec2::new(1.0, 0.0), "{inside:?}");
        // Every vertex lies behind the supporting line of any point's nearest point.
        for p in [Vec2::new(5.0, 6.0), Vec2::new(-1.0, 1.0), Vec2::new(1.5, 1.0), Vec2::new(1.0, 1.0)] {
            let n = s.nearest(p);
            assert!(s.vertices().iter().all(|v| n.normal.dot(&(v - n.point)) <= 1e-12), "{p}");
        }
        let wall = Shape::wall(Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0), 0.0).unwrap();
        assert_eq!(wall.nearest(Vec2::new(4.0, -2.0)).distance, 2.0);
        assert_eq!(wall.nearest(Vec2::new(13.0, 4.0)).distance, 5.0);
        let thick = Shape::wall(Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0), 1.0).unwrap();
        assert!((thick.nearest(Vec2::new(4.0, -2.0)).distance - 1.5).abs() < 1e-12);
    }

    #[test]
    fn the_closest_pair_with_a_segment_separates_the_whole_segment_from_the_shape() {
        let s = square();
        let cases = [
            (Vec2::new(-3.0, 5.0), Vec2::new(5.0, 5.0), 3.0),
            (Vec2::new(3.0, 4.0), Vec2::new(4.0, 3.0), 4.5f64.sqrt()),
            (Vec2::new(-1.0, 3.0), Vec2::new(3.0, -1.0), 0.0),
            (Vec2::new(4.0, 1.0), Vec2::new(4.0, 1.0), 2.0),
        ];
        for (a, b, want) in cases {
            match s.nearest_to_segment(a, b) {
                None => assert_eq!(want, 0.0, "{a} {b} should be apart"),
                Some(n) => {
                    assert!((n.distance - want).abs() < 1e-9, "{a} {b}: {} vs {want}", n.distance);
                    for p in [a, b, (a + b) / 2.0] {
                        assert!(n.normal.dot(&(p - n.point)) >= n.distance - 1e-9, "{p} beyond the line");
                    }
                    assert!(s.vertices().iter().all(|v| n.normal.dot(&(v - n.point)) <= 1e-9));
                }
            }
        }
        let g = Geometry { shapes: vec![s], clearance: 1.0 };
        assert_eq!(g.segment_distance(Vec2::new(-1.0, 1.0), Vec2::new(3.0, 1.0)), 0.0, "through it");
        assert_eq!(g.segment_distance(Vec2::new(-1.0, 1.0), Vec2::new(1.5, 1.0)), -0.5, "into it");
    }

    #[test]
    fn a_shape_blocks_the_sight_lines_that_cross_it_and_only_those() {
        let s = square();
        assert!(s.blocks(Vec2::new(-1.0, 1.0), Vec2::new(3.0, 1.0)));
        assert!(s.blocks(Vec2::new(1.0, 1.0), Vec2::new(1.0, 9.0)), "from inside");
        assert!(!s.blocks(Vec2::new(-1.0, 3.0), Vec2::new(3.0, 3.0)));
        assert!(!s.blocks(Vec2::new(-1.0, 1.0), Vec2::new(-0.5, 1.0)), "stops short");
        assert!(s.blocks(Vec2::new(-1.0, -1.0), Vec2::new(3.0, 3.0)), "the diagonal");
        let wall = Shape::wall(Vec2::new(0.0, -5.0), Vec2::new(0.0, 5.0), 0.0).unwrap();
        assert!(wall.blocks(Vec2::new(-1.0, 0.0), Vec2::new(1.0, 0.0)));
        assert!(!wall.blocks(Vec2::new(-1.0, 6.0), Vec2::new(1.0, 6.0)));
        assert!(!wall.blocks(Vec2::new(1.0, 0.0), Vec2::new(2.0, 0.0)));
    }

    proptest::proptest! {
        /// The bounding box only answers early: with or without it, the same answer, for a
        /// segment, a thin and a thick wall, and a polygon, against segments that touch,
        /// cross and miss them.
        #[test]
        fn the_bounding_box_never_changes_whether_a_segment_meets_a_shape(
            ax in -4.0..6.0f64, ay in -4.0..6.0f64, bx in -4.0..6.0f64, by in -4.0..6.0f64,
        ) {
            let shapes = [
                Shape::wall(Vec2::new(0.0, 0.0), Vec2::new(3.0, 1.0), 0.0).unwrap(),
                Shape::wall(Vec2::new(1.0, 2.0), Vec2::new(1.0, 4.0), 0.5).unwrap(),
                square(),
            ];
            let geometry = Geometry { shapes: shapes.to_vec(), clearance: 1.0 };
            // Integer ends often land exactly on a vertex, an edge or a box side.
            for (a, b) in [(Vec2::new(ax, ay), Vec2::new(bx, by)), (Vec2::new(ax.round(), ay.round()), Vec2::new(bx.round(), by.round()))] {
                for s in &shapes {
                    proptest::prop_assert_eq!(s.blocks(a, b), s.meets(a, b), "{:?} from {} to {}", s, a, b);
                    // The box distance bounds the true one from below.
                    let d = s.nearest_to_segment(a, b).map_or(0.0, |n| n.distance);
                    proptest::prop_assert!(s.box_distance(a, b) <= d + 1e-12, "{:?} from {} to {}", s, a, b);
                    let bound = s.box_distance(a, b);
                    for limit in [f64::NEG_INFINITY, -1.0, 0.0, 0.3, 1.0, bound, 2.5, f64::INFINITY, f64::NAN] {
                        proptest::prop_assert_eq!(s.box_apart_by(a, b, limit), bound > 0.0 && bound >= limit, "{}", limit);
                    }
                }
                // Skipping shapes by their boxes leaves the least distance as it is.
                let every = shapes
                    .iter()
                    .map(|s| s.nearest_to_segment(a, b).map_or_else(|| s.nearest(b).distance.min(0.0), |n| n.distance))
                    .fold(f64::INFINITY, f64::min);
                proptest::prop_assert_eq!(geometry.segment_distance(a, b).to_bits(), every.to_bits());
                // Below a limit, the same bits; at or above it, at least the limit.
                let nearest = shapes.iter().map(|s| s.nearest(b).distance).fold(f64::INFINITY, f64::min);
                proptest::prop_assert_eq!(geometry.distance(b).to_bits(), nearest.to_bits());
                for limit in [0.25, 0.5, 1.0, 2.0, 4.0] {
                    let below = geometry.segment_distance_below(a, b, limit);
                    if every < limit {
                        proptest::prop_assert_eq!(below.to_bits(), every.to_bits(), "limit {}", limit);
                    } else {
                        proptest::prop_assert!(below >= limit, "limit {}: {} for {}", limit, below, every);
                    }
                    let below = geometry.distance_below(b, limit);
                    if nearest < limit {
                        proptest::prop_assert_eq!(below.to_bits(), nearest.to_bits(), "limit {}", limit);
                    } else {
                        proptest::prop_assert!(below >= limit, "limit {}: {} for {}", limit, below, nearest);
                    }
                }
                // The shapes in the way of sight lines from `a` are all that block any of them.
                let targets = [b, Vec2::new(1.0, 1.0), Vec2::new(5.0, -3.0), Vec2::new(b.y, b.x)];
                let in_the_way: Vec<&Shape> = geometry.in_the_way(a, &targets).collect();
                let mut hidden = [false; 4];
                for s in &in_the_way {
                    s.hides(a, &targets, &mut hidden);
                }
                for (t, h) in targets.into_iter().zip(hidden) {
                    proptest::prop_assert_eq!(geometry.blocks(a, t), in_the_way.iter().any(|s| s.blocks(a, t)));
                    proptest::prop_assert_eq!(geometry.blocks(a, t), h, "to {}", t);
                }
            }
        }
    }
}
