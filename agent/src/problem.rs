//! One main-robot MPC instance as JSON: the input of `swarm mpc`, for
//! offline debugging, tuning and comparison with other NLP solvers, and what
//! a run writes for the steps `output.mpc_steps` names (`DIR/mpc/step-N.json`),
//! so a closed-loop step can be taken out and solved again, bit for bit.
//! Likewise one observer's planning instance ([`PlanJson`]): the input of
//! `swarm plan`, written for the steps `output.planner_steps` names
//! (`DIR/planner/step-N-robot-K.json`).

use crate::filter::State;
use crate::info::InformationPlanner;
use crate::mpc::{
    BarrierSettings, BarrierSolver, GoalCost, Margin, MpcProblem, ObstaclePrediction, OtherObstacle, PassingSide,
    SolveStatus, solve_multi_start,
};
use serde::{Deserialize, Serialize};
use swarm_common::config::{Mpc, RealRange, Tightening};
use swarm_common::map::{Geometry, Shape};
use swarm_common::sensor::{FieldOfView, SensorModel};
use swarm_common::{Mat2, Vec2};

/// The obstacle forecast at one horizon step.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleJson {
    /// Mean position, m.
    pub mean: [f64; 2],
    /// Position covariance, m^2 (symmetric positive semidefinite).
    pub cov: [[f64; 2]; 2],
}

/// A further obstacle of the instance: its own D and forecast.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OtherObstacleJson {
    /// Safety distance D from it, m.
    pub safe_distance: f64,
    /// Forecast for k = 1..N.
    pub obstacle: Vec<ObstacleJson>,
}

/// The static map of an instance: the shapes the plan keeps `clearance`
/// from, each as its vertices (m): two for a segment, three or more for a
/// strictly convex polygon. A run writes them as the solver saw them, so
/// the bits of a wall's corners survive.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapJson {
    /// Distance kept from every shape, m.
    pub clearance: f64,
    /// The shapes' vertices.
    pub shapes: Vec<Vec<[f64; 2]>>,
}

impl MapJson {
    fn of(map: &Geometry) -> Option<Self> {
        (!map.is_empty()).then(|| MapJson {
            clearance: map.clearance,
            shapes: map.shapes.iter().map(|s| s.vertices().iter().map(|v| [v.x, v.y]).collect()).collect(),
        })
    }

    /// The shape `i` describes, if it is one.
    fn shape(points: &[[f64; 2]]) -> Option<Shape> {
        let vs: Vec<Vec2> = points.iter().map(|&p| Vec2::from(p)).collect();
        match vs.as_slice() {
            [a, b] => Shape::wall(*a, *b, 0.0),
            _ => Shape::polygon(&vs),
        }
    }

    fn geometry(&self) -> Geometry {
        Geometry { shapes: self.shapes.iter().filter_map(|s| Self::shape(s)).collect(), clearance: self.clearance }
    }
}

/// Input of `swarm mpc --problem FILE.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProblemJson {
    /// Time step, s.
    pub dt: f64,
    /// Horizon N, steps.
    pub horizon: usize,
    /// Safety distance D, m.
    pub safe_distance: f64,
    /// Robustness factor alpha (with the sigma tightening).
    pub alpha: f64,
    /// `sigma` (the default: alpha standard deviations) or `chance` (`risk`).
    #[serde(default)]
    pub tightening: Tightening,
    /// With `tightening = "chance"`: the accepted collision probability over
    /// the horizon (default `mpc.risk`'s, 0.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub risk: Option<f64>,
    /// Speed limit, m/s.
    pub v_max: f64,
    /// Acceleration limit, m/s^2.
    pub a_max: f64,
    /// Goal, m.
    pub goal: [f64; 2],
    /// Current position, m.
    pub position: [f64; 2],
    /// Current velocity, m/s.
    pub velocity: [f64; 2],
    /// Forecast for k = 1..N (with several obstacles, the one the
    /// passing-class search works on).
    pub obstacle: Vec<ObstacleJson>,
    /// Every further obstacle (none: the paper's one).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub others: Vec<OtherObstacleJson>,
    /// The static map (none: an open plane).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<MapJson>,
    /// Initial guess u_0..u_{N-1}, m/s^2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<Vec<[f64; 2]>>,
    /// Newton iteration cap (default `mpc.max_newton_iterations`'s, 400).
    #[serde(default)]
    pub max_newton_iterations: Option<usize>,
    /// Relative duality-gap tolerance (default `mpc.gap_tolerance`'s, 1e-6).
    #[serde(default)]
    pub gap_tolerance: Option<f64>,
}

/// Output of `swarm mpc`.
#[derive(Debug, Clone, Serialize)]
pub struct SolutionJson {
    /// optimal, iteration_limit or infeasible.
    pub status: SolveStatus,
    /// u_0..u_{N-1}, m/s^2.
    pub controls: Vec<[f64; 2]>,
    /// p_1..p_N, m.
    pub positions: Vec<[f64; 2]>,
    /// sum_k |p_k - goal|^2, m^2.
    pub cost: f64,
    /// Largest constraint violation in problem units (0 when feasible).
    pub max_violation: f64,
    /// Newton iterations.
    pub iterations: usize,
    /// The side of the obstacle the plan passes on: front, behind, left, right or none.
    pub passing: PassingSide,
    /// Solve wall time, us.
    pub solve_us: f64,
}

impl ProblemJson {
    /// Checks sizes and ranges (those of the scenario's `[mpc]` settings, but
    /// the horizon's); each message names the field.
    pub fn validate(&self) -> Result<(), Vec<String>> {
        let mut errs = Vec::new();
        // The message of a value outside its setting's range, if it is.
        let outside = |name: &str, v: f64, range: RealRange| {
            (!range.contains(v)).then(|| format!("{name} = {v}: expected {}", range.expected_finite()))
        };
        errs.extend(outside("dt", self.dt, RealRange::Positive));
        errs.extend(outside("safe_distance", self.safe_distance, Mpc::SAFE_DISTANCE.range));
        errs.extend(outside("v_max", self.v_max, Mpc::V_MAX.range));
        errs.extend(outside("a_max", self.a_max, Mpc::A_MAX.range));
        errs.extend(outside("alpha", self.alpha, Mpc::ALPHA.range));
        if let Some(r) = self.risk {
            errs.extend(outside("risk", r, Mpc::RISK.range));
            if self.tightening != Tightening::Chance {
                errs.push(format!("risk = {r}: only used with \"tightening\": \"chance\""));
            }
        }
        if let Some(g) = self.gap_tolerance {
            errs.extend(outside("gap_tolerance", g, Mpc::GAP_TOLERANCE.range));
        }
        let iterations = Mpc::MAX_NEWTON_ITERATIONS;
        if let Some(n) = self.max_newton_iterations
            && !iterations.contains(n)
        {
            errs.push(format!(
                "max_newton_iterations = {n}: expected an integer in {}..={}",
                iterations.min, iterations.max
            ));
        }
        // Offline instances are not sent in plan messages, so their horizon may pass the scenario's cap.
        if self.horizon == 0 || self.horizon > 1000 {
            errs.push(format!("horizon = {}: expected an integer in 1..=1000", self.horizon));
        }
        if !self.obstacle.is_empty() && self.obstacle.len() != self.horizon {
            errs.push(format!(
                "obstacle: {} entries, expected one per step k = 1..horizon ({}), or none",
                self.obstacle.len(),
                self.horizon
            ));
        }
        for (name, v) in [("goal", self.goal), ("position", self.position), ("velocity", self.velocity)] {
            if !v.iter().all(|x| x.is_finite()) {
                errs.push(format!("{name} = {v:?}: expected finite numbers"));
            }
        }
        let forecasts = std::iter::once(("obstacle".to_string(), &self.obstacle))
            .chain(self.others.iter().enumerate().map(|(i, o)| (format!("others[{i}].obstacle"), &o.obstacle)));
        for (at, forecast) in forecasts {
            for (k, o) in forecast.iter().enumerate() {
                let c = o.cov;
                let finite = o.mean.iter().chain(c.iter().flatten()).all(|x| x.is_finite());
                let psd = c[0][0] >= 0.0 && c[1][1] >= 0.0 && c[0][0] * c[1][1] - c[0][1] * c[1][0] >= -1e-12;
                if !finite || (c[0][1] - c[1][0]).abs() > 1e-9 * (1.0 + c[0][1].abs()) || !psd {
                    errs.push(format!("{at}[{k}]: expected a finite mean and a symmetric positive semidefinite cov"));
                }
            }
        }
        for (i, o) in self.others.iter().enumerate() {
            errs.extend(outside(&format!("others[{i}].safe_distance"), o.safe_distance, Mpc::SAFE_DISTANCE.range));
            if o.obstacle.len() != self.horizon {
                errs.push(format!(
                    "others[{i}].obstacle: {} entries, expected one per step k = 1..horizon ({})",
                    o.obstacle.len(),
                    self.horizon
                ));
            }
        }
        if let Some(m) = &self.map {
            errs.extend(outside("map.clearance", m.clearance, RealRange::NonNegative));
            for (i, s) in m.shapes.iter().enumerate() {
                if !s.iter().flatten().all(|x| x.is_finite()) || MapJson::shape(s).is_none() {
                    errs.push(format!(
                        "map.shapes[{i}] = {s:?}: expected two different points (a segment) or the corners of a strictly convex polygon"
                    ));
                }
            }
        }
        if let Some(w) = &self.warm_start
            && w.len() != self.horizon
        {
            errs.push(format!("warm_start: {} entries, expected horizon = {}", w.len(), self.horizon));
        }
        if errs.is_empty() { Ok(()) } else { Err(errs) }
    }

    /// The instance a controller with `settings` solves when it plans from
    /// `prob` towards `goal`, offered `warm` as its start.
    pub fn of(prob: &MpcProblem, goal: Vec2, warm: Option<&[Vec2]>, settings: BarrierSettings) -> Self {
        let (tightening, alpha, risk) = match prob.margin {
            Margin::Sigma { alpha } => (Tightening::Sigma, alpha, None),
            Margin::Chance { risk } => (Tightening::Chance, 0.0, Some(risk)),
        };
        ProblemJson {
            dt: prob.dt,
            horizon: prob.horizon(),
            safe_distance: prob.safe_distance,
            alpha,
            tightening,
            risk,
            v_max: prob.v_max,
            a_max: prob.a_max,
            goal: [goal.x, goal.y],
            position: [prob.position.x, prob.position.y],
            velocity: [prob.velocity.x, prob.velocity.y],
            obstacle: forecast_json(&prob.obstacle),
            others: prob
                .others
                .iter()
                .map(|o| OtherObstacleJson { safe_distance: o.safe_distance, obstacle: forecast_json(&o.forecast) })
                .collect(),
            map: MapJson::of(&prob.map),
            warm_start: warm.map(|w| w.iter().map(|u| [u.x, u.y]).collect()),
            max_newton_iterations: Some(settings.max_newton_iterations),
            gap_tolerance: Some(settings.gap_tolerance),
        }
    }

    /// The MPC instance the file describes (its warm start and caps aside).
    pub fn problem(&self) -> MpcProblem {
        let v = |a: [f64; 2]| Vec2::new(a[0], a[1]);
        MpcProblem {
            horizon: self.horizon,
            dt: self.dt,
            safe_distance: self.safe_distance,
            margin: match self.tightening {
                Tightening::Sigma => Margin::Sigma { alpha: self.alpha },
                Tightening::Chance => Margin::Chance { risk: self.risk.unwrap_or(Mpc::RISK.default) },
            },
            v_max: self.v_max,
            a_max: self.a_max,
            position: v(self.position),
            velocity: v(self.velocity),
            obstacle: forecast_of(&self.obstacle),
            others: self
                .others
                .iter()
                .map(|o| OtherObstacle { safe_distance: o.safe_distance, forecast: forecast_of(&o.obstacle) })
                .collect(),
            map: self.map.as_ref().map_or_else(Default::default, |m| std::sync::Arc::new(m.geometry())),
        }
    }

    /// `defaults` with the file's caps where it gives them.
    fn settings(&self, defaults: BarrierSettings) -> BarrierSettings {
        BarrierSettings {
            max_newton_iterations: self.max_newton_iterations.unwrap_or(defaults.max_newton_iterations),
            gap_tolerance: self.gap_tolerance.unwrap_or(defaults.gap_tolerance),
            ..defaults
        }
    }

    /// The warm start, if the file gives one.
    fn warm(&self) -> Option<Vec<Vec2>> {
        self.warm_start.as_ref().map(|w| w.iter().map(|&a| Vec2::from(a)).collect())
    }

    /// Solves the instance.
    pub fn solve(&self) -> SolutionJson {
        let prob = self.problem();
        let solver = BarrierSolver::new(self.settings(BarrierSettings::default()));
        let warm = self.warm();
        let started = std::time::Instant::now();
        let sol = solve_multi_start(&solver, &prob, &GoalCost { goal: Vec2::from(self.goal) }, warm.as_deref());
        SolutionJson::of(&sol, started.elapsed().as_secs_f64() * 1e6)
    }
}

impl SolutionJson {
    fn of(sol: &crate::mpc::MpcSolution, solve_us: f64) -> Self {
        SolutionJson {
            status: sol.status,
            controls: sol.controls.iter().map(|u| [u.x, u.y]).collect(),
            positions: sol.positions.iter().map(|p| [p.x, p.y]).collect(),
            cost: sol.cost,
            max_violation: sol.max_violation,
            iterations: sol.iterations,
            passing: sol.passing,
            solve_us,
        }
    }
}

/// A peer's plan an observer plans jointly with: that robot's sensor and
/// where it will measure at horizon steps k = 1.. (the last entry holds on).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PeerPlanJson {
    /// The peer's sensor.
    pub sensor: SensorModel,
    /// Its planned positions from horizon step 1 on, m.
    pub positions: Vec<[f64; 2]>,
}

/// Input of `swarm plan --problem FILE.json`: one observer's planning
/// instance, as `output.planner_steps` writes it.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanJson {
    /// The constraints every plan keeps, with the observer's own position and
    /// velocity; `goal` is unused (an observer seeks information), `warm_start` is
    /// the planner's last plan shifted by a step, and the caps are the planner's.
    pub problem: ProblemJson,
    /// The observer's sensor.
    pub sensor: SensorModel,
    /// What that sensor reads (default: everything, unoccluded).
    #[serde(default)]
    pub field_of_view: FieldOfView,
    /// For each obstacle seen, in the problem's order, the equally weighted
    /// hypotheses of its state `[x, y, vx, vy]` (m, m/s) the information is estimated from.
    pub hypotheses: Vec<Vec<[f64; 4]>>,
    /// What each obstacle's information counts for (`planner.target_weighting = "risk"`; none: 1 each).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<Vec<f64>>,
    /// The peers' plans (`planner.coordination = "joint"`; none: planned alone).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub peers: Vec<PeerPlanJson>,
    /// For tracks (unlabelled readings): each target's existence information per
    /// reading in view, nats (none: obstacles known to exist).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub existence_information: Option<Vec<f64>>,
}

/// Most hypotheses of one obstacle in a `swarm plan` file (the cost is O(M^2) per evaluation).
const MAX_HYPOTHESES: usize = 10_000;

impl PlanJson {
    /// The instance `planner` solves when it plans from `prob` with `targets`, `weights`,
    /// `existence` (tracks' existence information) and `peers`.
    pub fn of(
        planner: &InformationPlanner,
        prob: &MpcProblem,
        targets: &[Vec<State>],
        weights: Option<&[f64]>,
        existence: Option<&[f64]>,
        peers: &[(SensorModel, Vec<Vec2>)],
    ) -> Self {
        PlanJson {
            existence_information: existence.map(<[f64]>::to_vec),
            problem: ProblemJson::of(prob, prob.position, planner.warm_start(), planner.settings()),
            sensor: planner.model(),
            field_of_view: planner.field_of_view(),
            hypotheses: targets.to_vec(),
            weights: weights.map(<[f64]>::to_vec),
            peers: peers
                .iter()
                .map(|(sensor, ps)| PeerPlanJson {
                    sensor: *sensor,
                    positions: ps.iter().map(|p| [p.x, p.y]).collect(),
                })
                .collect(),
        }
    }

    /// Checks sizes and ranges; each message names the field.
    pub fn validate(&self) -> Result<(), Vec<String>> {
        let mut errs: Vec<String> =
            self.problem.validate().err().unwrap_or_default().into_iter().map(|e| format!("problem.{e}")).collect();
        let mut sensor = |at: &str, s: &SensorModel| {
            for (name, v) in [("sigma_d", s.sigma_d), ("sigma_b", s.sigma_b)] {
                if !(v.is_finite() && v > 0.0) {
                    errs.push(format!("{at}.{name} = {v}: expected a finite number > 0"));
                }
            }
        };
        sensor("sensor", &self.sensor);
        for (i, p) in self.peers.iter().enumerate() {
            sensor(&format!("peers[{i}].sensor"), &p.sensor);
        }
        let r = self.field_of_view.range_m;
        if !(r.is_finite() && r >= 0.0) {
            errs.push(format!("field_of_view.range_m = {r}: expected a finite number >= 0 (0: unlimited)"));
        }
        for (j, h) in self.hypotheses.iter().enumerate() {
            if h.is_empty() || h.len() > MAX_HYPOTHESES {
                errs.push(format!("hypotheses[{j}]: {} entries, expected 1..={MAX_HYPOTHESES}", h.len()));
            }
            if let Some(i) = h.iter().position(|s| !s.iter().all(|x| x.is_finite())) {
                errs.push(format!("hypotheses[{j}][{i}] = {:?}: expected finite numbers", h[i]));
            }
        }
        if let Some(e) = &self.existence_information {
            if e.len() != self.hypotheses.len() {
                errs.push(format!(
                    "existence_information: {} entries, expected one per target of hypotheses ({})",
                    e.len(),
                    self.hypotheses.len()
                ));
            }
            if let Some((j, v)) = e.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v >= 0.0)) {
                errs.push(format!("existence_information[{j}] = {v}: expected a finite number >= 0 (nats)"));
            }
        }
        if let Some(w) = &self.weights {
            if w.len() != self.hypotheses.len() {
                errs.push(format!(
                    "weights: {} entries, expected one per obstacle of hypotheses ({})",
                    w.len(),
                    self.hypotheses.len()
                ));
            }
            if let Some((j, v)) = w.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v >= 0.0)) {
                errs.push(format!("weights[{j}] = {v}: expected a finite number >= 0"));
            }
        }
        for (i, p) in self.peers.iter().enumerate() {
            if p.positions.is_empty() || !p.positions.iter().flatten().all(|x| x.is_finite()) {
                errs.push(format!("peers[{i}].positions: expected at least one position of finite numbers"));
            }
        }
        if errs.is_empty() { Ok(()) } else { Err(errs) }
    }

    /// Solves the instance as the run's planner did: cost is minus the plan's summed
    /// (weighted) mutual information, nats.
    pub fn solve(&self) -> SolutionJson {
        let prob = self.problem.problem();
        let mi_particles = self.hypotheses.iter().map(Vec::len).max().unwrap_or(0);
        let settings = self
            .problem
            .settings(InformationPlanner::settings_for(swarm_common::config::Planner::default().max_iterations));
        let mut planner = InformationPlanner::with_settings(self.sensor, self.field_of_view, mi_particles, settings);
        planner.set_warm_start(self.problem.warm());
        let peers: Vec<(SensorModel, Vec<Vec2>)> =
            self.peers.iter().map(|p| (p.sensor, p.positions.iter().map(|&q| Vec2::from(q)).collect())).collect();
        let started = std::time::Instant::now();
        let sol = planner.plan_tracks(
            &prob,
            &self.hypotheses,
            self.weights.as_deref(),
            self.existence_information.as_deref(),
            &peers,
        );
        SolutionJson::of(&sol, started.elapsed().as_secs_f64() * 1e6)
    }
}

fn forecast_json(forecast: &[ObstaclePrediction]) -> Vec<ObstacleJson> {
    forecast
        .iter()
        .map(|o| ObstacleJson { mean: [o.mean.x, o.mean.y], cov: [[o.cov.m11, o.cov.m12], [o.cov.m21, o.cov.m22]] })
        .collect()
}

fn forecast_of(forecast: &[ObstacleJson]) -> Vec<ObstaclePrediction> {
    forecast
        .iter()
        .map(|o| ObstaclePrediction {
            mean: Vec2::new(o.mean[0], o.mean[1]),
            cov: Mat2::new(o.cov[0][0], o.cov[0][1], o.cov[1][0], o.cov[1][1]),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn instance() -> ProblemJson {
        serde_json::from_str(include_str!("../../tests/data/far-horizon-spread.json")).unwrap()
    }

    #[test]
    fn out_of_range_fields_are_named_with_their_range() {
        assert_eq!(instance().validate(), Ok(()));
        let mut p = instance();
        (p.dt, p.safe_distance, p.v_max, p.a_max, p.alpha) = (0.0, -1.0, f64::NAN, f64::INFINITY, -0.5);
        (p.risk, p.gap_tolerance, p.max_newton_iterations) = (Some(0.6), Some(0.0), Some(0));
        let errs = p.validate().unwrap_err();
        let want = [
            "dt = 0: expected a finite number > 0",
            "safe_distance = -1: expected a finite number > 0",
            "v_max = NaN: expected a finite number > 0",
            "a_max = inf: expected a finite number > 0",
            "alpha = -0.5: expected a finite number >= 0",
            "risk = 0.6: expected a probability in (0, 0.5]",
            "risk = 0.6: only used with \"tightening\": \"chance\"",
            "gap_tolerance = 0: expected a number in 1e-12..=1",
            "max_newton_iterations = 0: expected an integer in 1..=100000",
        ];
        assert_eq!(errs, want);
        // The scenario's range: a relative tolerance above 1 is refused as in `[mpc]`.
        p = ProblemJson { gap_tolerance: Some(2.0), ..instance() };
        assert_eq!(p.validate().unwrap_err(), ["gap_tolerance = 2: expected a number in 1e-12..=1"]);
    }

    #[test]
    fn unset_caps_default_to_the_scenarios() {
        let p = ProblemJson { max_newton_iterations: None, gap_tolerance: None, ..instance() };
        let capped = ProblemJson { max_newton_iterations: Some(400), gap_tolerance: Some(1e-6), ..instance() };
        let (a, b) = (p.solve(), capped.solve());
        assert_eq!((a.status, a.iterations, a.controls, a.cost), (b.status, b.iterations, b.controls, b.cost));
    }
}
