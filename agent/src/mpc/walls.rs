//! The static map as constraints on the planned positions.
//!
//! Each wall and polygon is convex. For each step k and each nearby shape the
//! solver takes, at a reference plan, the closest pair between the shape and
//! the step's segment `p_{k-1} p_k`: the line through the shape's point,
//! normal to the pair, supports the shape, and the half-plane beyond it,
//! pushed out by the clearance, holds no point within the clearance of the
//! shape. Both ends of the segment are kept in it, so the whole segment is:
//! the robot cannot cut a corner or pass through a thin wall between two
//! steps. The half-planes are an inner approximation of the free space, so a
//! plan strictly inside them keeps the clearance exactly (the map is known,
//! so nothing is tightened). Solved once, the half-planes are taken again at
//! the solution and the solve continues from it: it is strictly inside the
//! new ones too (each segment is farther than the clearance from each shape),
//! so a plan can slide along a wall, round a corner or through a doorway
//! over a few rounds. The first segment starts at the robot, which may be
//! nearer a pair's line than the clearance: its end is held as far beyond
//! the line as the robot is.

use super::barrier::BarrierSolver;
use super::constraints::HalfPlanes;
use super::problem::MpcProblem;
use swarm_common::Vec2;
use swarm_common::math::{atan2, cos, sin};

/// The map's half-planes along a reference plan ([`planes`]).
pub(super) struct MapPlanes {
    /// The half-planes, slot by slot.
    pub(super) planes: Vec<HalfPlanes>,
    /// `left_out[k-1]`: the shapes a plan could reach by step k that were
    /// left out there (farther than `within` beyond the clearance).
    pub(super) left_out: Vec<Vec<usize>>,
}

impl MapPlanes {
    /// Whether each step's segment of `positions` (p_1..p_N, m) keeps
    /// `margin` (m) beyond the clearance from every shape left out at that
    /// step: a plan so far from them is not pressed against any, and their
    /// half-planes would not have moved it.
    pub(super) fn keeps_off_the_rest(&self, prob: &MpcProblem, positions: &[Vec2], margin: f64) -> bool {
        let need = prob.map.clearance + margin;
        let mut from = prob.position;
        for (&to, left_out) in positions.iter().zip(&self.left_out) {
            for &j in left_out {
                let shape = &prob.map.shapes[j];
                if !shape.box_apart_by(from, to, need)
                    && shape.nearest_to_segment(from, to).is_none_or(|n| n.distance < need)
                {
                    return false;
                }
            }
            from = to;
        }
        true
    }
}

/// The half-planes of `prob.map` along the positions `reference` (k = 1..N):
/// at each step, one per shape a plan could reach by then, and within
/// `within` (m) beyond the clearance, for the segment ending there, and the
/// next segment's. Slot j holds each step's j-th, so a step near few shapes
/// adds few inert constraints. None without a map.
pub(super) fn planes(prob: &MpcProblem, reference: &[Vec2], within: f64) -> MapPlanes {
    let map = &prob.map;
    let mut left_out = vec![Vec::new(); reference.len()];
    if map.is_empty() {
        return MapPlanes { planes: Vec::new(), left_out };
    }
    let vl = BarrierSolver::speed_limit(prob);
    let mut per_step: Vec<Vec<(Vec2, Vec2, f64)>> = vec![Vec::new(); reference.len()];
    for (j, shape) in map.shapes.iter().enumerate() {
        // A reference segment that meets the shape (a start through a wall), and every one after
        // it until the reference is back on the side it left (its start in sight of the last
        // clear segment's end, the anchor), keeps the plane of the last clear segment: the plan
        // stays on the side it was on and is never asked to tunnel through. Before any, the
        // plane at the robot itself (found when first needed: most shapes are out of reach).
        let mut plane = None;
        // A clear segment far from the shape whose pair (the plane) is only needed if a later
        // one is kept: found then.
        let mut pending: Option<(Vec2, Vec2)> = None;
        let (mut from, mut anchor) = (prob.position, prob.position);
        for (i, &to) in reference.iter().enumerate() {
            // Two plans from the same state differ at step k by at most a_max dt^2 k^2 and
            // 2 v_max k dt: a shape farther than that (plus the clearance) from the reference
            // segment cannot be reached by any plan's.
            let k = (i + 1) as f64;
            let reachable = (prob.a_max * prob.dt * prob.dt * k * k).min(2.0 * vl * k * prob.dt);
            let reach = reachable.min(within);
            // Its box that far off: clear of the shape (and, from the last clear end, in sight of
            // it), and left out.
            if anchor == from && shape.box_apart_by(from, to, map.clearance + reach) {
                if !shape.box_apart_by(from, to, map.clearance + reachable) {
                    left_out[i].push(j);
                }
                (pending, anchor) = (Some((from, to)), to);
                from = to;
                continue;
            }
            let pair = shape.nearest_to_segment(from, to).filter(|_| !shape.blocks(anchor, from));
            if let Some(p) = pair {
                (plane, anchor, pending) = (Some(p), to, None);
            }
            from = to;
            if pair.is_none_or(|p| p.distance < map.clearance + reach) {
                if let Some((a, b)) = pending.take() {
                    plane =
                        Some(shape.nearest_to_segment(a, b).expect("a segment whose box is apart from the shape's"));
                }
                let plane = *plane.get_or_insert_with(|| shape.nearest(prob.position));
                let entry = (plane.point, plane.normal, map.clearance);
                // The segment's start is step k-1's position. At k = 1 it is the robot's own,
                // fixed, and may lie nearer the line than the clearance (a reference that cut a
                // corner): the end is then held as far beyond it as the robot is, so the whole
                // first segment keeps that distance.
                if i > 0 {
                    per_step[i].push(entry);
                    per_step[i - 1].push(entry);
                } else {
                    let robot = plane.normal.dot(&(prob.position - plane.point));
                    per_step[0].push((plane.point, plane.normal, map.clearance.min(robot)));
                }
            } else if pair.is_some_and(|p| p.distance < map.clearance + reachable) {
                left_out[i].push(j);
            }
        }
    }
    let slots = per_step.iter().map(Vec::len).max().unwrap_or(0);
    let planes = (0..slots)
        .map(|j| HalfPlanes::new(per_step.iter().map(|at| at.get(j).copied()).collect(), prob.safe_distance))
        .collect();
    MapPlanes { planes, left_out }
}

/// Starts that steer round either end of the first shape the positions
/// `reference` (k = 1..N) run into, as the robot sees it: towards each of the
/// shape's outermost corners to the left and to the right of the way to where
/// the reference meets it, or wider, until the start's own rollout clears the
/// shape (a full swerve at most). None when the reference meets no shape.
pub(super) fn round_the_ends(prob: &MpcProblem, reference: &[Vec2]) -> Vec<Vec<Vec2>> {
    let mut from = prob.position;
    for &to in reference {
        if let Some(shape) = prob.map.shapes.iter().find(|s| s.blocks(from, to)) {
            let towards = to - prob.position;
            if towards.norm() < 1e-9 {
                return Vec::new();
            }
            let ahead = towards.normalize();
            // Each corner's bearing from the way, anticlockwise positive.
            let bearing = |v: &Vec2| {
                let r = v - prob.position;
                atan2(ahead.perp(&r), ahead.dot(&r))
            };
            let bearings: Vec<f64> = shape.vertices().iter().map(bearing).collect();
            let widest = [
                bearings.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                bearings.iter().copied().fold(f64::INFINITY, f64::min),
            ];
            let clears = |u: &[Vec2]| {
                let (ps, _) = prob.rollout(u);
                let mut from = prob.position;
                ps.iter().all(|&to| {
                    let clear = shape.nearest_to_segment(from, to).is_some_and(|n| n.distance > prob.map.clearance);
                    from = to;
                    clear
                })
            };
            return widest
                .into_iter()
                .zip([1.0, -1.0])
                .map(|(corner, side)| {
                    let mut start = Vec::new();
                    for wider in WIDER_DEG {
                        let angle = corner + side * wider.to_radians();
                        let (c, s) = (cos(angle), sin(angle));
                        let dir = Vec2::new(c * ahead.x - s * ahead.y, s * ahead.x + c * ahead.y);
                        start = super::robust::steering_controls(prob, dir);
                        if clears(&start) {
                            break;
                        }
                    }
                    start
                })
                .collect();
        }
        from = to;
    }
    Vec::new()
}

/// How much wider than a shape's outermost corner (degrees) a start round its
/// end steers, tried in order until its rollout clears the shape.
const WIDER_DEG: [f64; 6] = [5.0, 15.0, 30.0, 45.0, 60.0, 90.0];

/// How far beyond the clearance from a reference segment (m) a solve first
/// takes the shapes a plan could reach: with a horizon of 2 s at 40 m/s every
/// shape within 160 m could be, and each adds two half-planes per step. A
/// plan that comes within `NEAR_M / 2` beyond the clearance of a shape so
/// left out is solved again with all of them ([`super::solve_multi_start`]):
/// pressed against a shape the solve did not see, it may be caught on the
/// wrong side of it (a far shape's plane, taken at its closest pair with the
/// reference, says which way round its end the plan may go).
pub(super) const NEAR_M: f64 = 10.0;

/// Most rounds of half-planes a solve takes: after the first, each continues
/// from the last round's plan with the half-planes taken there.
pub(super) const ROUNDS: usize = 4;

/// A round that moves no planned position farther than this (m) ends the rounds.
pub(super) const SETTLED_M: f64 = 1e-3;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::testing::problem;
    use crate::mpc::{BarrierSettings, GoalCost, SolveStatus, solve_multi_start};
    use std::sync::Arc;
    use swarm_common::map::{Geometry, Shape};

    fn with_map(shapes: Vec<Shape>, clearance: f64) -> MpcProblem {
        // The obstacle far away: only the map matters.
        let mut prob = problem(1.0, Vec2::new(0.0, 900.0), Vec2::zeros(), 1.0);
        prob.position = Vec2::new(0.0, 0.0);
        prob.velocity = Vec2::new(20.0, 0.0);
        prob.map = Arc::new(Geometry { shapes, clearance });
        prob
    }

    /// Drives `prob`'s robot towards `goal` for `steps` closed-loop steps; the end position and
    /// the least distance from any planned position to the map.
    fn drive(prob: &MpcProblem, goal: Vec2, steps: usize) -> (Vec2, f64) {
        let goal = GoalCost { goal };
        let solver = crate::mpc::BarrierSolver::new(BarrierSettings::default());
        let mut warm: Option<Vec<Vec2>> = None;
        let (mut p, mut v) = (prob.position, prob.velocity);
        let mut least = f64::INFINITY;
        for _ in 0..steps {
            let step = MpcProblem { position: p, velocity: v, ..prob.clone() };
            let sol = solve_multi_start(&solver, &step, &goal, warm.as_deref());
            assert_ne!(sol.status, SolveStatus::Infeasible, "at {p}: {sol:?}");
            assert_eq!(sol.max_violation, 0.0, "at {p}: {sol:?}");
            least = sol.positions.iter().map(|q| prob.map.distance(*q)).fold(least, f64::min);
            let next = swarm_common::motion::double_integrator(p, v, sol.controls[0], step.dt);
            assert!(!prob.map.blocks(p, next.0), "the step from {p} to {} crosses the map", next.0);
            (p, v) = next;
            warm = Some(crate::mpc::shift(&sol.controls));
        }
        (p, least)
    }

    #[test]
    fn a_plan_keeps_the_clearance_from_a_wall_across_its_way_and_goes_round_its_end() {
        // A wall across the straight line to the goal (at y = 8.3 where they cross), its upper
        // end at y = 10: the plan slides up along it and round its end. (A local planner cannot
        // find its way round a wall square across its way: the cost falls off to neither side.)
        let wall = Shape::wall(Vec2::new(40.0, -60.0), Vec2::new(40.0, 10.0), 1.0).unwrap();
        let (end, least) = drive(&with_map(vec![wall], 2.0), Vec2::new(120.0, 25.0), 60);
        assert!(least >= 2.0 - 1e-9, "a planned position came {least} m from the wall");
        assert!(end.x > 60.0, "the robot got past the wall: at {end}");
    }

    #[test]
    fn a_cold_plan_goes_round_the_end_of_a_wall_across_its_way() {
        // At 30 m/s straight at a wall whose upper end is 6 m above the way, the goal far beyond:
        // a plan round the end passes the wall within the horizon. From the straight start
        // the plane of the wall's face held the plan on the near side; the start round the
        // end finds it in one solve.
        let wall = Shape::wall(Vec2::new(40.0, -30.0), Vec2::new(40.0, 6.0), 1.0).unwrap();
        let mut prob = with_map(vec![wall], 1.0);
        prob.velocity = Vec2::new(30.0, 0.0);
        let solver = crate::mpc::BarrierSolver::new(BarrierSettings::default());
        let sol = solve_multi_start(&solver, &prob, &GoalCost { goal: Vec2::new(300.0, 0.0) }, None);
        assert_eq!(sol.max_violation, 0.0, "{sol:?}");
        let last = sol.positions[prob.horizon() - 1];
        assert!(last.x > 45.0, "the plan passes the wall: it ends at {last}");
    }

    #[test]
    fn a_plan_passes_a_doorway_it_is_not_aimed_at() {
        // Two thin walls at x = 40 with a 6 m doorway at y in (-3, 3); the straight line to the
        // goal meets the lower wall 2.6 m below the doorway, and the clearance leaves 4 m of it.
        let below = Shape::wall(Vec2::new(40.0, -60.0), Vec2::new(40.0, -3.0), 0.0).unwrap();
        let above = Shape::wall(Vec2::new(40.0, 3.0), Vec2::new(40.0, 60.0), 0.0).unwrap();
        let mut prob = with_map(vec![below, above], 1.0);
        prob.position = Vec2::new(0.0, -12.0);
        let (end, least) = drive(&prob, Vec2::new(120.0, 12.0), 60);
        assert!(least >= 1.0 - 1e-9, "a planned position came {least} m from a wall");
        assert!(end.x > 60.0, "the robot got through the doorway: at {end}");
    }

    #[test]
    fn when_no_plan_keeps_the_obstacle_off_the_fallback_still_keeps_the_map() {
        // The obstacle 3 m behind and chasing faster than the robot can flee within the
        // horizon: no plan keeps D, so the soft fallback runs. Fleeing it, and the goal beyond,
        // lead into a wall 8 m ahead; the fallback relaxes the obstacle, never the map.
        let wall = Shape::wall(Vec2::new(-50.0, 8.0), Vec2::new(50.0, 8.0), 0.0).unwrap();
        let mut prob = with_map(vec![wall], 1.0);
        prob.velocity = Vec2::new(0.0, 10.0);
        for (k, o) in prob.obstacle.iter_mut().enumerate() {
            o.mean = Vec2::new(0.0, -3.0 + 12.0 * (k + 1) as f64 * prob.dt);
            o.cov = swarm_common::Mat2::identity() * 0.1;
        }
        for max_newton_iterations in [15, 60, 400] {
            let solver =
                crate::mpc::BarrierSolver::new(BarrierSettings { max_newton_iterations, ..BarrierSettings::default() });
            let sol = solve_multi_start(&solver, &prob, &GoalCost { goal: Vec2::new(0.0, 60.0) }, None);
            assert!(sol.max_violation > 0.0, "the obstacle cannot be kept off: {sol:?}");
            let mut from = prob.position;
            for (k, &to) in sol.positions.iter().enumerate() {
                let d = prob.map.segment_distance(from, to);
                assert!(d >= 1.0 - 1e-9, "cap {max_newton_iterations}: step {} passes {d} m from the wall", k + 1);
                from = to;
            }
        }
    }

    #[test]
    fn walls_no_plan_comes_near_leave_the_solve_as_without_them_iterations_and_all() {
        // The paper's encounter, and the same with walls 40 m either side of the way that no
        // plan comes within `NEAR_M` of: no half-plane is taken, and a round of them would only
        // retrace Phase II's way to the same plan (it did, at twice the Newton iterations).
        let open = problem(1.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
        let walls = [40.0, -40.0].map(|y| Shape::wall(Vec2::new(0.0, y), Vec2::new(150.0, y), 0.3).unwrap());
        let walled = MpcProblem { map: Arc::new(Geometry { shapes: walls.to_vec(), clearance: 1.0 }), ..open.clone() };
        let solver = crate::mpc::BarrierSolver::new(BarrierSettings::default());
        let goal = GoalCost { goal: Vec2::zeros() };
        let bits = |sol: &crate::mpc::MpcSolution| {
            sol.controls.iter().flat_map(|u| [u.x.to_bits(), u.y.to_bits()]).collect::<Vec<_>>()
        };
        // Warm: with no previous plan a map also brings the heading starts (`solve_multi_start`).
        let warm = crate::mpc::shift(&solve_multi_start(&solver, &open, &goal, None).controls);
        let a = solve_multi_start(&solver, &open, &goal, Some(&warm));
        let b = solve_multi_start(&solver, &walled, &goal, Some(&warm));
        assert_eq!(b.status, SolveStatus::Optimal);
        assert!(planes(&walled, &b.positions, NEAR_M).planes.is_empty(), "the plan comes near a wall");
        assert_eq!(bits(&a), bits(&b), "the walls moved the plan");
        assert_eq!(a.iterations, b.iterations, "Newton iterations");
    }

    #[test]
    fn without_a_map_no_planes_and_with_one_only_reachable_shapes() {
        let far = Shape::wall(Vec2::new(5000.0, 0.0), Vec2::new(5000.0, 10.0), 0.0).unwrap();
        let near = Shape::wall(Vec2::new(30.0, -5.0), Vec2::new(30.0, 5.0), 0.0).unwrap();
        let prob = with_map(vec![far, near.clone()], 1.0);
        let (ps, _) = prob.rollout(&vec![Vec2::zeros(); prob.horizon()]);
        // Two slots: the near wall's plane of the segment ending at a step, and of the next.
        assert_eq!(planes(&prob, &ps, f64::INFINITY).planes.len(), 2, "only the near wall");
        assert_eq!(planes(&with_map(vec![near], 1.0), &ps, f64::INFINITY).planes.len(), 2);
        assert!(super::planes(&problem(1.0, Vec2::zeros(), Vec2::zeros(), 1.0), &ps, f64::INFINITY).planes.is_empty());
    }
}
