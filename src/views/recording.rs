//! `run.mcap`: a run as a robotics recording, opt-in (`output.mcap = true`
//! or `swarm run --mcap`).
//!
//! Written with the Foxglove SDK's MCAP writer and its well-known schemas
//! (Protobuf), so Foxglove shows the scene without configuration. Like the
//! replay page it is made from the run directory alone, after the run.
//! Every message's log time is the simulated time of its step (t = step * dt,
//! from 0), never the wall clock, so the file is the same for the same run.
//!
//! | topic | schema | per step |
//! |---|---|---|
//! | `/scene` | `foxglove.SceneUpdate` | each obstacle with its safety circle D, robots, each robot's estimate of each obstacle (2-sigma ellipse), plans, the step's messages |
//! | `/truth/obstacle`, `/truth/robot<K>` | `foxglove.PoseInFrame` | true position, heading along the velocity |
//! | `/estimate/robot<K>` | `swarm.Estimate` (JSON) | the robot's obstacle estimate: mean (px, py, vx, vy) and position covariance |
//! | `/plan/robot<K>` | `foxglove.PosesInFrame` | the robot's planned positions over its horizon |
//! | `/particles` | `foxglove.SceneUpdate` | the main robot's particles, at the steps that logged them |
//! | `/comm` | `swarm.LinkEvents` (JSON) | every message's fate: delivered on time, delayed, dropped, too late |
//! | `/points/obstacle` | `foxglove.PointCloud` | the obstacles' true positions, obstacle 0 first: 1 point each |
//! | `/points/robots` | `foxglove.PointCloud` | the robots' true positions, robot 0 first (a lost robot left out) |
//! | `/points/estimate` | `foxglove.PointCloud` | the main robot's estimate of each obstacle it has seen, obstacle 0 first: its mean, then 48 points on its 2-sigma ellipse (none at the final state) |
//! | `/points/plan/robot<K>` | `foxglove.PointCloud` | the robot's planned positions over its horizon (none at the final state or once lost) |
//!
//! With a map (`[map]` of the scenario), two more topics hold it, once, at t = 0:
//!
//! | topic | schema | at t = 0 |
//! |---|---|---|
//! | `/map` | `foxglove.SceneUpdate` | entity `map`, which never expires: each polygon (a wall with a thickness is a rectangle) as grey triangles with its outline, each wall of no thickness as a line |
//! | `/points/map` | `foxglove.PointCloud` | points along every shape's outline, [`MAP_POINT_SPACING`] apart at most, grey |
//!
//! A viewer keeps the latest message of each topic (Foxglove also fetches it when seeking), so
//! the map stays drawn throughout. A recording without a map has neither topic.
//!
//! The `/points/...` channels are there for viewers that draw no `SceneUpdate`: Rerun's MCAP
//! loader makes `Points3D` of a `PointCloud` (packed `x, y, z` float32, `red, green, blue,
//! alpha` uint8, coloured as in `/scene`), but of `PoseInFrame` and `PosesInFrame` only
//! `InstancePoses3D` (poses with no geometry), of `SceneUpdate` a reflected message and of
//! the JSON channels raw bytes. Each is written at every state (an empty cloud where there
//! is nothing), so a viewer that keeps the latest message shows exactly the current step.
//!
//! With several obstacles the scene's entities are `obstacle/<J>` and `estimate/<K>/<J>`
//! (robot K's of obstacle J), and the per-obstacle topics `/truth/obstacle<J>` and
//! `/estimate/robot<K>/obstacle<J>` take the place of `/truth/obstacle` and `/estimate/robot<K>`.
//!
//! Metadata records: `scenario` (the resolved `scenario.toml`, name, seed)
//! and `summary` (`summary.json` without its timings).

use crate::rundir::{Entity, RunDir, Table, exact_positions, lost_robots, map_outlines, num, obstacle_name};
use anyhow::{Context, Result};
use foxglove::messages::{
    Color, LinePrimitive, PackedElementField, PointCloud, Pose, PoseInFrame, PosesInFrame, Quaternion, SceneEntity,
    SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, TriangleListPrimitive, Vector3, line_primitive,
    packed_element_field::NumericType,
};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;
use swarm_common::comm::{Fate, replay_link_events};
use swarm_common::math::{atan2, cos, hypot, sin, sin_cos};

/// The frame every pose is in.
const FRAME: &str = "world";

/// The fate's name in `/comm` (and its colour in `/scene`).
fn fate_name(f: Fate) -> &'static str {
    match f {
        Fate::OnTime => "on_time",
        Fate::Delayed => "delayed",
        Fate::Dropped => "dropped",
        Fate::TooLate => "too_late",
    }
}

fn fate_color(f: Fate) -> Color {
    match f {
        Fate::OnTime => rgba(40, 120, 60, 0.6),
        Fate::Delayed => rgba(154, 92, 0, 1.0),
        Fate::Dropped => rgba(200, 30, 30, 1.0),
        Fate::TooLate => rgba(123, 63, 160, 1.0),
    }
}

fn rgba(r: u8, g: u8, b: u8, a: f64) -> Color {
    Color { r: f64::from(r) / 255.0, g: f64::from(g) / 255.0, b: f64::from(b) / 255.0, a }
}

fn robot_rgba(i: usize, a: f64) -> Color {
    let hex = crate::views::plot::ROBOT_COLORS[i % crate::views::plot::ROBOT_COLORS.len()];
    let v = u32::from_str_radix(&hex[1..], 16).unwrap_or(0);
    rgba((v >> 16) as u8, (v >> 8) as u8, v as u8, a)
}

fn pose(x: f64, y: f64, yaw: f64) -> Pose {
    let (s, c) = sin_cos(0.5 * yaw);
    Pose { position: Some(Vector3 { x, y, z: 0.0 }), orientation: Some(Quaternion { x: 0.0, y: 0.0, z: s, w: c }) }
}

fn point(x: f64, y: f64) -> foxglove::messages::Point3 {
    foxglove::messages::Point3 { x, y, z: 0.0 }
}

/// The largest gap between two points of `/points/map` along a shape's outline, m.
pub const MAP_POINT_SPACING: f64 = 0.25;

/// The map's grey: fill, and outline (the replay page's and the figures' too).
fn map_fill() -> Color {
    rgba(180, 180, 180, 1.0)
}

fn map_edge() -> Color {
    rgba(120, 120, 120, 1.0)
}

/// The map's shapes (each its vertices, m: see [`map_outlines`]) as one entity that never
/// expires (lifetime 0): a polygon as a triangle fan and its closed outline, a segment as a line.
fn map_entity(shapes: &[Vec<(f64, f64)>]) -> SceneEntity {
    let mut e = SceneEntity {
        timestamp: Some(timestamp(0)),
        frame_id: FRAME.into(),
        id: "map".into(),
        lifetime: Some(foxglove::messages::Duration::new(0, 0)),
        ..SceneEntity::default()
    };
    for v in shapes {
        if v.len() > 2 {
            let points = (1..v.len() - 1).flat_map(|i| [v[0], v[i], v[i + 1]]).map(|(x, y)| point(x, y)).collect();
            e.triangles.push(TriangleListPrimitive {
                pose: Some(pose(0.0, 0.0, 0.0)),
                points,
                color: Some(map_fill()),
                ..TriangleListPrimitive::default()
            });
        }
        let closed = v.len() > 2;
        let outline = v.iter().chain(v.first().filter(|_| closed)).map(|&(x, y)| point(x, y)).collect();
        e.lines.push(line(line_primitive::Type::LineStrip, outline, map_edge(), if closed { 1.0 } else { 2.0 }));
    }
    e
}

/// Points along the outline of each of `shapes` (m), `spacing` m apart at most, each edge from
/// its start (a polygon's edges round to its first vertex, a segment's one edge with both ends).
fn outline_points(shapes: &[Vec<(f64, f64)>], spacing: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    for v in shapes {
        let edges = if v.len() > 2 { v.len() } else { v.len().saturating_sub(1) };
        for i in 0..edges {
            let (a, b) = (v[i], v[(i + 1) % v.len()]);
            let pieces = (hypot(a.0 - b.0, a.1 - b.1) / spacing).ceil().max(1.0) as usize;
            out.extend((0..pieces).map(|k| {
                let t = k as f64 / pieces as f64;
                (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
            }));
        }
        if v.len() == 2 {
            out.push(v[1]);
        }
    }
    out
}

/// Simulated time of `step`, ns from 0.
fn nanos(step: usize, dt: f64) -> u64 {
    (step as f64 * dt * 1e9).round() as u64
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// One row of trajectory.csv, by column name.
struct Row<'a> {
    t: &'a Table,
    row: &'a [String],
}

impl Row<'_> {
    fn get(&self, name: &str) -> Option<f64> {
        let c = self.t.col(name).ok()?;
        num(&self.row[c], name).ok().flatten()
    }
}

/// A 2-sigma ellipse of the position covariance, as a closed line.
fn ellipse(mx: f64, my: f64, xx: f64, xy: f64, yy: f64) -> Vec<foxglove::messages::Point3> {
    let m = 0.5 * (xx + yy);
    let d = (0.25 * (xx - yy).powi(2) + xy * xy).sqrt();
    let (l1, l2) = ((m + d).max(0.0), (m - d).max(0.0));
    let ang = 0.5 * atan2(2.0 * xy, xx - yy);
    (0..=48)
        .map(|i| {
            let t = std::f64::consts::TAU * f64::from(i) / 48.0;
            let (a, b) = (2.0 * l1.sqrt() * cos(t), 2.0 * l2.sqrt() * sin(t));
            point(mx + a * cos(ang) - b * sin(ang), my + a * sin(ang) + b * cos(ang))
        })
        .collect()
}

fn line(kind: line_primitive::Type, points: Vec<foxglove::messages::Point3>, color: Color, px: f64) -> LinePrimitive {
    LinePrimitive {
        r#type: kind as i32,
        pose: Some(pose(0.0, 0.0, 0.0)),
        thickness: px,
        scale_invariant: true,
        points,
        color: Some(color),
        ..LinePrimitive::default()
    }
}

/// A point cloud of 2D points (z = 0), each with its colour: `x, y, z` float32 at bytes
/// 0, 4, 8 and `red, green, blue, alpha` uint8 at 12..16 of each 16-byte point.
fn cloud(ns: u64, points: &[(f64, f64, Color)]) -> PointCloud {
    let field = |name: &str, offset: u32, kind: NumericType| PackedElementField {
        name: name.into(),
        offset,
        r#type: kind as i32,
    };
    let channel = |v: f64| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    let mut data = Vec::with_capacity(16 * points.len());
    for (x, y, c) in points {
        for v in [*x as f32, *y as f32, 0.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend([channel(c.r), channel(c.g), channel(c.b), channel(c.a)]);
    }
    PointCloud {
        timestamp: Some(timestamp(ns)),
        frame_id: FRAME.into(),
        pose: Some(pose(0.0, 0.0, 0.0)),
        point_stride: 16,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("red", 12, NumericType::Uint8),
            field("green", 13, NumericType::Uint8),
            field("blue", 14, NumericType::Uint8),
            field("alpha", 15, NumericType::Uint8),
        ],
        data: data.into(),
    }
}

fn sphere(x: f64, y: f64, size: f64, color: Color) -> SpherePrimitive {
    SpherePrimitive {
        pose: Some(pose(x, y, 0.0)),
        size: Some(Vector3 { x: size, y: size, z: size }),
        color: Some(color),
    }
}

/// An entity of one step: it lives `life_ns` (one step), so what is not drawn again at the
/// next step (a lost robot, the particles of a logged step) disappears, and seeking shows
/// exactly the current step.
fn entity(ns: u64, life_ns: u64, id: impl Into<String>) -> SceneEntity {
    let life = foxglove::messages::Duration::new((life_ns / 1_000_000_000) as i32, (life_ns % 1_000_000_000) as u32);
    SceneEntity {
        timestamp: Some(timestamp(ns)),
        frame_id: FRAME.into(),
        id: id.into(),
        lifetime: Some(life),
        ..SceneEntity::default()
    }
}

/// Writes the recording of the run in `dir` to `out`.
pub fn write_mcap(dir: &Path, out: &Path) -> Result<()> {
    let run = RunDir::new(dir);
    let scenario_text = run.scenario_text()?;
    let s = run.scenario()?;
    let summary = run.summary()?;
    let t = run.trajectory()?;
    let c_entity = t.col("entity")?;
    let (n, m) = (s.robot_count(), s.obstacle_list().len());
    // rows[step][j] = obstacle j, rows[step][m + r] = robot r.
    let mut rows: Vec<Vec<Option<&[String]>>> = Vec::new();
    for (&(step, e), row) in t.entities().context("parsing trajectory.csv")?.iter().zip(&t.rows) {
        let slot = match e {
            Entity::Obstacle(j) if j < m => j,
            Entity::Robot(r) if r < n => m + r,
            _ => anyhow::bail!("trajectory.csv: unknown entity {:?}", row[c_entity]),
        };
        if rows.len() <= step {
            rows.resize(step + 1, vec![None; m + n]);
        }
        rows[step][slot] = Some(row);
    }
    let estimates = run.estimates(&t)?;
    let steps = rows.len();
    let lost = lost_robots(&summary);
    let mut events: Vec<Vec<swarm_common::comm::LinkEvent>> = vec![Vec::new(); steps];
    for e in replay_link_events(&s.comm, s.seed, &exact_positions(&t, steps, n, &lost)?) {
        if let Some(v) = events.get_mut(e.step as usize) {
            v.push(e);
        }
    }
    for v in &mut events {
        v.sort_by_key(|e| (e.to, e.from, e.taken));
    }
    let plans = run.plans()?;
    let particles = run.particles()?;

    let ctx = foxglove::Context::new();
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let writer = foxglove::McapWriter::new()
        .context(&ctx)
        .create(std::io::BufWriter::new(file))
        .with_context(|| format!("starting {}", out.display()))?;
    let scene = ctx.channel_builder("/scene").build::<SceneUpdate>();
    let particle_channel = ctx.channel_builder("/particles").build::<SceneUpdate>();
    let obstacle_truths: Vec<_> =
        (0..m).map(|j| ctx.channel_builder(format!("/truth/{}", obstacle_name(j, m))).build::<PoseInFrame>()).collect();
    let truths: Vec<_> =
        (0..n).map(|r| ctx.channel_builder(format!("/truth/robot{r}")).build::<PoseInFrame>()).collect();
    let plan_channels: Vec<_> =
        (0..n).map(|r| ctx.channel_builder(format!("/plan/robot{r}")).build::<PosesInFrame>()).collect();
    let json_channel = |topic: String, name: &str, schema: serde_json::Value| {
        ctx.channel_builder(topic)
            .message_encoding("json")
            .schema(foxglove::Schema::new(name, "jsonschema", schema.to_string().into_bytes()))
            .build_raw()
    };
    // estimate_channels[r][j]: robot r's estimate of obstacle j.
    let estimate_topic = |r: usize, j: usize| {
        if m == 1 { format!("/estimate/robot{r}") } else { format!("/estimate/robot{r}/obstacle{j}") }
    };
    let estimate_channels = (0..n)
        .map(|r| {
            (0..m)
                .map(|j| json_channel(estimate_topic(r, j), "swarm.Estimate", estimate_schema()))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<Vec<_>, _>>()?;
    let comm = json_channel("/comm".into(), "swarm.LinkEvents", comm_schema())?;
    // What Rerun draws (see the module's doc): after the others, whose channel ids stay as they were.
    let obstacle_points = ctx.channel_builder("/points/obstacle").build::<PointCloud>();
    let robot_points = ctx.channel_builder("/points/robots").build::<PointCloud>();
    let estimate_points = ctx.channel_builder("/points/estimate").build::<PointCloud>();
    let plan_points: Vec<_> =
        (0..n).map(|r| ctx.channel_builder(format!("/points/plan/robot{r}")).build::<PointCloud>()).collect();
    // The map, with one: after every other channel, whose ids stay as without a map.
    let map = map_outlines(&s);
    let map_channels = (!map.is_empty()).then(|| {
        (ctx.channel_builder("/map").build::<SceneUpdate>(), ctx.channel_builder("/points/map").build::<PointCloud>())
    });

    let mut meta = BTreeMap::new();
    meta.insert("name".to_string(), s.name.clone());
    meta.insert("seed".to_string(), s.seed.to_string());
    meta.insert("toml".to_string(), scenario_text.clone());
    writer.write_metadata("scenario", meta)?;
    // Without its timings (`*_us`, `wall_s`): the recording of a run is the same every time.
    let mut outcome = serde_json::to_value(&summary)?;
    if let Some(m) = outcome.as_object_mut() {
        m.retain(|k, _| !k.ends_with("_us") && k != "wall_s");
    }
    writer
        .write_metadata("summary", BTreeMap::from([("json".to_string(), serde_json::to_string_pretty(&outcome)?)]))?;

    if let Some((map_scene, map_points)) = &map_channels {
        map_scene.log_with_time(&SceneUpdate { entities: vec![map_entity(&map)], ..SceneUpdate::default() }, 0);
        let points: Vec<_> =
            outline_points(&map, MAP_POINT_SPACING).into_iter().map(|(x, y)| (x, y, map_edge())).collect();
        map_points.log_with_time(&cloud(0, &points), 0);
    }

    let life = nanos(1, s.dt);
    for (k, at) in rows.iter().enumerate() {
        let ns = nanos(k, s.dt);
        let ts = Some(timestamp(ns));
        let mut update = SceneUpdate::default();
        let (mut obstacle_at, mut robots_at, mut estimate_at) = (Vec::new(), Vec::new(), Vec::new());
        let mut plans_at = vec![Vec::new(); n];
        let position = |slot: usize| {
            let r = Row { t: &t, row: at[slot]? };
            Some((r.get("px")?, r.get("py")?, r.get("vx").unwrap_or(0.0), r.get("vy").unwrap_or(0.0)))
        };
        for (j, truth) in obstacle_truths.iter().enumerate() {
            let Some((x, y, vx, vy)) = position(j) else { continue };
            truth.log_with_time(
                &PoseInFrame { timestamp: ts, frame_id: FRAME.into(), pose: Some(pose(x, y, atan2(vy, vx))) },
                ns,
            );
            obstacle_at.push((x, y, rgba(34, 34, 34, 1.0)));
            let mut e = entity(ns, life, if m == 1 { "obstacle".into() } else { format!("obstacle/{j}") });
            e.spheres.push(sphere(x, y, 2.0, rgba(34, 34, 34, 1.0)));
            let d = s.safe_distance_of(j);
            let circle = (0..=64)
                .map(|i| {
                    let a = std::f64::consts::TAU * f64::from(i) / 64.0;
                    point(x + d * cos(a), y + d * sin(a))
                })
                .collect();
            e.lines.push(line(line_primitive::Type::LineStrip, circle, rgba(200, 30, 30, 1.0), 2.0));
            if m > 1 {
                e.texts.push(TextPrimitive {
                    pose: Some(pose(x + 2.0, y - 2.0, 0.0)),
                    billboard: true,
                    font_size: 14.0,
                    scale_invariant: true,
                    color: Some(rgba(34, 34, 34, 1.0)),
                    text: format!("obstacle {j}"),
                });
            }
            update.entities.push(e);
        }
        for r in 0..n {
            let Some((x, y, vx, vy)) = position(m + r) else { continue };
            truths[r].log_with_time(
                &PoseInFrame { timestamp: ts, frame_id: FRAME.into(), pose: Some(pose(x, y, atan2(vy, vx))) },
                ns,
            );
            robots_at.push((x, y, robot_rgba(r, 1.0)));
            let mut e = entity(ns, life, format!("robot/{r}"));
            e.spheres.push(sphere(x, y, if r == 0 { 3.0 } else { 2.0 }, robot_rgba(r, 1.0)));
            e.texts.push(TextPrimitive {
                pose: Some(pose(x + 2.0, y + 2.0, 0.0)),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: Some(robot_rgba(r, 1.0)),
                text: if r == 0 { "0 main".into() } else { r.to_string() },
            });
            update.entities.push(e);
            for (j, channel) in estimate_channels[r].iter().enumerate() {
                let Some(est) = estimates.get(&(k as u64, r as u32, j as u32)) else { continue };
                let ([ex, ey, evx, evy], [xx, xy, yy]) = (est.mean, est.cov);
                let msg = json!({
                    "step": k, "time_s": k as f64 * s.dt, "robot": r,
                    "mean": {"px": ex, "py": ey, "vx": evx, "vy": evy},
                    "cov": {"xx": xx, "xy": xy, "yy": yy},
                });
                channel.log_with_meta(msg.to_string().as_bytes(), foxglove::PartialMetadata::with_log_time(ns));
                let mut e =
                    entity(ns, life, if m == 1 { format!("estimate/{r}") } else { format!("estimate/{r}/{j}") });
                let color = robot_rgba(r, if r == 0 { 1.0 } else { 0.6 });
                if r == 0 {
                    // The mean, then the ellipse without its closing point (the first again).
                    estimate_at.push((ex, ey, color));
                    let ring = ellipse(ex, ey, xx, xy, yy);
                    estimate_at.extend(ring[..ring.len() - 1].iter().map(|p| (p.x, p.y, color)));
                }
                e.lines.push(line(
                    line_primitive::Type::LineStrip,
                    ellipse(ex, ey, xx, xy, yy),
                    color,
                    if r == 0 { 2.0 } else { 1.0 },
                ));
                update.entities.push(e);
            }
            if let Some(plan) = plans.get(&(k as u64, r as u32)) {
                plan_channels[r].log_with_time(
                    &PosesInFrame {
                        timestamp: ts,
                        frame_id: FRAME.into(),
                        poses: plan.iter().map(|&(px, py)| pose(px, py, 0.0)).collect(),
                    },
                    ns,
                );
                plans_at[r] = plan.iter().map(|&(px, py)| (px, py, robot_rgba(r, 0.8))).collect();
                let mut e = entity(ns, life, format!("plan/{r}"));
                let points = std::iter::once(point(x, y)).chain(plan.iter().map(|&(px, py)| point(px, py))).collect();
                e.lines.push(line(
                    line_primitive::Type::LineStrip,
                    points,
                    robot_rgba(r, 0.8),
                    if r == 0 { 2.0 } else { 1.0 },
                ));
                update.entities.push(e);
            }
        }
        // The step's messages: one line per message, coloured by its fate.
        let mut msgs = entity(ns, life, "messages");
        let mut list = line(line_primitive::Type::LineList, Vec::new(), rgba(0, 0, 0, 1.0), 1.0);
        let mut fates = Vec::new();
        for e in &events[k] {
            if let (Some(a), Some(b)) = (position(m + e.from as usize), position(m + e.to as usize)) {
                list.points.extend([point(a.0, a.1), point(b.0, b.1)]);
                list.colors.extend([fate_color(e.fate), fate_color(e.fate)]);
            }
            fates.push(json!({"from": e.from, "to": e.to, "taken": e.taken, "fate": fate_name(e.fate)}));
        }
        msgs.lines.push(list);
        update.entities.push(msgs);
        if k + 1 < steps {
            comm.log_with_meta(
                json!({"step": k, "events": fates}).to_string().as_bytes(),
                foxglove::PartialMetadata::with_log_time(ns),
            );
        }
        let mut e = entity(ns, life, "goal");
        e.spheres.push(sphere(s.main.goal[0], s.main.goal[1], 2.0, robot_rgba(0, 0.5)));
        update.entities.push(e);
        scene.log_with_time(&update, ns);
        obstacle_points.log_with_time(&cloud(ns, &obstacle_at), ns);
        robot_points.log_with_time(&cloud(ns, &robots_at), ns);
        estimate_points.log_with_time(&cloud(ns, &estimate_at), ns);
        for (channel, points) in plan_points.iter().zip(&plans_at) {
            channel.log_with_time(&cloud(ns, points), ns);
        }
        if let Some(ps) = particles.get(&(k as u64)) {
            let mut e = entity(ns, life, "particles");
            e.spheres = ps.iter().map(|&(px, py)| sphere(px, py, 0.3, rgba(224, 120, 0, 0.6))).collect();
            particle_channel.log_with_time(&SceneUpdate { entities: vec![e], ..SceneUpdate::default() }, ns);
        }
    }
    writer.close().with_context(|| format!("finishing {}", out.display()))?;
    Ok(())
}

fn estimate_schema() -> serde_json::Value {
    let number = json!({"type": "number"});
    json!({
        "title": "swarm.Estimate",
        "description": "A robot's estimate of the obstacle: mean and position covariance (m, m/s, m^2)",
        "type": "object",
        "properties": {
            "step": {"type": "integer"}, "time_s": number, "robot": {"type": "integer"},
            "mean": {"type": "object", "properties": {"px": number, "py": number, "vx": number, "vy": number}},
            "cov": {"type": "object", "properties": {"xx": number, "xy": number, "yy": number}},
        },
    })
}

fn comm_schema() -> serde_json::Value {
    json!({
        "title": "swarm.LinkEvents",
        "description": "The fate of every message on every link at one step",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "events": {"type": "array", "items": {"type": "object", "properties": {
                "from": {"type": "integer"}, "to": {"type": "integer"}, "taken": {"type": "integer"},
                "fate": {"type": "string", "enum": ["on_time", "delayed", "dropped", "too_late"]},
            }}},
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 x 2 m rectangle, a segment 1 m long and a triangle, m.
    fn shapes() -> Vec<Vec<(f64, f64)>> {
        vec![
            vec![(0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (0.0, 2.0)],
            vec![(10.0, 0.0), (10.0, 1.0)],
            vec![(20.0, 0.0), (23.0, 0.0), (20.0, 3.0)],
        ]
    }

    #[test]
    fn the_map_entity_fills_each_polygon_outlines_it_and_draws_a_segment_as_a_line() {
        let e = map_entity(&shapes());
        assert_eq!((e.id.as_str(), e.frame_id.as_str()), ("map", FRAME));
        assert_eq!(e.lifetime, Some(foxglove::messages::Duration::new(0, 0)), "it never expires");
        // A fan: n - 2 triangles of a polygon of n corners, covering its area.
        assert_eq!(e.triangles.iter().map(|t| t.points.len()).collect::<Vec<_>>(), [6, 3]);
        let area: f64 = e
            .triangles
            .iter()
            .flat_map(|t| t.points.chunks(3))
            .map(|p| 0.5 * ((p[1].x - p[0].x) * (p[2].y - p[0].y) - (p[2].x - p[0].x) * (p[1].y - p[0].y)))
            .sum();
        assert!((area - (8.0 + 4.5)).abs() < 1e-12, "{area}");
        let lines: Vec<(usize, f64)> = e.lines.iter().map(|l| (l.points.len(), l.thickness)).collect();
        assert_eq!(lines, [(5, 1.0), (2, 2.0), (4, 1.0)], "closed outlines, 1 px; the segment, 2 px");
    }

    #[test]
    fn the_map_points_follow_every_edge_at_most_the_spacing_apart() {
        let points = outline_points(&shapes(), 0.25);
        // The rectangle's 12 m of outline in 48 pieces, the segment's 1 m in 4 and both its ends,
        // the triangle's 6 + 3 sqrt(2) m in 12, 17 and 12 pieces.
        assert_eq!(points.len(), 48 + 5 + 12 + 17 + 12);
        let (rectangle, rest) = points.split_at(48);
        let (segment, triangle) = rest.split_at(5);
        assert_eq!(segment, [(10.0, 0.0), (10.0, 0.25), (10.0, 0.5), (10.0, 0.75), (10.0, 1.0)]);
        for ring in [rectangle, triangle] {
            for (i, p) in ring.iter().enumerate() {
                let q = ring[(i + 1) % ring.len()];
                assert!(hypot(p.0 - q.0, p.1 - q.1) <= 0.25 + 1e-12, "{p:?} to {q:?}");
            }
        }
        assert!(rectangle.contains(&(4.0, 2.0)) && triangle.contains(&(23.0, 0.0)), "every corner");
    }
}
