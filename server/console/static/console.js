// The fleet console: plain JavaScript over the /v1 API, no build step.
// The API key lives in this tab's sessionStorage and travels only as the X-API-Key header. Every value
// from the server reaches the page through textContent or an SVG attribute, never as markup, and no
// inline style is set, so the page runs under the server's Content-Security-Policy (default-src 'self').
"use strict";

const KEY_ITEM = "vertiakd.apiKey";
const SVG_NS = "http://www.w3.org/2000/svg";
const PAGE_LIMIT = 1000; // the API's largest page
const MAX_PLOT_POINTS = 5000; // training windows drawn at most; the caption says when more exist
const PALETTE = ["#2458c6", "#e07b00", "#2e9d4f", "#c9302c", "#7b4fc4", "#8c564b", "#d45fb0", "#6b7280",
  "#a3a10b", "#12a3b8"];

// --- the key and the API --------------------------------------------------------------------------

function apiKey() { return sessionStorage.getItem(KEY_ITEM); }

class ApiError extends Error {
  constructor(status, code, detail) {
    super(detail);
    this.status = status;
    this.code = code;
  }
}

async function api(path, options = {}) {
  const headers = { Accept: "application/json", ...(options.headers || {}) };
  const key = apiKey();
  if (key) headers["X-API-Key"] = key;
  const response = await fetch(path, { ...options, headers, credentials: "omit", cache: "no-store" });
  if (!response.ok) {
    let code = "http_" + response.status, detail = response.statusText;
    try {
      const body = await response.json();
      code = body.error || code;
      detail = body.detail || detail;
    } catch (_) { /* not a JSON error body: keep the status line */ }
    throw new ApiError(response.status, code, detail);
  }
  return response.json();
}

function query(params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) if (v !== undefined && v !== null) q.set(k, String(v));
  return q.toString();
}

// Every item of a paginated list (``{total, offset, items}``), at most ``cap`` of them.
async function allPages(path, params, cap) {
  const items = [];
  let total = 0;
  do {
    const page = await api(path + "?" + query({ ...params, limit: PAGE_LIMIT, offset: items.length }));
    total = page.total;
    items.push(...page.items);
    if (!page.items.length) break;
  } while (items.length < Math.min(total, cap));
  return { total, items: items.slice(0, cap) };
}

// --- DOM helpers ----------------------------------------------------------------------------------

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "text") node.textContent = v;
    else if (k === "className") node.className = v;
    else node.setAttribute(k, v);
  }
  for (const child of children) node.append(child);
  return node;
}

function link(href, text) { return el("a", { href, text }); }

function table(target, headers, rows, empty = "nothing yet") {
  target.replaceChildren();
  target.append(el("thead", {}, el("tr", {}, ...headers.map((h) => el("th", { text: h })))));
  const body = el("tbody");
  if (!rows.length) body.append(el("tr", {}, el("td", { colspan: headers.length, text: empty })));
  for (const row of rows) {
    body.append(el("tr", {}, ...row.map((cell) => {
      const td = el("td");
      td.append(cell instanceof Node ? cell : String(cell ?? "–"));
      return td;
    })));
  }
  target.append(body);
}

function facts(target, pairs) {
  target.replaceChildren();
  for (const [name, value] of pairs) {
    target.append(el("dt", { text: name }));
    const dd = el("dd");
    dd.append(value instanceof Node ? value : String(value ?? "–"));
    target.append(dd);
  }
}

const fmt = (x, digits = 3) => (x === null || x === undefined ? "–" : Number(x).toPrecision(digits));
const when = (iso) => new Date(iso).toLocaleString();
const short = (version) => version.slice(0, 12);
const vehicleLink = (id) => (id ? link("/console/vehicles/" + encodeURIComponent(id), id) : "–");
const priorLink = (id) => link("/console/priors/" + encodeURIComponent(id), id.slice(0, 12));
const configText = (c) => (c ? `mass ${c.mass_scale}, friction ${c.tire_friction}, spring ${c.spring_scale}` : "–");

function oodCell(prior) {
  if (!prior.out_of_distribution) return "no";
  return el("span", { className: "flag", text: "out of distribution" });
}

// --- SVG plots ------------------------------------------------------------------------------------

function svg(tag, attrs = {}) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  return node;
}

function svgText(x, y, text, attrs = {}) {
  const node = svg("text", { x, y, "font-size": 12, fill: "#5b6478", ...attrs });
  node.textContent = text;
  return node;
}

function titled(node, text) {
  const title = svg("title");
  title.textContent = text;
  node.append(title);
  return node;
}

// Linear maps from data ranges onto a plot box with a margin.
function scales(xs, ys, width, height, margin) {
  const span = (v) => {
    let lo = Math.min(...v), hi = Math.max(...v);
    if (!(hi > lo)) { lo -= 1; hi += 1; }
    const pad = 0.04 * (hi - lo);
    return [lo - pad, hi + pad];
  };
  const [x0, x1] = span(xs), [y0, y1] = span(ys);
  return {
    x: (v) => margin.left + ((v - x0) / (x1 - x0)) * (width - margin.left - margin.right),
    y: (v) => height - margin.bottom - ((v - y0) / (y1 - y0)) * (height - margin.top - margin.bottom),
    x0, x1, y0, y1,
  };
}

function axes(root, s, width, height, margin, xLabel, yLabel, xTicks = true) {
  root.append(svg("rect", { x: margin.left, y: margin.top, width: width - margin.left - margin.right,
    height: height - margin.top - margin.bottom, fill: "none", stroke: "#d9dde6" }));
  root.append(svgText(width / 2, height - 6, xLabel, { "text-anchor": "middle" }));
  root.append(svgText(14, height / 2, yLabel, { "text-anchor": "middle",
    transform: `rotate(-90 14 ${height / 2})` }));
  for (const [v, x] of xTicks ? [[s.x0, margin.left], [s.x1, width - margin.right]] : []) {
    root.append(svgText(x, height - margin.bottom + 14, fmt(v, 2), { "text-anchor": "middle" }));
  }
  for (const [v, y] of [[s.y0, height - margin.bottom], [s.y1, margin.top]]) {
    root.append(svgText(margin.left - 4, y + 4, fmt(v, 2), { "text-anchor": "end" }));
  }
}

// points: [{x, y, descriptor, vehicle, world}], overlay: [{x, y}] drawn as crosses on top.
function scatter(target, points, overlay) {
  const width = 800, height = 460, margin = { left: 56, right: 190, top: 12, bottom: 36 };
  const all = points.concat(overlay);
  const s = scales(all.map((p) => p.x), all.map((p) => p.y), width, height, margin);
  const root = svg("svg", { viewBox: `0 0 ${width} ${height}`, role: "img",
    "aria-label": "training windows in the latent plane" });
  axes(root, s, width, height, margin, "PC 1", "PC 2");
  const dots = svg("g", { class: "windows" });
  for (const p of points) {
    dots.append(titled(svg("circle", { cx: s.x(p.x).toFixed(1), cy: s.y(p.y).toFixed(1), r: 3,
      fill: PALETTE[p.descriptor % PALETTE.length], "fill-opacity": 0.65, "data-descriptor": p.descriptor }),
      `descriptor ${p.descriptor} · ${p.vehicle} · ${p.world}`));
  }
  root.append(dots);
  const crosses = svg("g", { class: "overlay" });
  for (const p of overlay) {
    const cx = s.x(p.x), cy = s.y(p.y);
    crosses.append(svg("path", { d: `M${cx - 4},${cy - 4}L${cx + 4},${cy + 4}M${cx - 4},${cy + 4}L${cx + 4},${cy - 4}`,
      stroke: "#111", "stroke-width": 1.6 }));
  }
  root.append(crosses);
  const ids = [...new Set(points.map((p) => p.descriptor))].sort((a, b) => a - b);
  ids.forEach((id, i) => {
    const y = margin.top + 14 + i * 18;
    root.append(svg("circle", { cx: width - margin.right + 18, cy: y - 4, r: 5, fill: PALETTE[id % PALETTE.length] }));
    root.append(svgText(width - margin.right + 28, y, `descriptor ${id}`));
  });
  if (overlay.length) {
    const y = margin.top + 14 + ids.length * 18;
    root.append(svgText(width - margin.right + 12, y, "× the vehicle's windows", { fill: "#111" }));
  }
  target.replaceChildren(root);
}

// Horizontal bars, one per label; dark where ``strong[i]``.
function bars(target, labels, values, strong, unit) {
  const width = 360, row = 24, margin = { left: 96, right: 70, top: 6, bottom: 6 };
  const height = margin.top + margin.bottom + row * labels.length;
  const top = Math.max(...values, 1e-12);
  const root = svg("svg", { viewBox: `0 0 ${width} ${height}`, role: "img", "aria-label": unit });
  labels.forEach((label, i) => {
    const y = margin.top + i * row;
    const w = (values[i] / top) * (width - margin.left - margin.right);
    root.append(svgText(margin.left - 6, y + 16, label, { "text-anchor": "end" }));
    root.append(titled(svg("rect", { x: margin.left, y: y + 4, width: Math.max(w, 1).toFixed(1), height: row - 8,
      fill: strong[i] ? "#2458c6" : "#a9bde8", class: "bar" }), `${label}: ${values[i]}`));
    root.append(svgText(margin.left + w + 4, y + 16, fmt(values[i])));
  });
  target.replaceChildren(root);
}

// The OOD score on a scale with its threshold marked.
function gauge(target, score, threshold) {
  const width = 640, height = 70, left = 20, right = 20;
  const top = Math.max(score, threshold) * 1.25;
  const x = (v) => left + (v / top) * (width - left - right);
  const root = svg("svg", { viewBox: `0 0 ${width} ${height}`, role: "img",
    "aria-label": `OOD score ${score} against threshold ${threshold}` });
  root.append(svg("rect", { x: left, y: 20, width: width - left - right, height: 16, fill: "#eef1f6" }));
  root.append(svg("rect", { x: left, y: 20, width: (x(score) - left).toFixed(1), height: 16,
    fill: score > threshold ? "#b3261e" : "#2e9d4f", class: "score" }));
  root.append(svg("line", { x1: x(threshold), x2: x(threshold), y1: 12, y2: 44, stroke: "#1d2433",
    "stroke-width": 2 }));
  root.append(svgText(x(threshold), 58, `threshold ${fmt(threshold)}`, { "text-anchor": "middle" }));
  root.append(svgText(left, 12, `score ${fmt(score)}`, { fill: "#1d2433" }));
  target.replaceChildren(root);
}

// Points over time with a horizontal reference line at ``ref``.
function timeline(target, points, ref, yLabel) {
  const width = 760, height = 260, margin = { left: 56, right: 16, top: 12, bottom: 36 };
  const ts = points.map((p) => p.t), ys = points.map((p) => p.y).concat([ref, 0]);
  const s = scales(ts, ys, width, height, margin);
  const root = svg("svg", { viewBox: `0 0 ${width} ${height}`, role: "img", "aria-label": yLabel });
  axes(root, s, width, height, margin, "time", yLabel, false); // dates below, not numbers
  root.append(svg("line", { x1: margin.left, x2: width - margin.right, y1: s.y(ref), y2: s.y(ref),
    stroke: "#b3261e", "stroke-dasharray": "5 4" }));
  if (points.length > 1) {
    root.append(svg("polyline", { points: points.map((p) => `${s.x(p.t)},${s.y(p.y)}`).join(" "),
      fill: "none", stroke: "#2458c6" }));
  }
  for (const p of points) {
    root.append(titled(svg("circle", { cx: s.x(p.t), cy: s.y(p.y), r: 4,
      fill: p.y > ref ? "#b3261e" : "#2458c6" }), `${p.label}: ${fmt(p.y)}`));
  }
  const first = points[0], last = points[points.length - 1];
  root.append(svgText(margin.left, height - margin.bottom + 14, when(first.iso)));
  root.append(svgText(width - margin.right, height - margin.bottom + 14, when(last.iso), { "text-anchor": "end" }));
  target.replaceChildren(root);
}

// --- the pages ------------------------------------------------------------------------------------

async function fleetPage() {
  const [vehicles, priors] = await Promise.all([
    api("/v1/vehicles?" + query({ limit: PAGE_LIMIT })),
    api("/v1/priors?" + query({ limit: PAGE_LIMIT })),
  ]);
  const byVehicle = new Map();
  for (const p of priors) {
    if (!byVehicle.has(p.vehicle_id)) byVehicle.set(p.vehicle_id, []);
    byVehicle.get(p.vehicle_id).push(p); // newest first, as the API lists them
  }
  const capped = priors.length === PAGE_LIMIT ? "≥" : "";
  const times = priors.map((p) => Date.parse(p.created_at));
  const span = [Math.min(...times), Math.max(...times)];
  table($("vehicles"), ["vehicle", "name", "platform", "mass scale", "tire friction", "spring scale", "priors",
    "OOD score / threshold over time", "latest prior", "latest OOD"], vehicles.map((v) => {
    const own = byVehicle.get(v.id) || [], c = v.configuration;
    return [vehicleLink(v.id), v.name, v.platform || "–", c ? c.mass_scale : "–", c ? c.tire_friction : "–",
      c ? c.spring_scale : "–", own.length ? capped + own.length : 0, sparkline(own, span),
      own.length ? priorLink(own[0].request_id) : "none", own.length ? oodCell(own[0]) : "–"];
  }), "no vehicles registered");
}

// One vehicle's priors on the fleet's time axis ``span`` (ms): a dot per scored prior at its OOD score
// over its threshold (clipped at 2), red above the line at 1; every row shares the axis.
function sparkline(priors, span) {
  const width = 180, height = 28, pad = 4, top = 2;
  const root = svg("svg", { width, height, viewBox: `0 0 ${width} ${height}`, class: "sparkline", role: "img",
    "aria-label": "OOD score over threshold of each prior" });
  const y = (r) => height - pad - (Math.min(r, top) / top) * (height - 2 * pad);
  root.append(svg("line", { x1: pad, x2: width - pad, y1: y(1), y2: y(1), stroke: "#b3261e",
    "stroke-dasharray": "3 3" }));
  const scale = span[1] > span[0] ? (width - 2 * pad) / (span[1] - span[0]) : 0;
  for (const p of priors) {
    if (p.ood_score === null || !(p.ood_threshold > 0)) continue;
    const ratio = p.ood_score / p.ood_threshold;
    const x = scale ? pad + (Date.parse(p.created_at) - span[0]) * scale : width / 2;
    root.append(titled(svg("circle", { cx: x.toFixed(1), cy: y(ratio).toFixed(1), r: 3,
      fill: ratio > 1 ? "#b3261e" : "#2458c6" }), `${when(p.created_at)}: ${fmt(ratio)}`));
  }
  return root;
}

async function vehiclePage(id) {
  const v = await api("/v1/vehicles/" + encodeURIComponent(id));
  $("vehicle-name").textContent = `${v.name} (${v.id})`;
  facts($("vehicle-facts"), [["platform", v.platform || "–"], ["configuration", configText(v.configuration)],
    ["registered", when(v.created_at)], ["priors", v.priors.length]]);
  const scored = v.priors.filter((p) => p.ood_score !== null && p.ood_threshold > 0).reverse();
  if (scored.length) {
    timeline($("ood-plot"), scored.map((p) => ({ t: Date.parse(p.created_at), iso: p.created_at,
      y: p.ood_score / p.ood_threshold, label: p.request_id.slice(0, 12) })), 1, "OOD score / threshold");
  } else {
    $("ood-plot").replaceChildren(el("p", { className: "hint", text: "no prior with an OOD score yet" }));
  }
  table($("vehicle-priors"), ["when", "request", "library", "conditional", "retained", "OOD", "engine ms"],
    v.priors.map((p) => [when(p.created_at), priorLink(p.request_id), short(p.library_version),
      p.conditional ? "yes" : "no", p.retained.join(", "), oodCell(p), fmt(p.latency_ms)]),
    "no priors for this vehicle");
}

let plotRequest = 0; // the latest plot drawn wins when the user changes the selects quickly

async function drawLatent() {
  const ticket = ++plotRequest;
  const mode = $("mode").value, vehicle = $("overlay").value;
  const points = await allPages("/v1/descriptors/embeddings", { mode }, MAX_PLOT_POINTS);
  let overlay = [], note = "";
  if (vehicle) {
    const priors = await api("/v1/priors?" + query({ vehicle_id: vehicle, limit: 100 }));
    const descriptors = await api("/v1/descriptors");
    const wanted = priors.find((p) => p.library_version === descriptors.library_version
      && p.conditional === (mode === "conditional"));
    if (wanted) {
      overlay = (await allPages(`/v1/priors/${encodeURIComponent(wanted.request_id)}/embeddings`, {},
        MAX_PLOT_POINTS)).items;
      note = ` Crosses: ${overlay.length} windows of ${vehicle}'s prior ${wanted.request_id.slice(0, 12)}.`;
    } else {
      note = ` ${vehicle} has no ${mode} prior from this library to draw.`;
    }
  }
  if (ticket !== plotRequest) return;
  scatter($("latent-plot"), points.items, overlay);
  const shown = points.items.length < points.total ? `${points.items.length} of ${points.total}` : points.total;
  $("latent-caption").textContent = `${shown} training windows (${mode} embeddings).${note}`;
}

async function descriptorsPage() {
  const [doc, vehicles] = await Promise.all([
    api("/v1/descriptors"),
    api("/v1/vehicles?" + query({ limit: PAGE_LIMIT })).catch(() => []),
  ]);
  for (const v of vehicles) $("overlay").append(el("option", { value: v.id, text: `${v.name} (${v.id})` }));
  const counts = (o) => Object.entries(o).map(([k, n]) => `${k}: ${n}`).join(", ");
  table($("descriptors"), ["descriptor", "colour", "windows", "vehicles", "worlds", "alpha"],
    doc.descriptors.clusters.map((c) => {
      const swatch = svg("svg", { width: 14, height: 14, viewBox: "0 0 14 14" });
      swatch.append(svg("circle", { cx: 7, cy: 7, r: 6, fill: PALETTE[c.descriptor % PALETTE.length] }));
      return [c.descriptor, swatch, c.size, counts(c.vehicles), counts(c.worlds),
        el("code", { text: c.alpha.map((a) => a.toFixed(3)).join(" ") })];
    }));
  $("mode").addEventListener("change", () => drawLatent().catch(showError));
  $("overlay").addEventListener("change", () => drawLatent().catch(showError));
  await drawLatent();
}

async function priorPage(id) {
  const p = await api("/v1/priors/" + encodeURIComponent(id));
  const phases = p.phases_ms ? Object.entries(p.phases_ms).map(([k, v]) => `${k} ${fmt(v)}`).join(", ") : "–";
  facts($("prior-facts"), [["request", p.request_id], ["when", when(p.created_at)],
    ["vehicle", vehicleLink(p.vehicle_id)], ["platform", p.platform || "–"], ["library", p.library_version],
    ["configuration", configText(p.configuration)], ["conditional", p.conditional ? "yes" : "no"],
    ["out of distribution", oodCell(p)], ["retained", p.retained.join(", ")],
    ["warnings", p.warnings.length ? p.warnings.join("; ") : "none"],
    ["engine ms", fmt(p.latency_ms)], ["phases ms", phases], ["requested by", p.requested_by]]);
  if (p.ood_score !== null && p.ood_threshold !== null) gauge($("ood-gauge"), p.ood_score, p.ood_threshold);
  else $("ood-gauge").replaceChildren(el("p", { className: "hint", text: "recorded before OOD scores were kept" }));
  const ranked = [...p.descriptors].sort((a, b) => a.descriptor - b.descriptor);
  const labels = ranked.map((d) => `descriptor ${d.descriptor}`), strong = ranked.map((d) => d.retained);
  bars($("swd-bars"), labels, ranked.map((d) => d.swd), strong, "sliced Wasserstein distance");
  bars($("weight-bars"), labels, ranked.map((d) => d.weight), strong, "weight");
  table($("alpha"), ["basis", "coefficient"], p.alpha_prior.map((a, i) => [i, a.toFixed(5)]));
}

async function priorsPage() {
  const priors = await api("/v1/priors?" + query({ limit: 100 }));
  const phase = (p, k) => (p.phases_ms && k in p.phases_ms ? fmt(p.phases_ms[k]) : "–");
  // The record phase follows the write, so the registry never holds it (Server-Timing and /metrics do).
  table($("priors"), ["when", "request", "vehicle", "library", "OOD", "upload", "read", "queue", "engine",
    "by"], priors.map((p) => [when(p.created_at), priorLink(p.request_id), vehicleLink(p.vehicle_id),
    short(p.library_version), oodCell(p), phase(p, "upload"), phase(p, "read"), phase(p, "queue"),
    phase(p, "engine"), p.requested_by]), "no prior requests yet");
}

async function act(what, request) {
  const status = $("action-status");
  status.className = "";
  status.textContent = what + "…";
  try {
    const done = await request();
    await drawLibraries(); // the tables show the switch by the time the status names it
    status.textContent = `${done.action}: library ${short(done.library_version)} is active`;
  } catch (err) {
    status.className = "flag";
    status.textContent = err instanceof ApiError ? `refused (${err.status}): ${err.message}` : String(err);
  }
}

async function drawLibraries() {
  const [libraries, history] = await Promise.all([
    api("/v1/libraries?" + query({ limit: PAGE_LIMIT })),
    api("/v1/libraries/activations?" + query({ limit: 100 })),
  ]);
  table($("libraries"), ["version", "preset", "published", "descriptors", "state", ""], libraries.map((l) => {
    const state = l.active ? el("span", { className: "active-badge", text: "active" }) : "";
    const button = l.active ? "" : el("button", { type: "button", "data-version": l.version, text: "Activate" });
    if (button) {
      button.addEventListener("click", () => act("activating", () => api("/v1/libraries/active", {
        method: "PUT", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ version: l.version }) })));
    }
    return [el("code", { text: short(l.version), title: l.version }), l.preset, when(l.created_at),
      l.has_descriptors ? "yes" : "no", state, button];
  }), "no library published");
  const rows = history.items.map((a) => [when(a.activated_at), a.action, short(a.library_version), a.actor]);
  table($("activations"), ["when", "action", "library", "by"], rows, "no activation yet");
  if (history.total > history.items.length) {
    $("activations").append(el("caption", { text: `newest ${history.items.length} of ${history.total}` }));
  }
}

async function librariesPage() {
  $("rollback").addEventListener("click", () => act("rolling back",
    () => api("/v1/libraries/active/rollback", { method: "POST" })));
  await drawLibraries();
}

// --- wiring ---------------------------------------------------------------------------------------

const PAGES = { fleet: fleetPage, vehicle: vehiclePage, descriptors: descriptorsPage, prior: priorPage,
  priors: priorsPage, libraries: librariesPage };

function showError(err) {
  const box = $("error");
  box.textContent = err instanceof ApiError
    ? `${err.status === 401 ? "The server does not accept this key" : "The server refused"} (${err.status} ${err.code}): ${err.message}`
    : `Could not load this page: ${err}`;
  box.hidden = false;
  if (err instanceof ApiError && (err.status === 401 || err.status === 403 || err.status === 404)) $("content").hidden = true;
}

async function load() {
  const page = document.body.dataset.page;
  $("error").hidden = true;
  const key = apiKey();
  $("key-status").textContent = key ? "key in use" : "no key";
  $("need-key").hidden = Boolean(key);
  $("content").hidden = !key;
  if (!key) return;
  try {
    await PAGES[page](document.body.dataset.item);
  } catch (err) {
    showError(err);
  }
}

document.addEventListener("DOMContentLoaded", () => {
  const page = document.body.dataset.page;
  for (const a of document.querySelectorAll("nav a")) {
    if (a.dataset.nav === page) a.classList.add("current");
  }
  $("key-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const value = $("api-key").value.trim();
    $("api-key").value = "";
    if (value) sessionStorage.setItem(KEY_ITEM, value);
    location.reload(); // a fresh page: nothing drawn with the previous key stays on it
  });
  $("key-forget").addEventListener("click", () => {
    sessionStorage.removeItem(KEY_ITEM);
    location.reload();
  });
  load();
});
