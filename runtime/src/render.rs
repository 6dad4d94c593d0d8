//! `fgrl render TRAJECTORY`: a MuJoCo trajectory (`fgrl eval --trajectory`)
//! as something to watch: a self-contained HTML page (inline SVG, one frame
//! per state, a few lines of script to play them; no network) and a
//! filmstrip PNG of a few frames.
//!
//! The agent is drawn from the project's own model file: every geom where
//! MuJoCo's kinematics (`mj_kinematics` on the recorded `qpos`) puts it,
//! projected on the sagittal (x, z) plane, with the ground, 1 m marks and
//! the distance walked. The goals each worker received (level 0, sent by its
//! sub-managers) are shown beside it as a heat map.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use fgrl_sim::mujoco::kinematics::{Geom, GeomShape, Kinematics, Pose};
use fgrl_sim::mujoco::MujocoConfig;
use serde_json::Value;

/// Errors of `fgrl render`.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The trajectory file is unreadable or not a trajectory.
    #[error("trajectory {path}: {message}")]
    Trajectory {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The model cannot be loaded.
    #[error(transparent)]
    Model(#[from] fgrl_sim::SimError),
    /// Writing an output failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
}

/// A trajectory read back: its header and the states to draw.
#[derive(Clone, Debug)]
pub struct Trajectory {
    /// The header line.
    pub header: Value,
    /// `qpos` after the reset, then after every step.
    pub qpos: Vec<Vec<f64>>,
    /// Goals received by each worker at each step (level 0; empty for flat models).
    pub worker_goals: Vec<Vec<Vec<f32>>>,
    /// Extrinsic reward of each step.
    pub rewards: Vec<f64>,
}

impl Trajectory {
    /// Reads a trajectory file.
    pub fn read(path: &Path) -> Result<Self, RenderError> {
        let bad = |message: String| RenderError::Trajectory {
            path: path.display().to_string(),
            message,
        };
        let (header, steps) = crate::trajectory::read_file(path).map_err(bad)?;
        let floats =
            |v: &Value| -> Option<Vec<f64>> { v.as_array()?.iter().map(Value::as_f64).collect() };
        let first = header.get("initial_qpos").and_then(floats).ok_or_else(|| {
            bad("the header has no initial_qpos: only MuJoCo trajectories can be rendered".into())
        })?;
        let mut t = Trajectory {
            header,
            qpos: vec![first],
            worker_goals: Vec::new(),
            rewards: Vec::new(),
        };
        for (n, step) in steps.iter().enumerate() {
            let q = step
                .get("qpos")
                .and_then(floats)
                .ok_or_else(|| bad(format!("line {}: no qpos", n + 2)))?;
            if q.len() != t.qpos[0].len() {
                return Err(bad(format!(
                    "line {}: qpos has {} values, the first had {}",
                    n + 2,
                    q.len(),
                    t.qpos[0].len()
                )));
            }
            t.qpos.push(q);
            t.rewards.push(
                step.get("reward")
                    .and_then(Value::as_f64)
                    .unwrap_or(f64::NAN),
            );
            let goals: Vec<Vec<f32>> = step
                .get("goals")
                .and_then(|g| g.get(0))
                .and_then(Value::as_array)
                .map(|rows| {
                    rows.iter()
                        .map(|r| {
                            r.as_array()
                                .map(|v| {
                                    v.iter().map(|x| x.as_f64().unwrap_or(0.0) as f32).collect()
                                })
                                .unwrap_or_default()
                        })
                        .collect()
                })
                .unwrap_or_default();
            t.worker_goals.push(goals);
        }
        Ok(t)
    }

    /// The model file the trajectory's run used.
    pub fn model_file(&self) -> Option<PathBuf> {
        let mut env = self.header.get("env_config")?.clone();
        env.as_object_mut()?.remove("kind");
        let cfg: MujocoConfig = serde_json::from_value(env).ok()?;
        cfg.resolve_model_file()
    }

    /// Worker (node) names from the header.
    pub fn node_names(&self) -> Vec<String> {
        crate::trajectory::node_names(&self.header)
    }
}

/// A point on the sagittal plane: MuJoCo's (x, z).
pub fn project(p: &[f64; 3]) -> (f64, f64) {
    (p[0], p[2])
}

/// A geom as 2-D primitives in world metres.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape2 {
    /// A thick segment with round ends (capsules, cylinders seen from the side).
    Stroke {
        /// One end.
        a: (f64, f64),
        /// The other end.
        b: (f64, f64),
        /// Half the thickness.
        radius: f64,
    },
    /// A disc.
    Disc {
        /// Centre.
        c: (f64, f64),
        /// Radius.
        radius: f64,
    },
    /// A convex polygon.
    Polygon(Vec<(f64, f64)>),
}

fn axis(mat: &[f64; 9], col: usize) -> [f64; 3] {
    [mat[col], mat[3 + col], mat[6 + col]]
}

fn convex_hull(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    pts.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12);
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(f64, f64)> = Vec::new();
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f64, f64)>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// The 2-D outline of geom `g` at its pose (None for the ground).
pub(crate) fn shape2(geom: &Geom, pos: &[f64; 3], mat: &[f64; 9]) -> Option<Shape2> {
    let c = project(pos);
    let along = |half: f64| {
        let z = axis(mat, 2);
        let a = project(&[
            pos[0] - half * z[0],
            pos[1] - half * z[1],
            pos[2] - half * z[2],
        ]);
        let b = project(&[
            pos[0] + half * z[0],
            pos[1] + half * z[1],
            pos[2] + half * z[2],
        ]);
        (a, b)
    };
    Some(match geom.shape {
        GeomShape::Plane => return None,
        GeomShape::Sphere { radius } | GeomShape::Other { radius } => Shape2::Disc { c, radius },
        GeomShape::Capsule {
            radius,
            half_length,
        }
        | GeomShape::Cylinder {
            radius,
            half_length,
        } => {
            let (a, b) = along(half_length);
            Shape2::Stroke { a, b, radius }
        }
        GeomShape::Ellipsoid { radii } => Shape2::Disc {
            c,
            radius: radii[0].max(radii[2]),
        },
        GeomShape::Box { half } => {
            let (x, y, z) = (axis(mat, 0), axis(mat, 1), axis(mat, 2));
            let mut corners = Vec::with_capacity(8);
            for sx in [-1.0, 1.0] {
                for sy in [-1.0, 1.0] {
                    for sz in [-1.0, 1.0] {
                        let p: [f64; 3] = std::array::from_fn(|i| {
                            pos[i] + sx * half[0] * x[i] + sy * half[1] * y[i] + sz * half[2] * z[i]
                        });
                        corners.push(project(&p));
                    }
                }
            }
            Shape2::Polygon(convex_hull(corners))
        }
    })
}

/// Everything drawn in one frame, in world metres.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Shapes with the index of their geom.
    pub shapes: Vec<(usize, Shape2)>,
    /// The torso's projected position (the camera follows it).
    pub torso: (f64, f64),
    /// The root's x coordinate (`qpos[0]`, what the reward's progress counts).
    pub x: f64,
    /// Projected body origins (index 0 = world).
    pub bodies: Vec<(f64, f64)>,
}

/// The frame of one pose (`x`: the root's `qpos[0]`).
pub fn frame(geoms: &[Geom], pose: &Pose, x: f64) -> Frame {
    let shapes = geoms
        .iter()
        .enumerate()
        .filter_map(|(g, geom)| shape2(geom, &pose.geom_pos[g], &pose.geom_mat[g]).map(|s| (g, s)))
        .collect();
    let bodies: Vec<(f64, f64)> = pose.body_pos.iter().map(project).collect();
    Frame {
        torso: bodies.get(1).copied().unwrap_or((0.0, 0.0)),
        x,
        bodies,
        shapes,
    }
}

/// A colour per limb chain: the torso dark, each chain hanging from it
/// (a leg, an arm) its own hue, so that left and right can be told apart
/// in the side view where they overlap.
pub(crate) fn limb_colours(geoms: &[Geom], parents: &[usize]) -> Vec<(u8, u8, u8)> {
    const TORSO: (u8, u8, u8) = (60, 60, 70);
    const PALETTE: [(u8, u8, u8); 6] = [
        (31, 119, 180),
        (214, 39, 40),
        (44, 160, 44),
        (255, 127, 14),
        (148, 103, 189),
        (23, 190, 207),
    ];
    // The chain of a body: its ancestor whose parent is the torso (body 1).
    let chain = |mut b: usize| {
        while b > 1 && parents.get(b).is_some_and(|&p| p > 1) {
            b = parents[b];
        }
        b
    };
    let mut chains: Vec<usize> = Vec::new();
    geoms
        .iter()
        .map(|g| {
            if g.body <= 1 {
                return TORSO;
            }
            let c = chain(g.body);
            let k = chains.iter().position(|&x| x == c).unwrap_or_else(|| {
                chains.push(c);
                chains.len() - 1
            });
            PALETTE[k % PALETTE.len()]
        })
        .collect()
}

/// A geom's colour.
type Rgb = (u8, u8, u8);

/// Screen mapping: pixels per metre, frame size, where the ground is.
#[derive(Clone, Copy, Debug)]
struct View {
    scale: f64,
    width: f64,
    height: f64,
    ground: f64,
}

impl View {
    fn project(self, cam_x: f64, (x, z): (f64, f64)) -> (f64, f64) {
        (
            self.width / 2.0 + (x - cam_x) * self.scale,
            self.ground - z * self.scale,
        )
    }
}

fn svg_frame(
    out: &mut String,
    t: usize,
    f: &Frame,
    colours: &[(u8, u8, u8)],
    v: &View,
    x0: f64,
    steps: usize,
) {
    let cam = f.torso.0;
    let _ = write!(
        out,
        "<g class=\"frame\" id=\"f{t}\"{}>",
        if t == 0 {
            ""
        } else {
            " style=\"display:none\""
        }
    );
    // Ground marks every metre, labelled with the distance from the start.
    let left = cam - v.width / 2.0 / v.scale;
    let right = cam + v.width / 2.0 / v.scale;
    let mut m = (left - x0).floor() as i64;
    while (m as f64) + x0 <= right {
        let (sx, sy) = v.project(cam, (x0 + m as f64, 0.0));
        let _ = write!(
            out,
            "<line x1=\"{sx:.1}\" y1=\"{sy:.1}\" x2=\"{sx:.1}\" y2=\"{:.1}\" stroke=\"#999\"/><text x=\"{sx:.1}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"middle\" fill=\"#666\">{m} m</text>",
            sy + 8.0,
            sy + 22.0
        );
        m += 1;
    }
    for (g, s) in &f.shapes {
        let (r, gr, b) = colours[*g];
        let fill = format!("rgb({r},{gr},{b})");
        match s {
            Shape2::Stroke { a, b: e, radius } => {
                let (ax, ay) = v.project(cam, *a);
                let (bx, by) = v.project(cam, *e);
                let _ = write!(
                    out,
                    "<line x1=\"{ax:.1}\" y1=\"{ay:.1}\" x2=\"{bx:.1}\" y2=\"{by:.1}\" stroke=\"{fill}\" stroke-width=\"{:.1}\" stroke-linecap=\"round\" opacity=\"0.9\"/>",
                    (2.0 * radius * v.scale).max(1.0)
                );
            }
            Shape2::Disc { c, radius } => {
                let (cx, cy) = v.project(cam, *c);
                let _ = write!(out, "<circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"{:.1}\" fill=\"{fill}\" opacity=\"0.9\"/>", (radius * v.scale).max(1.0));
            }
            Shape2::Polygon(pts) => {
                let p: Vec<String> = pts
                    .iter()
                    .map(|&q| {
                        let (x, y) = v.project(cam, q);
                        format!("{x:.1},{y:.1}")
                    })
                    .collect();
                let _ = write!(
                    out,
                    "<polygon points=\"{}\" fill=\"{fill}\" opacity=\"0.9\"/>",
                    p.join(" ")
                );
            }
        }
    }
    let _ = writeln!(
        out,
        "<text x=\"12\" y=\"24\" font-size=\"15\" fill=\"#222\">step {t}/{steps} · x = {:.2} m · walked {:.2} m</text></g>",
        f.x,
        f.x - x0
    );
}

/// What `fgrl render` wrote.
#[derive(Clone, Debug)]
pub struct RenderOutput {
    /// The HTML page.
    pub html: PathBuf,
    /// The filmstrip.
    pub filmstrip: PathBuf,
    /// Frames in the page (states: the reset and every step).
    pub frames: usize,
    /// Distance the torso moved along x, metres.
    pub distance: f64,
}

/// The frames of a trajectory, from its model file (or `model` when given),
/// with a colour per geom.
pub fn frames(
    traj: &Trajectory,
    model: Option<&Path>,
) -> Result<(Vec<Rgb>, Vec<Frame>), RenderError> {
    let file = match model {
        Some(m) => m.to_path_buf(),
        None => traj.model_file().ok_or_else(|| RenderError::Trajectory {
            path: "header".into(),
            message: "no MuJoCo model file found for its env_config; pass --model FILE".into(),
        })?,
    };
    let mut k = Kinematics::from_file(&file)?;
    if k.nq() != traj.qpos[0].len() {
        return Err(RenderError::Trajectory {
            path: file.display().to_string(),
            message: format!(
                "the model has {} qpos values, the trajectory {}",
                k.nq(),
                traj.qpos[0].len()
            ),
        });
    }
    let geoms = k.geoms().to_vec();
    let colours = limb_colours(&geoms, k.body_parents());
    let frames = traj
        .qpos
        .iter()
        .map(|q| frame(&geoms, &k.pose(q), q[0]))
        .collect();
    Ok((colours, frames))
}

fn goals_json(traj: &Trajectory) -> String {
    // Two decimals are plenty for a heat map; keeps the page small.
    let steps: Vec<String> = traj
        .worker_goals
        .iter()
        .map(|rows| {
            let r: Vec<String> = rows
                .iter()
                .map(|g| {
                    format!(
                        "[{}]",
                        g.iter()
                            .map(|x| format!("{x:.2}"))
                            .collect::<Vec<_>>()
                            .join(",")
                    )
                })
                .collect();
            format!("[{}]", r.join(","))
        })
        .collect();
    format!("[{}]", steps.join(","))
}

fn page(traj: &Trajectory, colours: &[(u8, u8, u8)], frames: &[Frame], title: &str) -> String {
    let v = View {
        scale: 160.0,
        width: 900.0,
        height: 420.0,
        ground: 360.0,
    };
    let x0 = frames[0].x;
    let steps = frames.len() - 1;
    let mut svg = format!(
        "<svg id=\"scene\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\"><rect width=\"{w}\" height=\"{h}\" fill=\"#f7f9fc\"/><rect y=\"{g}\" width=\"{w}\" height=\"{gh}\" fill=\"#e4e0d8\"/><line x1=\"0\" y1=\"{g}\" x2=\"{w}\" y2=\"{g}\" stroke=\"#555\" stroke-width=\"2\"/>\n",
        w = v.width,
        h = v.height,
        g = v.ground,
        gh = v.height - v.ground
    );
    for (t, f) in frames.iter().enumerate() {
        svg_frame(&mut svg, t, f, colours, &v, x0, steps);
    }
    svg += "</svg>";
    let distance = frames.last().map_or(0.0, |f| f.x - x0);
    let ret: f64 = traj.rewards.iter().filter(|r| r.is_finite()).sum();
    let names = serde_json::to_string(&traj.node_names()).unwrap_or_else(|_| "[]".into());
    format!(
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>fgrl render: {title}</title>
<style>body {{ font-family: sans-serif; margin: 20px; color: #222; }} .row {{ display: flex; gap: 24px; align-items: flex-start; flex-wrap: wrap; }} button {{ font-size: 14px; }} .note {{ color: #555; font-size: 13px; }}</style>
</head><body>
<h2>{title}</h2>
<p class="note">{steps} steps; the torso moved {distance:.2} m along x; extrinsic return {ret:.1}. Geoms drawn where MuJoCo's kinematics puts them for the recorded qpos, seen from the side (x, z); the camera follows the torso; marks every metre from the start.</p>
<div class="row"><div>{svg}
<div><button id="play">pause</button> <input id="slider" type="range" min="0" max="{steps}" value="0" style="width:600px"> <select id="speed"><option value="1">1×</option><option value="0.25">¼×</option><option value="4">4×</option></select> <span id="label"></span></div></div>
<div><h3 style="margin:0 0 6px 0">Goals received by the workers</h3><canvas id="goals" width="360" height="260"></canvas><p class="note">One row per worker, one column per goal value (blue −1, white 0, red +1), the goal its sub-managers sent at this step.</p></div></div>
<script>
const steps = {steps}, goals = {goals}, names = {names};
const frames = document.querySelectorAll('#scene .frame');
let t = 0, playing = true, last = 0;
const slider = document.getElementById('slider'), label = document.getElementById('label');
const cv = document.getElementById('goals'), cx = cv.getContext('2d');
function drawGoals(k) {{
  cx.clearRect(0, 0, cv.width, cv.height);
  const g = goals[Math.min(k, goals.length - 1)] || [];
  if (!g.length) {{ cx.fillText('no goals (flat model)', 10, 20); return; }}
  const rows = g.length, cols = g[0].length, cw = (cv.width - 90) / cols, ch = Math.min(28, (cv.height - 10) / rows);
  for (let i = 0; i < rows; i++) {{
    cx.fillStyle = '#222'; cx.font = '11px sans-serif'; cx.fillText(names[i] || ('worker ' + i), 0, i * ch + ch * 0.65);
    for (let j = 0; j < cols; j++) {{
      const v = Math.max(-1, Math.min(1, g[i][j]));
      const r = v > 0 ? 255 : Math.round(255 * (1 + v)), b = v < 0 ? 255 : Math.round(255 * (1 - v)), gg = Math.round(255 * (1 - Math.abs(v)));
      cx.fillStyle = `rgb(${{r}},${{gg}},${{b}})`; cx.fillRect(90 + j * cw, i * ch, cw - 1, ch - 1);
    }}
  }}
}}
function show(k) {{
  frames[t].style.display = 'none'; t = k; frames[t].style.display = '';
  slider.value = t; label.textContent = 'step ' + t + ' / ' + steps; drawGoals(Math.max(0, t - 1));
}}
function tick(now) {{
  const speed = parseFloat(document.getElementById('speed').value);
  if (playing && now - last > 1000 / (50 * speed)) {{ last = now; show((t + 1) % frames.length); }}
  requestAnimationFrame(tick);
}}
document.getElementById('play').onclick = () => {{ playing = !playing; document.getElementById('play').textContent = playing ? 'pause' : 'play'; }};
slider.oninput = () => {{ playing = false; document.getElementById('play').textContent = 'play'; show(parseInt(slider.value)); }};
show(0); requestAnimationFrame(tick);
</script>
</body></html>
"#,
        goals = goals_json(traj),
    )
}

/// Draws a filmstrip of `count` evenly spaced frames into a PNG.
fn filmstrip(
    path: &Path,
    colours: &[(u8, u8, u8)],
    frames: &[Frame],
    count: usize,
) -> Result<(), String> {
    use plotters::prelude::*;
    crate::report::plot::register_font();
    let count = count.clamp(1, frames.len());
    let (tw, th) = (300u32, 320u32);
    let v = View {
        scale: 110.0,
        width: tw as f64,
        height: th as f64,
        ground: th as f64 - 60.0,
    };
    let root = BitMapBackend::new(path, (tw * count as u32, th)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let x0 = frames[0].x;
    let tiles = root.split_evenly((1, count));
    for (k, tile) in tiles.iter().enumerate() {
        let t = if count == 1 {
            0
        } else {
            k * (frames.len() - 1) / (count - 1)
        };
        let f = &frames[t];
        let cam = f.torso.0;
        tile.fill(&RGBColor(247, 249, 252)).map_err(e)?;
        tile.draw(&Rectangle::new(
            [(0, v.ground as i32), (tw as i32, th as i32)],
            RGBColor(228, 224, 216).filled(),
        ))
        .map_err(e)?;
        tile.draw(&PathElement::new(
            vec![(0, v.ground as i32), (tw as i32, v.ground as i32)],
            BLACK.stroke_width(2),
        ))
        .map_err(e)?;
        let px = |q: (f64, f64)| {
            let (x, y) = v.project(cam, q);
            (x.round() as i32, y.round() as i32)
        };
        for (g, s) in &f.shapes {
            let (r, gr, b) = colours[*g];
            let c = RGBColor(r, gr, b);
            match s {
                Shape2::Stroke { a, b: end, radius } => {
                    let w = ((2.0 * radius * v.scale).round() as u32).max(1);
                    tile.draw(&PathElement::new(vec![px(*a), px(*end)], c.stroke_width(w)))
                        .map_err(e)?;
                    for p in [*a, *end] {
                        tile.draw(&Circle::new(px(p), (w / 2).max(1), c.filled()))
                            .map_err(e)?;
                    }
                }
                Shape2::Disc { c: centre, radius } => {
                    let rr = ((radius * v.scale).round() as u32).max(1);
                    tile.draw(&Circle::new(px(*centre), rr, c.filled()))
                        .map_err(e)?;
                }
                Shape2::Polygon(pts) => {
                    tile.draw(&Polygon::new(
                        pts.iter().map(|&q| px(q)).collect::<Vec<_>>(),
                        c.filled(),
                    ))
                    .map_err(e)?;
                }
            }
        }
        let style = ("sans-serif", 15).into_font().color(&BLACK);
        tile.draw(&Text::new(format!("step {t}"), (10, 10), style.clone()))
            .map_err(e)?;
        tile.draw(&Text::new(
            format!("walked {:.2} m", f.x - x0),
            (10, th as i32 - 30),
            style,
        ))
        .map_err(e)?;
    }
    root.present().map_err(e)
}

/// Renders a trajectory file: `OUT_DIR/STEM.html` and `OUT_DIR/STEM-filmstrip.png`.
pub fn render(
    traj_path: &Path,
    out_dir: Option<&Path>,
    model: Option<&Path>,
    film_frames: usize,
) -> Result<RenderOutput, RenderError> {
    let traj = Trajectory::read(traj_path)?;
    let (colours, frames) = frames(&traj, model)?;
    let dir = out_dir.map(Path::to_path_buf).unwrap_or_else(|| {
        traj_path
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
    });
    let write_err = |p: &Path, m: String| RenderError::Write {
        path: p.display().to_string(),
        message: m,
    };
    std::fs::create_dir_all(&dir).map_err(|e| write_err(&dir, e.to_string()))?;
    let stem = traj_path.file_stem().map_or_else(
        || "trajectory".to_string(),
        |s| s.to_string_lossy().into_owned(),
    );
    let title = format!(
        "{} · {} · generation {}",
        traj.header
            .get("env")
            .and_then(Value::as_str)
            .unwrap_or("?"),
        traj.header
            .get("model")
            .and_then(Value::as_str)
            .unwrap_or("?"),
        traj.header
            .get("generation")
            .and_then(Value::as_u64)
            .unwrap_or(0)
    );
    let html = dir.join(format!("{stem}.html"));
    std::fs::write(&html, page(&traj, &colours, &frames, &title))
        .map_err(|e| write_err(&html, e.to_string()))?;
    let strip = dir.join(format!("{stem}-filmstrip.png"));
    filmstrip(&strip, &colours, &frames, film_frames).map_err(|m| write_err(&strip, m))?;
    let x0 = frames[0].x;
    Ok(RenderOutput {
        html,
        filmstrip: strip,
        frames: frames.len(),
        distance: frames.last().map_or(0.0, |f| f.x - x0),
    })
}
