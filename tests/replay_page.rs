//! The replay page (`replay.html`): its data against the run's own records,
//! and the page itself driven in a real browser (Chromium over the DevTools
//! protocol).

mod support;

use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use support::swarm;
use swarm_common::math::hypot;

/// A run of case 4 with lossy, late links and particle snapshots, into `dir`.
fn faulty_run(dir: &Path, extra: &[&str]) {
    let _ = std::fs::remove_dir_all(dir);
    let mut cmd = swarm();
    cmd.args(["run", "configs/case4.toml", "--in-process", "--seed", "3", "--out"]).arg(dir);
    for set in [
        "comm.drop_probability=0.3",
        "comm.jitter=\"uniform\"",
        "comm.jitter_steps=2.0",
        "output.particle_steps=[10, 30]",
    ]
    .iter()
    .chain(extra)
    {
        cmd.args(["--set", set]);
    }
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
}

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// The page's data, read back out of replay.html.
fn page_data(dir: &Path) -> Value {
    let html = std::fs::read_to_string(dir.join("replay.html")).unwrap();
    let start = html.find(r#"<script id="data" type="application/json">"#).unwrap();
    let body = &html[start..];
    let body = &body[body.find('>').unwrap() + 1..body.find("</script>").unwrap()];
    serde_json::from_str(&body.replace("<\\/", "</")).unwrap()
}

#[test]
fn the_messages_drawn_are_the_ones_the_robots_links_counted() {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-data");
    // Loss, jitter beyond the lag window, bursts and a range limit: every fate occurs.
    for (name, extra) in [
        ("iid", vec![]),
        ("bursty", vec!["comm.burst=true", "comm.max_lag_steps=1"]),
        ("range", vec!["comm.range_m=60.0"]),
    ] {
        let dir = root.join(name);
        faulty_run(&dir, &extra);
        let data = page_data(&dir);
        let comm = read_json(&dir.join("summary.json"))["comm"].clone();
        // Per directed link: the page's fates against the receiver's own counters.
        let mut per_link: std::collections::BTreeMap<(u64, u64), [u64; 4]> = Default::default();
        let mut fates = [0u64; 4];
        for (step, events) in data["comm"].as_array().unwrap().iter().enumerate() {
            for e in events.as_array().unwrap().chunks(4) {
                let (from, to, taken, fate) =
                    (e[0].as_u64().unwrap(), e[1].as_u64().unwrap(), e[2].as_u64().unwrap(), e[3].as_u64().unwrap());
                // Drawn at the step it arrived or was lost: never before it was taken, on time only at it.
                assert!(taken <= step as u64, "{name}: a message of step {taken} drawn at step {step}");
                assert_eq!(
                    fate == 0 || fate == 2,
                    taken == step as u64,
                    "{name}: fate {fate} of step {taken} at {step}"
                );
                per_link.entry((from, to)).or_default()[fate as usize] += 1;
                fates[fate as usize] += 1;
            }
        }
        let links = comm["links"].as_array().unwrap();
        assert_eq!(per_link.len(), links.len(), "{name}: links");
        for l in links {
            let key = (l["from"].as_u64().unwrap(), l["to"].as_u64().unwrap());
            let f = per_link.get(&key).copied().unwrap_or_default();
            let got = json!({"delivered": f[0] + f[1], "delayed": f[1], "dropped": f[2], "too_late": f[3]});
            let want = json!({"delivered": l["delivered"], "delayed": l["delayed"], "dropped": l["dropped"], "too_late": l["too_late"]});
            assert_eq!(got, want, "{name}: link {key:?}: the page's messages against the receiver's counters");
        }
        assert!(fates[0] > 0 && fates[1] > 0 && fates[2] > 0, "{name}: {fates:?}");
        if name == "bursty" {
            assert!(fates[3] > 0, "{name}: no message arrived too late: {fates:?}");
        }
        // Plans: every robot's, every step but the last (the final state has none).
        let steps = data["steps"].as_u64().unwrap() as usize;
        for (r, plans) in data["plans"].as_array().unwrap().iter().enumerate() {
            let filled = plans.as_array().unwrap().iter().filter(|p| !p.as_array().unwrap().is_empty()).count();
            assert_eq!(filled, steps - 1, "{name}: robot {r}'s plans");
        }
        assert_eq!(data["particles"].as_object().unwrap().len(), 2, "{name}: particle snapshots");
    }
}

#[test]
fn plot_writes_the_page_again_from_the_run_directory() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-plot");
    faulty_run(&dir, &[]);
    let first = std::fs::read(dir.join("replay.html")).unwrap();
    std::fs::remove_file(dir.join("replay.html")).unwrap();
    let st = swarm().arg("plot").arg(&dir).status().unwrap();
    assert!(st.success());
    assert!(std::fs::read(dir.join("replay.html")).unwrap() == first, "swarm plot wrote a different page");
    // No network: nothing is loaded from anywhere.
    let html = String::from_utf8(first).unwrap();
    for pattern in ["http://", "https://", "src=", "@import"] {
        assert!(!html.contains(pattern), "the page refers to {pattern}");
    }
}

/// The run of configs/crowd/crossing3.toml (three obstacles, the third with D = 8 m) in `dir`.
fn crossing3_run(dir: &Path) {
    let _ = std::fs::remove_dir_all(dir);
    let out = swarm().args(["run", "configs/crowd/crossing3.toml", "--in-process", "--out"]).arg(dir).output().unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// A CSV file as its header and rows.
fn csv_rows(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines().map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>());
    (lines.next().unwrap(), lines.collect())
}

/// `v` as the page keeps it (4 decimals).
fn kept(v: &str) -> f64 {
    (v.parse::<f64>().unwrap() * 1e4).round() / 1e4
}

#[test]
fn the_page_of_several_obstacles_holds_each_track_its_d_and_the_main_robots_estimates() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-crossing3");
    crossing3_run(&dir);
    let data = page_data(&dir);
    assert!(data.get("obstacle").is_none(), "the one-obstacle track in a page of several");
    assert_eq!(data["Ds"], json!([10.0, 10.0, 8.0]));
    assert_eq!(data["D"], json!(10.0));
    let html = std::fs::read_to_string(dir.join("replay.html")).unwrap();
    assert!(html.contains("function obstacleOf(") && !html.contains("/*OBSTACLES*/"));
    // Every obstacle's track is trajectory.csv's.
    let (header, rows) = csv_rows(&dir.join("trajectory.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let mut checked = 0;
    for row in &rows {
        let Some(j) = row[col("entity")].strip_prefix("obstacle") else { continue };
        let (j, k): (usize, usize) = (j.parse().unwrap(), row[col("step")].parse().unwrap());
        let track = &data["obstacles"][j];
        for field in ["px", "py", "vx", "vy"] {
            assert_eq!(track[field][k].as_f64(), Some(kept(&row[col(field)])), "obstacle {j} {field} at step {k}");
        }
        checked += 1;
    }
    assert_eq!(checked, 3 * data["steps"].as_u64().unwrap(), "three obstacle rows per step");
    // The main robot's estimate of each obstacle is estimates.csv's, null where it had none;
    // every robot's of obstacle 0 is in its own track.
    let (header, rows) = csv_rows(&dir.join("estimates.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let mut had = [0u64; 3];
    for row in &rows {
        let (k, r, j): (usize, usize, usize) = (
            row[col("step")].parse().unwrap(),
            row[col("robot")].parse().unwrap(),
            row[col("obstacle")].parse().unwrap(),
        );
        for (short, csv) in
            [("ex", "est_px"), ("ey", "est_py"), ("cxx", "est_cxx"), ("cxy", "est_cxy"), ("cyy", "est_cyy")]
        {
            let want = Some(kept(&row[col(csv)]));
            if r == 0 {
                assert_eq!(
                    data["estimates"][j][short][k].as_f64(),
                    want,
                    "main robot, obstacle {j}, {short}, step {k}"
                );
            }
            if j == 0 {
                assert_eq!(data["robot"][r][short][k].as_f64(), want, "robot {r}'s track, {short}, step {k}");
            }
        }
        had[j] += u64::from(r == 0);
    }
    for (j, n) in had.iter().enumerate() {
        let drawn = data["estimates"][j]["ex"].as_array().unwrap().iter().filter(|v| !v.is_null()).count();
        assert_eq!(drawn as u64, *n, "obstacle {j}: the main robot's estimates");
        assert!(*n > 0, "the main robot never saw obstacle {j}");
    }
}

/// The run of configs/crowd/corridor.toml (four walls 0.5 m thick: the corridor's sides and a
/// cross wall with a doorway; two obstacles) in `dir`.
fn corridor_run(dir: &Path) {
    let _ = std::fs::remove_dir_all(dir);
    let out = swarm().args(["run", "configs/crowd/corridor.toml", "--in-process", "--out"]).arg(dir).output().unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn the_page_of_a_run_with_a_map_holds_every_shape_and_only_then_its_code() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-corridor");
    corridor_run(&dir);
    let data = page_data(&dir);
    let map = support::map_of(&dir);
    assert_eq!(map.len(), 4, "the corridor's four walls");
    let want: Vec<Vec<f64>> =
        map.iter().map(|v| v.iter().flat_map(|&(x, y)| [x, y]).map(|c| (c * 1e4).round() / 1e4).collect()).collect();
    assert_eq!(data["map"], json!(want), "each wall's rectangle, m");
    let html = std::fs::read_to_string(dir.join("replay.html")).unwrap();
    assert!(html.contains("function mapShape(") && !html.contains("/*MAP*/"));
    // A run without a map: no map in the data, none of its code.
    let open = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-crossing3-open");
    crossing3_run(&open);
    assert!(page_data(&open).get("map").is_none());
    let html = std::fs::read_to_string(open.join("replay.html")).unwrap();
    assert!(!html.contains("function mapShape(") && !html.contains("/*MAP*/"));
}

#[test]
fn a_sweep_summary_page_links_every_run_and_plots_the_rate_and_every_metric_against_every_axis() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sweep-summary");
    let _ = std::fs::remove_dir_all(&out);
    let st = swarm()
        .args(["sweep", "configs/case4.toml", "--seeds", "0..2", "--jobs", "2", "--out"])
        .arg(&out)
        .args(["--grid", "comm.drop_probability=0,0.5", "--grid", "comm.delay_steps=0,1"])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let html = std::fs::read_to_string(out.join("summary.html")).unwrap();
    for label in ["comm.drop_probability=0 comm.delay_steps=0", "comm.drop_probability=0.5 comm.delay_steps=1"] {
        assert!(html.contains(&format!("<td>case4 {label}</td>")), "no row for {label}");
    }
    // Every link leads to a replay page that exists: 4 grid points x 2 seeds.
    let links: Vec<&str> = html.split("href=\"").skip(1).map(|s| &s[..s.find('"').unwrap()]).collect();
    assert_eq!(links.len(), 8, "{links:?}");
    for l in &links {
        assert!(out.join(l).is_file(), "{l} does not exist");
    }
    // The margin-violation rate and six metrics against each of the two axes, each a figure
    // with its error bars.
    assert_eq!(html.matches("<svg").count(), 2 * 7);
    assert_eq!(html.matches("margin-violation rate (95 % Wilson)").count(), 2);
    assert!(
        html.contains("<h2>Against comm.drop_probability</h2>") && html.contains("<h2>Against comm.delay_steps</h2>")
    );
    for pattern in ["http://", "https://", "<script"] {
        let outside_svg: String = html.split("<svg").map(|s| s.split("</svg>").last().unwrap()).collect();
        assert!(!outside_svg.contains(pattern), "summary.html refers to {pattern}");
    }
}

// ---------------------------------------------------------------------------------------------
// Chromium over the DevTools protocol
// ---------------------------------------------------------------------------------------------

/// The Chromium binary, if installed.
fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("SWARM_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .flat_map(|name| std::env::split_paths(&path).map(move |d| d.join(name)))
        .find(|p| p.is_file())
}

/// A headless Chromium with one page, killed (with its whole process group) on drop.
struct Browser {
    child: Child,
    ws: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
    next_id: u64,
    events: Vec<Value>,
}

impl Browser {
    fn launch(bin: &Path, profile: &Path) -> Browser {
        use std::os::unix::process::CommandExt;
        let _ = std::fs::remove_dir_all(profile);
        let mut child = Command::new(bin)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                "--window-size=1400,1000",
                "--force-device-scale-factor=1",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .process_group(0)
            .spawn()
            .expect("starting chromium");
        // Chromium says where DevTools listen on stderr; the rest of stderr is drained by a thread.
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let deadline = Instant::now() + Duration::from_secs(60);
        let port: u16 = loop {
            assert!(Instant::now() < deadline, "chromium did not open DevTools within 60 s");
            let line = lines.next().expect("chromium exited before opening DevTools").unwrap();
            if let Some(url) = line.strip_prefix("DevTools listening on ws://127.0.0.1:") {
                break url.split('/').next().unwrap().parse().unwrap();
            }
        };
        std::thread::spawn(move || for _ in lines {});
        let list = http_get(port, "/json/list");
        let pages: Vec<Value> = serde_json::from_str(&list).unwrap();
        let url = pages.iter().find(|p| p["type"] == "page").expect("a page target")["webSocketDebuggerUrl"]
            .as_str()
            .unwrap()
            .to_string();
        let (ws, _) = tungstenite::connect(url.as_str()).expect("connecting to the page's DevTools");
        if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        }
        Browser { child, ws, next_id: 1, events: Vec::new() }
    }

    /// Sends one command and waits for its answer, keeping the events that arrive meanwhile.
    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let msg = json!({"id": id, "method": method, "params": params}).to_string();
        self.ws.send(tungstenite::Message::text(msg)).unwrap();
        loop {
            let m = self.ws.read().unwrap_or_else(|e| panic!("{method}: no answer from chromium: {e}"));
            let Ok(text) = m.to_text() else { continue };
            let v: Value = serde_json::from_str(text).unwrap();
            if v["id"] == id {
                assert!(v.get("error").is_none(), "{method}: {}", v["error"]);
                return v["result"].clone();
            }
            if v.get("method").is_some() {
                self.events.push(v);
            }
        }
    }

    /// Waits for an event named `method`.
    fn wait_event(&mut self, method: &str) {
        if let Some(i) = self.events.iter().position(|e| e["method"] == method) {
            self.events.remove(i);
            return;
        }
        loop {
            let m = self.ws.read().unwrap_or_else(|e| panic!("waiting for {method}: {e}"));
            let Ok(text) = m.to_text() else { continue };
            let v: Value = serde_json::from_str(text).unwrap();
            if v["method"] == method {
                return;
            }
            if v.get("method").is_some() {
                self.events.push(v);
            }
        }
    }

    /// Evaluates `expr` in the page and returns its value.
    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({"expression": expr, "returnByValue": true}));
        assert!(r.get("exceptionDetails").is_none(), "evaluating {expr}: {}", r["exceptionDetails"]);
        r["result"]["value"].clone()
    }

    fn key(&mut self, key: &str, code: &str, key_code: u32) {
        for kind in ["keyDown", "keyUp"] {
            let text = if key == " " && kind == "keyDown" { " " } else { "" };
            self.call(
                "Input.dispatchKeyEvent",
                json!({"type": kind, "key": key, "code": code, "windowsVirtualKeyCode": key_code, "text": text}),
            );
        }
    }

    fn click(&mut self, x: f64, y: f64) {
        self.call("Input.dispatchMouseEvent", json!({"type": "mouseMoved", "x": x, "y": y}));
        for kind in ["mousePressed", "mouseReleased"] {
            self.call(
                "Input.dispatchMouseEvent",
                json!({"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1}),
            );
        }
    }

    /// A PNG of the page (or of `clip`: x, y, width, height in CSS pixels).
    fn screenshot(&mut self, clip: Option<[f64; 4]>) -> Vec<u8> {
        use base64::Engine;
        let mut params = json!({"format": "png"});
        if let Some([x, y, width, height]) = clip {
            params["clip"] = json!({"x": x, "y": y, "width": width, "height": height, "scale": 1});
        }
        let r = self.call("Page.captureScreenshot", params);
        base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().unwrap()).unwrap()
    }

    /// JavaScript errors the page raised so far (exceptions and console errors).
    fn errors(&self) -> Vec<String> {
        self.events
            .iter()
            .filter_map(|e| match e["method"].as_str()? {
                "Runtime.exceptionThrown" => Some(e["params"]["exceptionDetails"].to_string()),
                "Runtime.consoleAPICalled" if e["params"]["type"] == "error" => Some(e["params"]["args"].to_string()),
                "Log.entryAdded" if e["params"]["entry"]["level"] == "error" => Some(e["params"]["entry"].to_string()),
                _ => None,
            })
            .collect()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.ws.send(tungstenite::Message::text(json!({"id": 0, "method": "Browser.close"}).to_string()));
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        // The whole group: the renderer and GPU helpers too.
        let _ = nix::sys::signal::killpg(nix::unistd::Pid::from_raw(self.child.id() as i32), nix::sys::signal::SIGKILL);
        let _ = self.child.wait();
    }
}

fn http_get(port: u16, path: &str) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n").unwrap();
    // Read the head, then exactly Content-Length bytes (the server may keep the connection open).
    let mut r = BufReader::new(s);
    let mut length = 0;
    loop {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        let line = line.trim_end();
        if line.is_empty() {
            break;
        }
        if let Some((k, v)) = line.split_once(':')
            && k.eq_ignore_ascii_case("content-length")
        {
            length = v.trim().parse().unwrap();
        }
    }
    let mut body = vec![0; length];
    r.read_exact(&mut body).unwrap();
    String::from_utf8(body).unwrap()
}

/// The scene canvas: its size, how many pixels are not background, how many
/// colours, how many are exactly the main robot's and the obstacle's colours
/// (the grid alone has neither), and a hash of its pixels (FNV-1a).
const FRAME: &str = r#"(() => {
  const c = document.getElementById("scene"), d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  let inked = 0, main = 0, obstacle = 0, h = 2166136261; const colours = new Set();
  for (let i = 0; i < d.length; i += 4) {
    if (d[i] === 0x1f && d[i + 1] === 0x5e && d[i + 2] === 0xaa) main++;
    if (d[i] === 0x22 && d[i + 1] === 0x22 && d[i + 2] === 0x22) obstacle++;
    if (d[i] !== 255 || d[i + 1] !== 255 || d[i + 2] !== 255) { inked++; colours.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]); }
    h = Math.imul(h ^ d[i] ^ (d[i + 1] << 8) ^ (d[i + 2] << 16), 16777619) >>> 0;
  }
  return { width: c.width, height: c.height, inked, main, obstacle, colours: colours.size, hash: h };
})()"#;

fn rect_of(b: &mut Browser, selector: &str) -> [f64; 4] {
    let r = b.eval(&format!(
        "(() => {{ const r = document.querySelector({selector:?}).getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; }})()"
    ));
    let v: Vec<f64> = r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    [v[0], v[1], v[2], v[3]]
}

/// The read-out's value of `field` as a number.
fn shown(b: &mut Browser, field: &str) -> f64 {
    let text = b.eval(&format!("document.querySelector('[data-field={field}]').textContent"));
    let text = text.as_str().unwrap();
    text.parse().unwrap_or_else(|_| panic!("read-out {field} = {text:?} is not a number"))
}

/// The Chromium to drive, or `None` (the test is skipped, and says so) when none is installed
/// and `SWARM_REQUIRE_BROWSER` is not set.
fn chromium_for(test: &str) -> Option<PathBuf> {
    let bin = chromium();
    if bin.is_none() {
        assert!(
            std::env::var_os("SWARM_REQUIRE_BROWSER").is_none(),
            "SWARM_REQUIRE_BROWSER is set but no chromium is installed"
        );
        eprintln!("SKIPPED {test}: no chromium on PATH (apt-get install chromium; .ci/run installs it)");
    }
    bin
}

/// A headless Chromium with `page` loaded (its profile in `profile`).
fn open_page(bin: &Path, profile: &Path, page: &Path) -> Browser {
    let mut b = Browser::launch(bin, profile);
    for domain in ["Page.enable", "Runtime.enable", "Log.enable"] {
        b.call(domain, json!({}));
    }
    let url = format!("file://{}", std::fs::canonicalize(page).unwrap().display());
    b.call("Page.navigate", json!({"url": url}));
    b.wait_event("Page.loadEventFired");
    b
}

#[test]
fn the_page_works_in_a_real_browser() {
    let Some(bin) = chromium_for("the_page_works_in_a_real_browser") else { return };
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-browser");
    let run = out.join("run");
    faulty_run(&run, &[]);
    let mut b = open_page(&bin, &out.join("profile"), &run.join("replay.html"));

    // Not blank: the scene is drawn, in many colours, over a real area.
    let f0 = b.eval(FRAME);
    let (w, h) = (f0["width"].as_f64().unwrap(), f0["height"].as_f64().unwrap());
    assert!(w >= 400.0 && h >= 400.0, "scene is {w} x {h}");
    assert!(f0["inked"].as_f64().unwrap() > 0.01 * w * h, "the scene is blank: {f0}");
    assert!(f0["colours"].as_u64().unwrap() > 10, "the scene has few colours: {f0}");
    // The main robot (its path and dot) and the obstacle are drawn, not only the grid.
    assert!(
        f0["main"].as_u64().unwrap() > 100 && f0["obstacle"].as_u64().unwrap() > 50,
        "no robot or obstacle drawn: {f0}"
    );
    let scene = rect_of(&mut b, "#scene");
    std::fs::write(out.join("page-step0.png"), b.screenshot(None)).unwrap();
    let shot0 = b.screenshot(Some(scene));

    // The keyboard moves the slider, and the frame changes with it.
    b.eval("document.getElementById('scene').focus()");
    for _ in 0..10 {
        b.key("ArrowRight", "ArrowRight", 39);
    }
    assert_eq!(b.eval("document.getElementById('slider').value"), json!("10"));
    let f10 = b.eval(FRAME);
    assert_ne!(f10["hash"], f0["hash"], "moving to step 10 did not change the frame");
    let shot10 = b.screenshot(Some(scene));
    assert!(shot10 != shot0, "the screenshots of steps 0 and 10 are identical");
    std::fs::write(out.join("page-step10.png"), b.screenshot(None)).unwrap();

    // The numbers shown at step 10 are trajectory.csv's.
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let row = |entity: &str| -> Vec<f64> {
        let line = csv.lines().find(|l| l.starts_with("10,") && l.split(',').nth(2) == Some(entity)).unwrap();
        line.split(',').map(|f| f.parse().unwrap_or(f64::NAN)).collect()
    };
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (main, obstacle) = (row("robot0"), row("obstacle"));
    let expected = [
        ("px", main[col("px")]),
        ("py", main[col("py")]),
        ("vx", main[col("vx")]),
        ("vy", main[col("vy")]),
        ("speed", hypot(main[col("vx")], main[col("vy")])),
        ("ex", main[col("est_px")]),
        ("ey", main[col("est_py")]),
        ("error", hypot(main[col("est_px")] - obstacle[col("px")], main[col("est_py")] - obstacle[col("py")])),
        ("distance", hypot(main[col("px")] - obstacle[col("px")], main[col("py")] - obstacle[col("py")])),
    ];
    assert_eq!(b.eval("document.querySelector('[data-field=step]').textContent"), json!("10"));
    for (field, want) in expected {
        let got = shown(&mut b, field);
        // Two decimals shown, of data kept to four.
        assert!((got - want).abs() <= 0.0051, "step 10, {field}: shown {got}, trajectory.csv {want}");
    }

    // A layer toggle, clicked with the mouse, changes the frame.
    let [x, y, cw, ch] = rect_of(&mut b, "#layer-paths");
    b.click(x + cw / 2.0, y + ch / 2.0);
    assert_eq!(b.eval("document.getElementById('layer-paths').checked"), json!(false));
    let hidden = b.eval(FRAME);
    assert_ne!(hidden["hash"], f10["hash"], "hiding the paths did not change the frame");
    assert!(hidden["inked"].as_f64() < f10["inked"].as_f64(), "hiding the paths drew more");
    std::fs::write(out.join("page-paths-hidden.png"), b.screenshot(None)).unwrap();
    b.click(x + cw / 2.0, y + ch / 2.0);
    assert_eq!(b.eval(FRAME)["hash"], f10["hash"], "showing the paths again did not restore the frame");

    // The keyboard toggles a layer too: space on a focused check box (and does not play).
    b.eval("document.getElementById('layer-estimates').focus()");
    b.key(" ", "Space", 32);
    assert_eq!(b.eval("document.getElementById('layer-estimates').checked"), json!(false));
    assert_eq!(b.eval("document.getElementById('play').getAttribute('aria-label')"), json!("Play"));
    assert_ne!(b.eval(FRAME)["hash"], f10["hash"], "hiding the estimates did not change the frame");
    b.key(" ", "Space", 32);
    assert_eq!(b.eval("document.getElementById('layer-estimates').checked"), json!(true));

    // Hovering the main robot names it.
    let at = b.eval(
        "(() => { const s = robotState(0, 10), [x, y] = toScreen(s.px, s.py), r = document.getElementById('scene').getBoundingClientRect(); return [r.x + x * r.width / document.getElementById('scene').width, r.y + y * r.height / document.getElementById('scene').height]; })()",
    );
    let (hx, hy) = (at[0].as_f64().unwrap(), at[1].as_f64().unwrap());
    b.call("Input.dispatchMouseEvent", json!({"type": "mouseMoved", "x": hx, "y": hy}));
    let tip = b.eval("document.getElementById('tooltip').textContent");
    assert!(tip.as_str().unwrap().starts_with("robot 0 (main), step 10"), "tooltip: {tip}");

    // Space plays (the step advances) and pauses.
    b.eval("document.getElementById('scene').focus()");
    b.key(" ", "Space", 32);
    assert_eq!(b.eval("document.getElementById('play').getAttribute('aria-label')"), json!("Pause"));
    let deadline = Instant::now() + Duration::from_secs(10);
    while b.eval("document.getElementById('slider').value") == json!("10") {
        assert!(Instant::now() < deadline, "playing did not advance the step within 10 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    b.key(" ", "Space", 32);
    assert_eq!(b.eval("document.getElementById('play').getAttribute('aria-label')"), json!("Play"));

    // Clicking the slider's track at three quarters moves there, and the frame with it.
    let before = b.eval(FRAME);
    let [sx, sy, sw, sh] = rect_of(&mut b, "#slider");
    b.click(sx + 0.75 * sw, sy + sh / 2.0);
    let at: u64 = b.eval("document.getElementById('slider').value").as_str().unwrap().parse().unwrap();
    assert!((25..=40).contains(&at), "a click at 3/4 of the slider went to step {at}");
    let info = b.eval("document.getElementById('stepinfo').textContent");
    assert_eq!(info.as_str().unwrap().split(' ').nth(1), Some(at.to_string().as_str()), "{info}");
    assert_ne!(b.eval(FRAME)["hash"], before["hash"], "clicking the slider did not change the frame");

    let errors = b.errors();
    assert!(errors.is_empty(), "the page raised JavaScript errors: {errors:?}");
    eprintln!("screenshots in {}", out.display());
}

/// At the current step, for each obstacle: whether its dot is drawn (the obstacle's colour at its
/// centre, which it gives too), how many of 360 rays from its centre cross a red pixel within 2 px of the radius of its
/// own D and of the other D (10 m or 8 m), and how many pixels in the main robot's colour lie
/// within 2 px of the main robot's estimate of it (the + at its mean).
const OBSTACLES_PROBE: &str = r#"(() => {
  const c = document.getElementById("scene"), d = ctx.getImageData(0, 0, c.width, c.height).data;
  const px = (x, y) => { x = Math.round(x); y = Math.round(y); if (x < 0 || y < 0 || x >= c.width || y >= c.height) return null; const i = 4 * (y * c.width + x); return [d[i], d[i + 1], d[i + 2]]; };
  return D.obstacles.map((_, j) => {
    const o = obstacleOf(j, step), [sx, sy] = toScreen(o.px, o.py), e = estimateOf(j, step);
    const ring = (r) => { let n = 0; for (let a = 0; a < 360; a++) { for (let dr = -2; dr <= 2; dr++) { const t = (a * Math.PI) / 180, p = px(sx + (r + dr) * Math.cos(t), sy + (r + dr) * Math.sin(t)); if (p && p[0] > 150 && p[1] < 110 && p[2] < 110) { n++; break; } } } return n; };
    let estimate = 0;
    if (e) { const [ex, ey] = toScreen(e.ex, e.ey); for (let dx = -2; dx <= 2; dx++) for (let dy = -2; dy <= 2; dy++) { const p = px(ex + dx, ey + dy); if (p && p[0] === 0x1f && p[1] === 0x5e && p[2] === 0xaa) estimate++; } }
    const centre = px(sx, sy);
    // The obstacle's dark grey (#222222, give or take the canvas's rounding).
    const dark = !!centre && Math.max(...centre) < 60 && Math.max(...centre) - Math.min(...centre) < 8;
    return { dot: dark, own: ring(D.Ds[j] * scale()), other: ring((D.Ds[j] === 10 ? 8 : 10) * scale()), estimatePixels: estimate, centre };
  });
})()"#;

#[test]
fn the_page_draws_every_obstacle_in_a_real_browser() {
    let Some(bin) = chromium_for("the_page_draws_every_obstacle_in_a_real_browser") else { return };
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-browser-crossing3");
    let run = out.join("run");
    crossing3_run(&run);
    let mut b = open_page(&bin, &out.join("profile"), &run.join("replay.html"));
    assert_eq!(b.eval("D.obstacles.length"), json!(3));
    // A step where every robot is well clear (on screen) of every obstacle and of the main
    // robot's estimate of each, which it has of all three; the robots' dots cover nothing probed.
    let step = b.eval(
        r#"(() => { let best = null, clear = 0;
          for (let k = 1; k < S - 1; k++) {
            let near = Infinity, all = true;
            for (let j = 0; j < D.obstacles.length; j++) {
              const o = obstacleOf(j, k), e = estimateOf(j, k); if (!e) { all = false; break; }
              for (let r = 0; r < N; r++) { const s = robotState(r, k); if (!s) continue; const [rx, ry] = toScreen(s.px, s.py);
                for (const [x, y] of [[o.px, o.py], [e.ex, e.ey]]) { const [sx, sy] = toScreen(x, y); near = Math.min(near, Math.hypot(sx - rx, sy - ry)); } }
            }
            if (all && near > clear) { clear = near; best = k; }
          }
          return clear > 20 ? best : null; })()"#,
    );
    let step = step.as_u64().unwrap_or_else(|| panic!("no step with every obstacle clear of the robots"));
    b.eval(&format!("setStep({step})"));
    assert_eq!(b.eval("document.getElementById('slider').value"), json!(step.to_string()));
    std::fs::write(out.join("crossing3-step.png"), b.screenshot(None)).unwrap();
    let toggle = |b: &mut Browser, layer: &str| b.eval(&format!("document.getElementById('layer-{layer}').click()"));
    // Only the obstacles with their circles (and the robots' dots, drawn always).
    for layer in ["paths", "ticks", "estimates", "particles", "plan", "observerPlans", "messages", "labels"] {
        toggle(&mut b, layer);
    }
    let probe = b.eval(OBSTACLES_PROBE);
    for (j, p) in probe.as_array().unwrap().iter().enumerate() {
        assert_eq!(p["dot"], json!(true), "obstacle {j} is not drawn: {probe}");
        // Dashed 8 px on, 5 off: about 60 % of the circle at its own D, nothing at the other.
        assert!(p["own"].as_u64().unwrap() > 150, "obstacle {j}'s circle D is not drawn: {probe}");
        assert!(p["other"].as_u64().unwrap() < 30, "obstacle {j} has a circle of the other D: {probe}");
        assert_eq!(p["estimatePixels"], json!(0), "the estimates layer is off: {probe}");
    }
    // Only the estimates: the main robot's of each obstacle, its + at the mean.
    toggle(&mut b, "obstacle");
    toggle(&mut b, "estimates");
    let probe = b.eval(OBSTACLES_PROBE);
    for (j, p) in probe.as_array().unwrap().iter().enumerate() {
        assert_eq!(p["dot"], json!(false), "obstacle {j}'s dot with the obstacles' layer off: {probe}");
        assert!(
            p["estimatePixels"].as_u64().unwrap() >= 3,
            "the main robot's estimate of obstacle {j} is not drawn: {probe}"
        );
    }
    // The read-out gives the focused (main) robot's distance to each obstacle, as trajectory.csv.
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let at = |entity: &str| -> (f64, f64) {
        let l =
            csv.lines().find(|l| l.starts_with(&format!("{step},")) && l.split(',').nth(2) == Some(entity)).unwrap();
        let f: Vec<f64> = l.split(',').skip(3).take(2).map(|v| v.parse().unwrap()).collect();
        (f[0], f[1])
    };
    let main = at("robot0");
    for (j, field) in ["distance", "distance1", "distance2"].iter().enumerate() {
        let o = at(&format!("obstacle{j}"));
        let want = hypot(main.0 - o.0, main.1 - o.1);
        let got = shown(&mut b, field);
        assert!((got - want).abs() <= 0.0051, "step {step}, {field}: shown {got}, trajectory.csv {want}");
    }
    let errors = b.errors();
    assert!(errors.is_empty(), "the page raised JavaScript errors: {errors:?}");
}

/// For each of the map's shapes: how many of the screen columns (or rows, for a shape taller
/// than wide) across its box hold a grey pixel of the map (fill or outline, or their blend with
/// the white background) within 1 px of the box, and how many pixels at the doorway's centre
/// (75, 0) in the corridor, where no wall is, are grey; with whether every vertex is on screen.
const MAP_PROBE: &str = r#"(() => {
  const c = document.getElementById("scene"), d = ctx.getImageData(0, 0, c.width, c.height).data;
  const grey = (x, y) => { if (x < 0 || y < 0 || x >= c.width || y >= c.height) return false; const i = 4 * (y * c.width + x), [r, g, b] = [d[i], d[i + 1], d[i + 2]]; return Math.abs(r - g) < 6 && Math.abs(g - b) < 6 && r >= 100 && r <= 225; };
  const shapes = D.map.map((_, i) => {
    const pts = mapShape(i).map(([x, y]) => toScreen(x, y));
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    const [x0, x1, y0, y1] = [Math.floor(Math.min(...xs)) - 1, Math.ceil(Math.max(...xs)) + 1, Math.floor(Math.min(...ys)) - 1, Math.ceil(Math.max(...ys)) + 1];
    const wide = x1 - x0 >= y1 - y0;
    let hit = 0, lanes = 0;
    for (let a = wide ? x0 + 2 : y0 + 2; a <= (wide ? x1 - 2 : y1 - 2); a++) {
      lanes++;
      let any = false;
      for (let b = wide ? y0 : x0; b <= (wide ? y1 : x1) && !any; b++) any = wide ? grey(a, b) : grey(b, a);
      if (any) hit++;
    }
    const onScreen = pts.every(([x, y]) => x >= 0 && y >= 0 && x <= c.width && y <= c.height);
    return { hit, lanes, onScreen };
  });
  const [dx, dy] = toScreen(75, 0).map(Math.round);
  let door = 0;
  for (let x = dx - 3; x <= dx + 3; x++) for (let y = dy - 3; y <= dy + 3; y++) if (grey(x, y)) door++;
  return { shapes, door };
})()"#;

#[test]
fn the_page_draws_the_map_in_a_real_browser() {
    let Some(bin) = chromium_for("the_page_draws_the_map_in_a_real_browser") else { return };
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("replay-browser-corridor");
    let run = out.join("run");
    corridor_run(&run);
    let mut b = open_page(&bin, &out.join("profile"), &run.join("replay.html"));
    assert_eq!(b.eval("D.map.length"), json!(4));
    assert_eq!(b.eval("document.getElementById('layer-map').checked"), json!(true));
    let symbols = b.eval("document.getElementById('symbols').textContent");
    assert!(symbols.as_str().unwrap().contains("the map's walls and polygons (4 shapes)"), "{symbols}");
    std::fs::write(out.join("corridor-step0.png"), b.screenshot(None)).unwrap();
    // Only the map (and the robots' dots, drawn always): nothing else grey is on screen.
    let toggle = |b: &mut Browser, layer: &str| b.eval(&format!("document.getElementById('layer-{layer}').click()"));
    for layer in ["paths", "ticks", "obstacle", "estimates", "particles", "plan", "observerPlans", "messages", "labels"]
    {
        toggle(&mut b, layer);
    }
    let on = b.eval(MAP_PROBE);
    for (i, s) in on["shapes"].as_array().unwrap().iter().enumerate() {
        // The view holds the whole map, and each wall is drawn along all its length.
        assert_eq!(s["onScreen"], json!(true), "wall {i} is off screen: {on}");
        let (hit, lanes) = (s["hit"].as_u64().unwrap(), s["lanes"].as_u64().unwrap());
        assert!(lanes > 20 && hit == lanes, "wall {i} is not drawn along its length: {on}");
    }
    assert_eq!(on["door"], json!(0), "something grey in the doorway: {on}");
    // The map's layer off: the walls are gone; on again: the same frame as before.
    let before = b.eval(FRAME);
    toggle(&mut b, "map");
    let off = b.eval(MAP_PROBE);
    for (i, s) in off["shapes"].as_array().unwrap().iter().enumerate() {
        assert!(s["hit"].as_u64().unwrap() * 10 < s["lanes"].as_u64().unwrap(), "wall {i} with the map off: {off}");
    }
    toggle(&mut b, "map");
    assert_eq!(b.eval(FRAME)["hash"], before["hash"], "showing the map again did not restore the frame");
    // Zoomed in on the cross wall, 0.5 m thick: its fill, over the grid, at its centre line.
    b.eval("view.cx = 75; view.cy = 15; zoomBy(4); draw()");
    let at_wall = "(() => { const [x, y] = toScreen(75, 15).map(Math.round), p = ctx.getImageData(x, y, 1, 1).data; return [p[0], p[1], p[2]]; })()";
    assert_eq!(b.eval(at_wall), json!([180, 180, 180]), "the cross wall's fill at (75, 15)");
    // The map lies under what moves: the main robot's dot, put on the wall, is drawn over it.
    b.eval("D.robot[0].px[step] = 75; D.robot[0].py[step] = 15; draw()");
    assert_eq!(b.eval(at_wall), json!([0x1f, 0x5e, 0xaa]), "the main robot's dot is not over the wall");
    std::fs::write(out.join("corridor-zoomed.png"), b.screenshot(None)).unwrap();
    // The view holds the map, not only what moves: a shape far beyond the run comes into the
    // view reset, drawn whole.
    b.eval("D.map.push([400, 300, 420, 300, 420, 320, 400, 320]); computeBounds(); draw()");
    let far = b.eval(MAP_PROBE)["shapes"][4].clone();
    assert_eq!(far["onScreen"], json!(true), "a shape at (400, 300) is off screen after a reset: {far}");
    assert_eq!(far["hit"], far["lanes"], "a shape at (400, 300) is not drawn: {far}");
    let errors = b.errors();
    assert!(errors.is_empty(), "the page raised JavaScript errors: {errors:?}");
}
