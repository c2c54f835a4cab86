// sarbot dashboard: reads the dashboard's JSON API (itself only a reader of sar/center/**)
// and redraws when the center says its store changed (Server-Sent Events on /events).
"use strict";

const KINDS = { victim: "victims", obstacle: "obstacles", opening: "openings",
                inaccessible: "areas", hazard: "hazards" };
const COLUMNS = {
  victim: [["id", "id"], ["state", "state"], ["position", "position"], ["confidence", "confidence"],
           ["sightings", "sightings"], ["robots", "robots"], ["last seen", "last_seen"]],
  obstacle: [["id", "id"], ["label", "label"], ["position", "position"], ["confidence", "confidence"],
             ["robots", "robots"], ["last seen", "last_seen"]],
  opening: [["id", "id"], ["label", "label"], ["state", "state"], ["width m", "width"],
            ["passable", "passable"], ["position", "position"], ["last seen", "last_seen"]],
  inaccessible: [["id", "id"], ["position", "position"], ["description", "description"],
                 ["last seen", "last_seen"]],
  hazard: [["id", "id"], ["kind", "label"], ["position", "position"], ["description", "description"],
           ["last seen", "last_seen"]],
};
const TITLES = { victim: "Victims", obstacle: "Obstacles", opening: "Openings",
                 inaccessible: "Inaccessible areas", hazard: "Hazards" };
const VICTIM_STATES = ["confirmed", "candidate", "withdrawn"];
const SVG = "http://www.w3.org/2000/svg";
const WGS84_A = 6378137.0, WGS84_E2 = 6.69437999014e-3;

const view = { items: {}, robots: [], tracks: [], incidents: [], geo: null, selected: null, error: null };

// --- small helpers --------------------------------------------------------------------

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  for (const c of children) node.append(c instanceof Node ? c : String(c));
  return node;
}

function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  for (const c of children) node.append(c instanceof Node ? c : String(c));
  return node;
}

function ago(t) {
  if (t == null) return "-";
  const s = Math.max(0, Date.now() / 1000 - t);
  if (s < 60) return `${s.toFixed(0)} s ago`;
  if (s < 3600) return `${(s / 60).toFixed(0)} min ago`;
  return `${(s / 3600).toFixed(1)} h ago`;
}

function victimState(v) {
  return VICTIM_STATES.includes(v.state) ? v.state : "reported";  // before the center keeps states
}

function stateOf(kind, item) {
  if (kind === "victim") return victimState(item);
  return kind === "opening" ? item.state : null;
}

function cell(field, value) {
  if (value == null) return "-";
  if (field === "position") return `(${value[0].toFixed(2)}, ${value[1].toFixed(2)})`;
  if (field === "last_seen" || field === "t") return ago(value);
  if (typeof value === "number") return Number.isInteger(value) ? String(value) : value.toFixed(2);
  if (Array.isArray(value)) return value.join(", ");
  return String(value);
}

// Site metres ↔ latitude/longitude on the local tangent plane (services/center/geo.py).
function geoScale(origin) {
  const [lat0, lon0] = origin, s = Math.sin(lat0 * Math.PI / 180), w = 1 - WGS84_E2 * s * s;
  const m = WGS84_A * (1 - WGS84_E2) / Math.pow(w, 1.5), n = WGS84_A / Math.sqrt(w);
  return { lat: (y) => lat0 + (y / m) * 180 / Math.PI,
           lon: (x) => lon0 + (x / (n * Math.cos(lat0 * Math.PI / 180))) * 180 / Math.PI };
}

// --- reading --------------------------------------------------------------------------

function filters() {
  const f = {};
  for (const name of ["robot", "kind", "state", "since"]) f[name] = document.getElementById(`f-${name}`).value;
  return f;
}

async function fetchJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  const body = await r.json();
  if (!r.ok) throw new Error(body.error || `${url}: HTTP ${r.status}`);
  return body;
}

let inFlight = null, again = false;

async function refresh() {
  if (inFlight) { again = true; return inFlight; }
  inFlight = (async () => {
    do {
      again = false;
      const f = filters(), p = new URLSearchParams({ limit: "1000" });
      if (f.robot) p.set("robot", f.robot);
      if (f.since) p.set("since", f.since);
      try {
        const lists = await Promise.all(Object.entries(KINDS).map(
          async ([kind, key]) => [kind, (await fetchJSON(`/api/${key}?${p}`)).items]));
        const incidents = new URLSearchParams({ limit: "50" });
        if (f.robot) incidents.set("robot", f.robot);
        if (f.since) incidents.set("since", f.since);
        const [robots, timeline, stats, tracks] = await Promise.all([
          fetchJSON("/api/robots?limit=1000"), fetchJSON(`/api/incidents?${incidents}`),
          fetchJSON("/api/stats"), fetchJSON(`/api/tracks${f.robot ? `?robot=${f.robot}` : ""}`)]);
        view.items = Object.fromEntries(lists);
        view.robots = robots.items;
        view.tracks = tracks.items;
        view.incidents = timeline.items;
        view.geo = (stats.store || {}).geo_origin || null;
        view.error = null;
      } catch (exc) {
        view.error = String(exc.message || exc);
      }
      render();
    } while (again);
    inFlight = null;
  })();
  return inFlight;
}

function shown() {
  const f = filters(), out = [];
  for (const kind of Object.keys(KINDS)) {
    if (f.kind && f.kind !== kind) continue;
    for (const item of view.items[kind] || []) {
      if (f.state && stateOf(kind, item) !== f.state) continue;
      out.push([kind, item]);
    }
  }
  return out;
}

// --- drawing --------------------------------------------------------------------------

function niceStep(span, lines) {
  const raw = span / lines, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function drawMap(items) {
  const map = document.getElementById("map");
  const W = map.clientWidth || 800, H = map.clientHeight || 500;
  map.setAttribute("viewBox", `0 0 ${W} ${H}`);
  map.replaceChildren();
  const pts = items.filter(([, it]) => it.position).map(([, it]) => it.position);
  for (const t of view.tracks) pts.push(...t.path, t.pose);
  let [x0, y0, x1, y1] = pts.length ? [Infinity, Infinity, -Infinity, -Infinity] : [-5, -5, 5, 5];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const pad = 2, cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const span = Math.max(10, x1 - x0 + 2 * pad, (y1 - y0 + 2 * pad) * W / H);
  const scale = W / span;  // px per metre, same on both axes
  const sx = (x) => W / 2 + (x - cx) * scale, sy = (y) => H / 2 - (y - cy) * scale;
  const wx = (px) => cx + (px - W / 2) / scale, wy = (py) => cy - (py - H / 2) / scale;
  map.dataset.scale = String(scale);

  const geo = view.geo ? geoScale(view.geo) : null;
  const grid = svg("g", { class: "grid" });
  const step = niceStep(W / scale, 10);
  for (let x = Math.ceil(wx(0) / step) * step; x <= wx(W); x += step) {
    grid.append(svg("line", { x1: sx(x), y1: 0, x2: sx(x), y2: H }));
    grid.append(svg("text", { x: sx(x) + 2, y: H - 4 }, geo ? `${geo.lon(x).toFixed(5)}°` : `${+x.toFixed(1)} m`));
  }
  for (let y = Math.ceil(wy(H) / step) * step; y <= wy(0); y += step) {
    grid.append(svg("line", { x1: 0, y1: sy(y), x2: W, y2: sy(y) }));
    grid.append(svg("text", { x: 2, y: sy(y) - 2 }, geo ? `${geo.lat(y).toFixed(5)}°` : `${+y.toFixed(1)} m`));
  }
  map.append(grid);
  if (x0 <= 0 && 0 <= x1 && y0 <= 0 && 0 <= y1 || !pts.length) {
    map.append(svg("path", { class: "origin", d: `M${sx(0) - 6} ${sy(0)} H${sx(0) + 6} M${sx(0)} ${sy(0) - 6} V${sy(0) + 6}` }));
  }

  const layer = svg("g", { class: "markers" });
  for (const [kind, it] of items) {
    if (!it.position) continue;
    const [x, y] = [sx(it.position[0]), sy(it.position[1])];
    const g = svg("g", { class: `marker ${kind}`, "data-kind": kind, "data-id": it.id, tabindex: "0",
                         transform: `translate(${x.toFixed(1)} ${y.toFixed(1)})` });
    if (view.selected && view.selected[0] === kind && String(view.selected[1]) === String(it.id)) g.classList.add("selected");
    g.append(svg("title", {}, `${kind} ${it.id}${it.label ? " " + it.label : ""}`));
    if (kind === "victim") g.append(svg("circle", { r: 7, class: `victim ${victimState(it)}` }));
    else if (kind === "obstacle") g.append(svg("rect", { x: -6, y: -6, width: 12, height: 12, class: "obstacle" }));
    else if (kind === "opening") {
      const w = Math.max(10, (it.width || 0.8) * scale);
      g.append(svg("rect", { x: -w / 2, y: -3, width: w, height: 6,
                             class: `opening ${it.state === "OPEN" ? "open" : "closed"}${it.passable === false ? " blocked" : ""}` }));
      if (it.width != null) g.append(svg("text", { y: -6, class: "tag" }, `${it.width.toFixed(2)} m`));
    } else if (kind === "inaccessible") g.append(svg("circle", { r: Math.max(8, scale), class: "area" }));
    else g.append(svg("path", { d: "M0 -8 L7 6 L-7 6 Z", class: "hazard" }));
    g.addEventListener("click", () => select(kind, it.id));
    layer.append(g);
  }
  map.append(layer);

  // robots: the path travelled and the latest pose, grey while offline
  const online = Object.fromEntries(view.robots.map((r) => [r.robot, r.online]));
  const fleet = svg("g", { class: "robots" });
  for (const t of view.tracks) {
    const state = online[t.robot] ? "online" : "offline";
    fleet.append(svg("polyline", { class: `path ${state}`,
                                   points: t.path.map(([x, y]) => `${sx(x).toFixed(1)},${sy(y).toFixed(1)}`).join(" ") }));
    const deg = -t.pose[2] * 180 / Math.PI;  // yaw is counter-clockwise, screen y points down
    const g = svg("g", { class: `marker robot ${state}`, "data-kind": "robot", "data-id": t.robot, tabindex: "0",
                         transform: `translate(${sx(t.pose[0]).toFixed(1)} ${sy(t.pose[1]).toFixed(1)})` },
      svg("title", {}, `robot ${t.robot} (${state})`),
      svg("path", { d: "M10 0 L-6 -6 L-3 0 L-6 6 Z", transform: `rotate(${deg.toFixed(1)})`, class: `robot ${state}` }),
      svg("text", { y: -9, class: "tag" }, t.robot));
    if (view.selected && view.selected[0] === "robot" && view.selected[1] === t.robot) g.classList.add("selected");
    g.addEventListener("click", () => select("robot", t.robot));
    fleet.append(g);
  }
  map.append(fleet);

  // scale bar: a round length near a fifth of the width, bottom left
  const bar = niceStep(W / scale / 5, 1), len = bar * scale;
  map.append(svg("g", { class: "scalebar", transform: `translate(16 ${H - 24})` },
    svg("rect", { width: len, height: 5 }), svg("text", { y: -4 }, `${+bar.toFixed(2)} m`)));
  map.onmousemove = (e) => {
    const r = map.getBoundingClientRect(), x = wx(e.clientX - r.left), y = wy(e.clientY - r.top);
    document.getElementById("cursor").textContent = geo
      ? `${geo.lat(y).toFixed(6)}°, ${geo.lon(x).toFixed(6)}°  (${x.toFixed(1)}, ${y.toFixed(1)} m)`
      : `x ${x.toFixed(1)} m, y ${y.toFixed(1)} m`;
  };
}

function drawLists(items) {
  const root = document.getElementById("lists");
  root.replaceChildren();
  const f = filters();
  for (const kind of Object.keys(KINDS)) {
    if (f.kind && f.kind !== kind) continue;
    const rows = items.filter(([k]) => k === kind).map(([, it]) => it);
    const head = el("tr", {}, ...COLUMNS[kind].map(([h]) => el("th", {}, h)));
    const body = el("tbody");
    for (const it of rows) {
      const tr = el("tr", { "data-kind": kind, "data-id": it.id },
        ...COLUMNS[kind].map(([, field]) => el("td", {}, field === "state" && kind === "victim"
          ? victimState(it) : cell(field, it[field]))));
      if (kind === "victim") tr.classList.add(victimState(it));
      if (view.selected && view.selected[0] === kind && String(view.selected[1]) === String(it.id)) tr.classList.add("selected");
      tr.addEventListener("click", () => select(kind, it.id));
      body.append(tr);
    }
    root.append(el("section", { class: "list", id: `list-${kind}` },
      el("h2", {}, `${TITLES[kind]} (${rows.length})`), el("table", {}, el("thead", {}, head), body)));
  }
}

function drawRobots() {
  const body = document.querySelector("#robots tbody");
  body.replaceChildren();
  const select = document.getElementById("f-robot"), chosen = select.value;
  const names = view.robots.map((r) => r.robot);
  select.replaceChildren(el("option", { value: "" }, "all"), ...names.map((n) => el("option", { value: n }, n)));
  select.value = names.includes(chosen) ? chosen : "";
  for (const r of view.robots) {
    const tr = body.appendChild(el("tr", { "data-robot": r.robot, class: r.online ? "online" : "offline" },
      el("td", {}, r.robot), el("td", {}, el("span", { class: `badge ${r.online ? "on" : "off"}` }, r.online ? "online" : "offline")),
      el("td", {}, `${r.reports} reports`), el("td", {}, `last ${ago(r.last_report)}`)));
    tr.addEventListener("click", () => select("robot", r.robot));
  }
}

function drawTimeline() {
  const ol = document.querySelector("#timeline ol");
  ol.replaceChildren(...view.incidents.map((i) => el("li", { class: i.kind, "data-kind": i.kind },
    el("time", {}, new Date(i.t * 1000).toLocaleTimeString()), " ", i.summary)));
}

function drawDetails() {
  const box = document.getElementById("details");
  box.replaceChildren(el("h2", {}, "Details"));
  if (!view.selected) { box.append(el("p", { class: "hint" }, "Click something on the map or in a list.")); return; }
  const [kind, id] = view.selected;
  if (kind === "robot") { drawRobotDetails(box, id); return; }
  const it = (view.items[kind] || []).find((x) => String(x.id) === String(id));
  if (!it) { box.append(el("p", { class: "hint" }, `${kind} ${id} is not shown with these filters.`)); return; }
  const dl = el("dl");
  const add = (k, v) => dl.append(el("dt", {}, k), el("dd", {}, v));
  add("kind", kind === "victim" ? `victim (${victimState(it)})` : kind);
  for (const [k, v] of Object.entries(it)) {
    if (v == null || k === "image" || k === "kind" || k === "state" && kind === "victim") continue;
    add(k, k.endsWith("seen") ? `${new Date(v * 1000).toLocaleString()} (${ago(v)})` : cell(k, v));
  }
  box.append(dl);
  if (kind === "victim" && it.image !== false) {
    const img = el("img", { class: "evidence", alt: `evidence image of victim ${id}`,
                            src: `/api/victims/${encodeURIComponent(id)}/image` });
    img.addEventListener("click", () => openViewer(img.src, img.alt));
    img.addEventListener("error", () => img.replaceWith(el("p", { class: "hint" }, "no evidence image at the center")));
    box.append(img);
  }
}

function drawRobotDetails(box, name) {
  const r = view.robots.find((x) => x.robot === name) || {}, t = view.tracks.find((x) => x.robot === name);
  const dl = el("dl");
  const add = (k, v) => dl.append(el("dt", {}, k), el("dd", {}, v));
  add("robot", name);
  add("state", r.online ? "online" : "offline");
  if (t) {
    add("pose", `(${t.pose[0].toFixed(2)}, ${t.pose[1].toFixed(2)}), heading ${(t.pose[2] * 180 / Math.PI).toFixed(0)}°`);
    add("path travelled", `${t.length_m.toFixed(1)} m`);
    add("pose received", ago(t.received));
  }
  add("last report", ago(r.last_report));
  add("reports", cell("reports", r.reports));
  add("services", cell("services", r.services));
  box.append(dl);
}

function openViewer(src, alt) {
  const viewer = el("div", { id: "viewer", role: "dialog" }, el("img", { src, alt }));
  viewer.addEventListener("click", () => viewer.remove());
  document.getElementById("viewer")?.remove();
  document.body.append(viewer);
}

function render() {
  const items = shown();
  drawMap(items);
  drawLists(items);
  drawRobots();
  drawTimeline();
  drawDetails();
  const victims = (view.items.victim || []).length, online = view.robots.filter((r) => r.online).length;
  document.getElementById("summary").textContent = view.error
    ? `center: ${view.error}` : `${victims} victims · ${online} of ${view.robots.length} robots online`;
  document.getElementById("summary").className = view.error ? "error" : "";
}

function select(kind, id) {
  view.selected = [kind, id];
  render();
}

// --- live updates ---------------------------------------------------------------------

function connect() {
  const live = document.getElementById("live");
  const events = new EventSource("/events");
  events.addEventListener("hello", () => { live.textContent = "live"; live.className = "badge on"; refresh(); });
  events.addEventListener("change", () => refresh());
  events.onerror = () => { live.textContent = "reconnecting…"; live.className = "badge off"; };
}

for (const name of ["robot", "kind", "state", "since"]) {
  document.getElementById(`f-${name}`).addEventListener("change", () => refresh());
}
window.addEventListener("resize", () => render());
setInterval(refresh, 10000);  // relative times ("since 10 min", "2 min ago") move on
connect();
refresh();
