// The squeezepose operator console: a client of the documented /v1 API, nothing else. The key is
// kept in this tab's sessionStorage and sent in the Authorization header only. Every text from the
// server is put in the page as text (never as HTML).
"use strict";

const KEY = "squeezepose.key";
const state = { key: sessionStorage.getItem(KEY), me: null, timer: null, urls: [] };

// --- DOM helpers -------------------------------------------------------------------------------
function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === false || v === null || v === undefined) continue;
    if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "text") el.textContent = v;
    else el.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}
const $ = (sel) => document.querySelector(sel);
const view = () => $("#view");
function say(text) { $("#status").textContent = text; }
function canWrite() { return state.me && state.me.role !== "reader"; }
// A button that changes something: disabled for a reader key (the API refuses anyway).
function writeButton(label, onclick, cls) {
  return h("button", {
    type: onclick ? "button" : "submit", class: cls, onclick,
    disabled: !canWrite(), title: canWrite() ? null : "this key is read-only",
    "data-write": true,
  }, label);
}
const fmt = (x, d = 2) => (typeof x === "number" ? x.toFixed(d) : "–");
const time = (ms) => (ms ? new Date(ms).toLocaleString() : "–");

// --- The API -----------------------------------------------------------------------------------
class ApiError extends Error {
  constructor(status, code, message) { super(message); this.status = status; this.code = code; }
}
async function api(method, path, body, contentType) {
  const headers = { Authorization: `Bearer ${state.key}` };
  let payload = body;
  if (body !== undefined && !(body instanceof Blob) && !(body instanceof ArrayBuffer)) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  } else if (contentType) {
    headers["Content-Type"] = contentType;
  }
  const resp = await fetch(path, { method, headers, body: payload });
  const text = await resp.text();
  let json = null;
  try { json = text ? JSON.parse(text) : null; } catch (_) { /* not JSON */ }
  if (!resp.ok) {
    const err = json && json.error;
    throw new ApiError(resp.status, err ? err.code : "error", err ? err.message : `${resp.status} ${text}`);
  }
  return json;
}
// Bytes the API serves (images, plots) as an object URL for an <img>: an <img src> cannot send
// the key, so the console fetches them itself. The URLs are revoked when the page changes.
async function objectUrl(path) {
  const resp = await fetch(path, { headers: { Authorization: `Bearer ${state.key}` } });
  if (!resp.ok) throw new ApiError(resp.status, "error", `${resp.status} ${path}`);
  const url = URL.createObjectURL(await resp.blob());
  state.urls.push(url);
  return url;
}
// An <img> filled from the API when it can be (its alt text says what it is either way).
function apiImage(path, alt, cls) {
  const img = h("img", { alt, class: cls, loading: "lazy" });
  objectUrl(path).then((u) => { img.src = u; }).catch((e) => { img.alt = `${alt} (${e.message})`; });
  return img;
}
// The scene of an environment, or null when it has none.
async function sceneOf(name) {
  try { return await api("GET", `/v1/environments/${enc(name)}/scene`); }
  catch (e) { if (e.status === 404) return null; throw e; }
}
const bytes = (n) => (n >= 1e6 ? `${fmt(n / 1e6, 1)} MB` : `${fmt(n / 1e3, 0)} kB`);

// An upload with progress (fetch reports none): XMLHttpRequest.
function upload(method, path, file, contentType, progress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open(method, path);
    xhr.setRequestHeader("Authorization", `Bearer ${state.key}`);
    xhr.setRequestHeader("Content-Type", contentType);
    xhr.upload.onprogress = (e) => { if (e.lengthComputable) { progress.max = e.total; progress.value = e.loaded; } };
    xhr.onload = () => {
      let json = null;
      try { json = JSON.parse(xhr.responseText); } catch (_) { /* not JSON */ }
      if (xhr.status >= 200 && xhr.status < 300) resolve(json);
      else {
        const err = json && json.error;
        reject(new ApiError(xhr.status, err ? err.code : "error", err ? err.message : `${xhr.status}`));
      }
    };
    xhr.onerror = () => reject(new ApiError(0, "network", "the upload failed (network)"));
    xhr.send(file);
  });
}
const enc = encodeURIComponent;
function showError(where, e) {
  where.replaceChildren(h("p", { class: "error", role: "alert" }, e.message || String(e)));
}
function typeOf(file) {
  const n = file.name.toLowerCase();
  if (n.endsWith(".zip")) return "application/zip";
  if (n.endsWith(".glb")) return "model/gltf-binary";
  if (n.endsWith(".png")) return "image/png";
  if (n.endsWith(".jpg") || n.endsWith(".jpeg")) return "image/jpeg";
  if (n.endsWith(".gz") || n.endsWith(".tgz")) return "application/gzip";
  return "application/x-tar";
}
// A file input with a drop zone around it.
// `writes`: it changes something, so it is disabled for a reader key.
function dropZone(id, label, accept, onfile, writes) {
  const off = writes && !canWrite();
  const input = h("input", { id, type: "file", accept, disabled: off, "data-write": writes || null, onchange: () => input.files[0] && onfile(input.files[0]) });
  const zone = h("div", { class: "drop" }, h("label", { for: id }, label), input, h("p", { class: "hint" }, "or drop a file here"));
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault(); zone.classList.remove("over");
    if (off) return;
    if (e.dataTransfer.files[0]) onfile(e.dataTransfer.files[0]);
  });
  return zone;
}

// --- Pages ---------------------------------------------------------------------------------------
async function environmentsPage() {
  const list = await api("GET", "/v1/environments");
  const rows = await Promise.all(list.map(async (env) => {
    const [real, rendered, models, scene] = await Promise.all([
      api("GET", `/v1/environments/${enc(env.name)}/images?source=real&limit=10000`),
      api("GET", `/v1/environments/${enc(env.name)}/images?source=rendered&limit=10000`),
      api("GET", `/v1/environments/${enc(env.name)}/models`),
      sceneOf(env.name),
    ]);
    const active = models.find((m) => m.status === "active");
    return h("tr", {},
      h("td", {}, h("a", { href: `#/env/${enc(env.name)}` }, env.name)),
      h("td", {}, env.description),
      h("td", {}, real.length), h("td", {}, rendered.length),
      h("td", {}, scene ? `${scene.format}, ${bytes(scene.size_bytes)}` : "none"),
      h("td", {}, active ? `v${active.version}` : "none"),
      h("td", {}, writeButton("Delete", async () => {
        if (!confirm(`Delete the environment ${env.name} with all its images, scene and models?`)) return;
        try { await api("DELETE", `/v1/environments/${enc(env.name)}`); say(`deleted ${env.name}`); route(); }
        catch (e) { alert(e.message); }
      }, "danger")));
  }));
  const out = h("div", {});
  const form = h("form", { id: "create-env", onsubmit: async (e) => {
    e.preventDefault();
    const name = form.elements.name.value.trim();
    try {
      await api("POST", "/v1/environments", { name, description: form.elements.description.value });
      location.hash = `#/env/${enc(name)}`;
    } catch (err) { showError(out, err); }
  } },
  h("label", {}, "Name", h("input", { name: "name", required: true, pattern: "[A-Za-z0-9._-]{1,128}" })),
  h("label", {}, "Description", h("input", { name: "description" })),
  writeButton("Create environment"));
  view().replaceChildren(
    h("h2", {}, "Environments"),
    h("table", {}, h("thead", {}, h("tr", {}, ["Name", "Description", "Real images", "Rendered", "Scene", "Active model", ""].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, rows)),
    list.length ? null : h("p", {}, "No environment yet."),
    h("h2", {}, "New environment"), form, out);
}

// The environment's extent ({min:{x,y}, max:{x,y}}, e.g. its scene's bounds), when it has one.
function footprint(extent) {
  const ok = (p) => p && typeof p.x === "number" && typeof p.y === "number";
  return extent && ok(extent.min) && ok(extent.max) ? extent : null;
}
function cameraPlot(images, extent) {
  const area = footprint(extent);
  const pts = images.map((i) => ({ x: i.pose.position.x, y: i.pose.position.y, kind: i.source === "rendered" ? "rendered" : i.split }));
  const W = 500, H = 360, pad = 24;
  const svg = document.createElementNS("http://www.w3.org/2000/svg", "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("class", "cams");
  svg.setAttribute("role", "img");
  svg.setAttribute("aria-label", `Top-down view of ${pts.length} camera positions`);
  if (!pts.length && !area) return svg;
  const xs = pts.map((p) => p.x), ys = pts.map((p) => p.y);
  if (area) xs.push(area.min.x, area.max.x), ys.push(area.min.y, area.max.y);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const s = Math.min((W - 2 * pad) / (x1 - x0 || 1), (H - 2 * pad) / (y1 - y0 || 1));
  const colors = { train: "#0b5cad", test: "#bc4c00", val: "#8250df", rendered: "#6e7781" };
  if (area) {
    const r = document.createElementNS("http://www.w3.org/2000/svg", "rect");
    r.setAttribute("x", pad + (area.min.x - x0) * s);
    r.setAttribute("y", H - pad - (area.max.y - y0) * s);
    r.setAttribute("width", (area.max.x - area.min.x) * s);
    r.setAttribute("height", (area.max.y - area.min.y) * s);
    r.setAttribute("fill", "#e6f0d8"); r.setAttribute("stroke", "#6b8f3a");
    r.setAttribute("id", "footprint");
    const t = document.createElementNS("http://www.w3.org/2000/svg", "title");
    t.textContent = "the scene's footprint"; r.append(t);
    svg.append(r);
  }
  for (const p of pts) {
    const c = document.createElementNS("http://www.w3.org/2000/svg", "circle");
    c.setAttribute("cx", pad + (p.x - x0) * s);
    c.setAttribute("cy", H - pad - (p.y - y0) * s);
    c.setAttribute("r", p.kind === "rendered" ? 2.5 : 4);
    c.setAttribute("fill", colors[p.kind] || "#000");
    svg.append(c);
  }
  let ly = 14;
  for (const [k, col] of Object.entries(area ? { ...colors, "scene footprint": "#6b8f3a" } : colors)) {
    const t = document.createElementNS("http://www.w3.org/2000/svg", "text");
    t.setAttribute("x", 6); t.setAttribute("y", ly); t.setAttribute("fill", col); t.setAttribute("font-size", "12");
    t.textContent = `● ${k}`; svg.append(t); ly += 14;
  }
  return svg;
}

function within(m, key) {
  return m.metrics && m.metrics.within && typeof m.metrics.within[key] === "number" ? `${fmt(m.metrics.within[key] * 100, 0)} %` : "–";
}
// A version's plots (the PNGs of its report files; the SVGs are the same drawings).
function plots(m, id) {
  const files = (m.metrics && m.metrics.report_files) || {};
  const names = Object.keys(files).filter((n) => n.endsWith(".png")).sort();
  const path = (n) => `/v1/environments/${enc(m.environment || currentEnv)}/models/${m.version}/files/${enc(n)}`;
  if (!names.length) return h("p", { id }, `v${m.version} has no plots (not evaluated)`);
  return h("div", { id, class: "plots" }, names.map((n) => h("figure", {},
    apiImage(path(n), `${n.replace(/_/g, " ").replace(".png", "")} of v${m.version}`, "plot"),
    h("figcaption", {}, h("button", { type: "button", class: "link", onclick: async () => {
      const svg = n.replace(/\.png$/, ".svg");
      window.open(await objectUrl(path(svg in files ? svg : n)), "_blank");
    } }, `open ${n.replace(/\.png$/, "")} full size`)))));
}
// The first images of a kind, with their split and position, and a button for more.
function gallery(title, list, env) {
  const PAGE = 12;
  const grid = h("div", { class: "gallery", id: `gallery-${title.toLowerCase()}` });
  let shown = 0;
  const more = h("button", { type: "button", class: "secondary", onclick: () => add() }, "Show more");
  function add() {
    for (const i of list.slice(shown, shown + PAGE)) {
      const p = i.pose.position;
      grid.append(h("figure", {},
        apiImage(`/v1/environments/${enc(env)}/images/${i.id}/file`, `${i.name} (${i.split})`, "thumb"),
        h("figcaption", {}, `${i.name} · ${i.split} · ${fmt(p.x)}, ${fmt(p.y)}, ${fmt(p.z)}`)));
    }
    shown = Math.min(list.length, shown + PAGE);
    more.hidden = shown >= list.length;
  }
  add();
  return h("section", {}, h("h3", {}, `${title} (${list.length})`), list.length ? grid : h("p", {}, "none"), more);
}
let currentEnv = null;

function metricsCells(m) {
  const p = m.metrics && m.metrics.position_error_m, r = m.metrics && m.metrics.rotation_error_deg;
  return [h("td", {}, p ? `${fmt(p.mean)} / ${fmt(p.median)} m` : "–"), h("td", {}, r ? `${fmt(r.mean, 1)} / ${fmt(r.median, 1)}°` : "–")];
}

async function environmentPage(name) {
  currentEnv = name;
  const path = `/v1/environments/${enc(name)}`;
  const [env, images, models, scene] = await Promise.all([
    api("GET", path), api("GET", `${path}/images?limit=10000`), api("GET", `${path}/models`), sceneOf(name),
  ]);
  const msg = h("div", {});
  // Edit: description, camera, geodetic origin.
  const origin = env.geodetic_origin || {};
  const edit = h("form", { id: "edit-env", onsubmit: async (e) => {
    e.preventDefault();
    const f = edit.elements;
    const patch = { description: f.description.value };
    try {
      if (f.camera.value.trim()) patch.camera = JSON.parse(f.camera.value);
      if (f.lat.value !== "") patch.geodetic_origin = { lat: +f.lat.value, lon: +f.lon.value, height: +(f.alt.value || 0) };
      await api("PATCH", path, patch); msg.replaceChildren(h("p", { class: "ok" }, "saved"));
    } catch (err) { showError(msg, err); }
  } },
  h("label", {}, "Description", h("input", { name: "description", value: env.description })),
  h("label", {}, "Camera (JSON)", h("textarea", { name: "camera", rows: 2, cols: 40 }, env.camera ? JSON.stringify(env.camera) : "")),
  h("label", {}, "Origin latitude", h("input", { name: "lat", type: "number", step: "any", value: origin.lat })),
  h("label", {}, "longitude", h("input", { name: "lon", type: "number", step: "any", value: origin.lon })),
  h("label", {}, "altitude (m)", h("input", { name: "alt", type: "number", step: "any", value: origin.height })),
  writeButton("Save"));

  // Import a dataset archive, with upload progress and the import's errors as the API words them.
  const bar = h("progress", { id: "import-progress", value: 0, max: 1, "aria-label": "Upload progress" });
  const importOut = h("div", { id: "import-result", "aria-live": "polite" });
  const split = h("select", { id: "import-split", "aria-label": "Split" }, ["train", "test", "val"].map((s) => h("option", { value: s }, s)));
  const format = h("select", { id: "import-format", "aria-label": "Format" }, ["", "colmap", "cambridge", "7scenes"].map((s) => h("option", { value: s }, s || "detect")));
  const importZone = dropZone("import-file", "Dataset archive (.tar, .tar.gz, .zip)", ".tar,.gz,.tgz,.zip", async (file) => {
    if (!canWrite()) { showError(importOut, new Error("this key is read-only")); return; }
    importOut.replaceChildren(`uploading ${file.name}…`);
    const q = `split=${split.value}${format.value ? `&format=${format.value}` : ""}`;
    try {
      const r = await upload("POST", `${path}/datasets?${q}`, file, typeOf(file), bar);
      importOut.replaceChildren(h("p", { class: "ok" }, `imported ${r.imported} images (${r.format}, ${r.split})`),
        r.warnings.length ? h("ul", {}, r.warnings.map((w) => h("li", {}, w))) : null);
      say("import done"); setTimeout(route, 300);
    } catch (e) { showError(importOut, e); }
  }, true);
  const sceneOut = h("div", { id: "scene-result", "aria-live": "polite" },
    h("p", { id: "scene-status" }, scene ? `current scene: ${scene.format}, ${bytes(scene.size_bytes)}, uploaded ${time(scene.created_at)} (${scene.uploads} upload${scene.uploads === 1 ? "" : "s"})` : "no scene yet: rendering needs one"));
  const sceneBar = h("progress", { value: 0, max: 1, "aria-label": "Scene upload progress" });
  const sceneZone = dropZone("scene-file", "Scene (.glb, or .zip of .obj + .mtl + textures)", ".glb,.zip", async (file) => {
    if (!canWrite()) { showError(sceneOut, new Error("this key is read-only")); return; }
    sceneOut.replaceChildren(`uploading ${file.name}…`);
    try {
      const r = await upload("PUT", `${path}/scene`, file, typeOf(file), sceneBar);
      sceneOut.replaceChildren(h("p", { class: "ok" }, `scene stored: ${r.triangles} triangles, ${r.vertices} vertices, ${r.textures} textures`));
    } catch (e) { showError(sceneOut, e); }
  }, true);

  // Retrain: the parameters the API accepts (render count, training mode, epochs, input size).
  const retrainOut = h("div", { id: "retrain-result" });
  const retrain = h("form", { id: "retrain", onsubmit: async (e) => {
    e.preventDefault();
    const f = retrain.elements;
    const train = { mode: f.mode.value };
    if (f.epochs.value) train.epochs = +f.epochs.value;
    if (f.input.value) train.input = f.input.value;
    if (f.batch.value) train.batch_size = +f.batch.value;
    if (f.lr.value) train.lr = +f.lr.value;
    if (f.beta.value) train.beta = +f.beta.value;
    if (f.real_share.value) train.real_share = +f.real_share.value;
    if (f.photometric.value) train.photometric = f.photometric.value === "on";
    if (f.seed.value) train.seed = +f.seed.value;
    const render = { count: +f.count.value, max_width: +f.width.value, sampler: f.sampler.value };
    if (f.seed.value) render.seed = +f.seed.value;
    const params = { render, train };
    try {
      const job = await api("POST", `${path}/jobs`, { kind: f.kind.value, params: f.kind.value === "train" ? train : params });
      retrainOut.replaceChildren(h("p", { class: "ok" }, `job ${job.id} queued `), h("a", { href: "#/jobs" }, "follow it on Jobs"));
    } catch (err) { showError(retrainOut, err); }
  } },
  h("label", {}, "Kind", h("select", { name: "kind" }, h("option", { value: "retrain" }, "retrain (render → train → evaluate → promote)"), h("option", { value: "train" }, "train only"))),
  h("label", {}, "Rendered views", h("input", { name: "count", type: "number", min: 1, max: 10000, value: 24 })),
  h("label", {}, "Where (sampler)", h("select", { name: "sampler" },
    h("option", { value: "envelope" }, "envelope: closer, higher, oblique views where the real set has none"),
    h("option", { value: "perturb" }, "perturb: around the training poses"),
    h("option", { value: "volume" }, "volume: anywhere above the mesh"),
    h("option", { value: "trajectory" }, "trajectory: the training poses themselves"))),
  h("label", {}, "Render width (px)", h("input", { name: "width", type: "number", min: 32, value: 160 })),
  h("label", {}, "Training", h("select", { name: "mode" }, h("option", { value: "full" }, "full"), h("option", { value: "head" }, "head only"))),
  h("label", {}, "Epochs (empty: the recipe's budget)", h("input", { name: "epochs", type: "number", min: 1 })),
  h("label", {}, "Input WxH", h("input", { name: "input", placeholder: "80x60" })),
  h("label", {}, "Batch", h("input", { name: "batch", type: "number", min: 1 })),
  h("label", {}, "Learning rate", h("input", { name: "lr", type: "number", step: "any", min: 0 })),
  h("label", {}, "β (empty: learned balance)", h("input", { name: "beta", type: "number", step: "any", min: 0 })),
  h("label", {}, "Least real share per epoch", h("input", { name: "real_share", type: "number", step: "any", min: 0, max: 1 })),
  h("label", {}, "Photometric augmentation", h("select", { name: "photometric" }, h("option", { value: "" }, "the recipe's"), h("option", { value: "on" }, "on"), h("option", { value: "off" }, "off"))),
  h("label", {}, "Seed", h("input", { name: "seed", type: "number", min: 0 })),
  writeButton("Start"));

  // Models: metrics, activation (roll back included), comparison.
  const sorted = [...models].sort((a, b) => b.version - a.version);
  const modelRows = sorted.map((m) => h("tr", { "data-version": m.version },
    h("td", {}, `v${m.version}`), h("td", {}, m.status), ...metricsCells(m),
    h("td", {}, m.metrics && m.metrics.count !== undefined ? m.metrics.count : "–"),
    h("td", {}, time(m.activated_at || m.created_at)),
    h("td", {}, m.status === "active" ? "serving" : writeButton(`Activate v${m.version}`, async () => {
      if (!confirm(`Activate version ${m.version} of ${name}? Every replica serves it within seconds.`)) return;
      try { await api("POST", `${path}/models/${m.version}/activate`); say(`v${m.version} active`); route(); }
      catch (e) { alert(e.message); }
    }))));
  const cmpOut = h("div", { id: "compare" });
  const pick = (id) => h("select", { id, "aria-label": id }, sorted.map((m) => h("option", { value: m.version }, `v${m.version}`)));
  const a = pick("compare-a"), b = pick("compare-b");
  if (sorted.length > 1) b.value = sorted[1].version;
  const compare = () => {
    const [ma, mb] = [a.value, b.value].map((v) => models.find((m) => String(m.version) === v));
    if (!ma || !mb) return;
    const row = (label, f) => h("tr", {}, h("th", { scope: "row" }, label), h("td", {}, f(ma)), h("td", {}, f(mb)));
    const st = (m, k, s, d) => (m.metrics && m.metrics[k] ? fmt(m.metrics[k][s], d) : "–");
    cmpOut.replaceChildren(h("table", {}, h("thead", {}, h("tr", {}, h("th", {}, ""), h("th", {}, `v${ma.version}`), h("th", {}, `v${mb.version}`))),
      h("tbody", {},
        row("status", (m) => m.status),
        row("position mean (m)", (m) => st(m, "position_error_m", "mean")),
        row("position median (m)", (m) => st(m, "position_error_m", "median")),
        row("rotation mean (°)", (m) => st(m, "rotation_error_deg", "mean", 1)),
        row("rotation median (°)", (m) => st(m, "rotation_error_deg", "median", 1)),
        row("within 0.25 m, 2°", (m) => within(m, "0.25m_2deg")),
        row("within 0.5 m, 5°", (m) => within(m, "0.5m_5deg")),
        row("within 5 m, 10°", (m) => within(m, "5m_10deg")),
        row("trained in", (m) => (m.metrics && m.metrics.training && m.metrics.training.seconds ? `${fmt(m.metrics.training.seconds, 0)} s` : "–")))),
      h("div", { class: "side-by-side" }, plots(ma, "cmp-a"), plots(mb, "cmp-b")));
  };
  a.onchange = compare; b.onchange = compare;

  // The evaluation plots of the newest evaluated version.
  const evaluated = sorted.find((m) => m.metrics && m.metrics.report_files);
  const realImages = images.filter((i) => i.source !== "rendered");
  const renderedImages = images.filter((i) => i.source === "rendered");
  const real = realImages.length;
  view().replaceChildren(
    h("h2", {}, `Environment ${env.name}`),
    h("p", {}, `${real} real and ${images.length - real} rendered images · created ${time(env.created_at)}`),
    edit, msg,
    h("div", { class: "grid" },
      h("section", {}, h("h2", {}, "Import a dataset"), h("div", {}, split, " ", format), importZone, bar, importOut),
      h("section", {}, h("h2", {}, "Scene"), sceneZone, sceneBar, sceneOut),
      h("section", {}, h("h2", {}, "Camera positions (top-down, x → east, y ↑ north)"), cameraPlot(images, env.extent))),
    h("h2", {}, "Models"),
    sorted.length ? h("table", { id: "models" }, h("thead", {}, h("tr", {}, ["Version", "Status", "Position mean / median", "Rotation mean / median", "Test images", "Since", ""].map((t) => h("th", { scope: "col" }, t)))), h("tbody", {}, modelRows)) : h("p", {}, "No model yet."),
    evaluated ? h("section", {}, h("h2", {}, `Evaluation plots of v${evaluated.version}`), plots(evaluated, "plots")) : null,
    sorted.length > 1 ? h("div", {}, h("h2", {}, "Compare two versions"), a, " ", b, cmpOut) : null,
    h("h2", {}, "Images"),
    h("div", { class: "grid" }, gallery("Real", realImages, name), gallery("Rendered", renderedImages, name)),
    h("h2", {}, "Retrain"), retrain, retrainOut);
  if (sorted.length > 1) compare();
}

async function jobsPage() {
  const filters = h("form", { id: "job-filters", onsubmit: (e) => { e.preventDefault(); refresh(); } },
    h("label", {}, "Environment", h("input", { name: "env" })),
    h("label", {}, "Status", h("select", { name: "status" }, ["", "queued", "running", "succeeded", "failed", "cancelled", "dead"].map((s) => h("option", { value: s }, s || "any")))),
    h("label", {}, "Kind", h("select", { name: "kind" }, ["", "render", "train", "evaluate", "retrain"].map((s) => h("option", { value: s }, s || "any")))),
    h("button", { type: "submit", class: "secondary" }, "Filter"));
  const body = h("tbody", {});
  const detail = h("div", { id: "job-detail" });
  const table = h("table", { id: "jobs" }, h("thead", {}, h("tr", {}, ["Id", "Kind", "Environment", "Status", "Progress", "Message", ""].map((t) => h("th", { scope: "col" }, t)))), body);
  view().replaceChildren(h("h2", {}, "Jobs"), filters, table, detail);
  async function refresh() {
    const f = filters.elements;
    const q = new URLSearchParams({ limit: "100" });
    for (const k of ["env", "status", "kind"]) if (f[k].value) q.set(k, f[k].value);
    let jobs;
    try { jobs = await api("GET", `/v1/jobs?${q}`); } catch (e) { showError(detail, e); return; }
    body.replaceChildren(...jobs.map((j) => h("tr", { "data-job": j.id, "data-status": j.status },
      h("td", {}, h("button", { type: "button", class: "secondary", onclick: () => { detail.replaceChildren(h("h2", {}, `Job ${j.id}`), h("pre", {}, JSON.stringify({ params: j.params, result: j.result, error: j.error }, null, 2))); } }, `#${j.id}`)),
      h("td", {}, j.kind), h("td", {}, j.environment || ""), h("td", { class: "status" }, j.status),
      h("td", {}, h("progress", { value: j.progress, max: 1, "aria-label": `progress of job ${j.id}` })),
      h("td", {}, j.progress_message || (j.error ? j.error.message || JSON.stringify(j.error) : "")),
      h("td", {}, ["queued", "running"].includes(j.status) ? writeButton("Cancel", async () => {
        try { await api("POST", `/v1/jobs/${j.id}/cancel`); refresh(); } catch (e) { alert(e.message); }
      }, "danger") : ""))));
  }
  await refresh();
  state.timer = setInterval(refresh, 1000);
}

async function tryPage() {
  const envs = await api("GET", "/v1/environments");
  const select = h("select", { id: "try-env", "aria-label": "Environment" }, envs.map((e) => h("option", { value: e.name }, e.name)));
  const out = h("div", { id: "try-result", "aria-live": "polite" });
  const zone = dropZone("try-file", "Image (JPEG or PNG)", "image/jpeg,image/png", async (file) => {
    out.replaceChildren(`localizing ${file.name}…`);
    const started = performance.now();
    try {
      const r = await api("POST", `/v1/environments/${enc(select.value)}/localize`, file, typeOf(file));
      const ms = performance.now() - started;
      const p = r.pose.position, q = r.pose.orientation;
      out.replaceChildren(h("table", {}, h("tbody", {},
        h("tr", {}, h("th", { scope: "row" }, "position (m)"), h("td", { id: "try-position" }, `x ${fmt(p.x, 3)}, y ${fmt(p.y, 3)}, z ${fmt(p.z, 3)}`)),
        h("tr", {}, h("th", { scope: "row" }, "orientation (w, x, y, z)"), h("td", {}, [q.w, q.x, q.y, q.z].map((v) => fmt(v, 4)).join(", "))),
        r.geodetic ? h("tr", {}, h("th", { scope: "row" }, "WGS84"), h("td", {}, `${fmt(r.geodetic.lat, 7)}°, ${fmt(r.geodetic.lon, 7)}°, ${fmt(r.geodetic.height, 2)} m`)) : null,
        h("tr", {}, h("th", { scope: "row" }, "model"), h("td", {}, `v${r.model_version}`)),
        h("tr", {}, h("th", { scope: "row" }, "latency"), h("td", {}, `${fmt(ms, 0)} ms (decode ${fmt(r.decode_ms, 1)} ms, inference ${fmt(r.inference_ms, 1)} ms)`)))));
    } catch (e) { showError(out, e); }
  });
  view().replaceChildren(h("h2", {}, "Try it"), h("label", {}, "Environment", select), zone, out);
}

// --- Routing and sign-in -------------------------------------------------------------------------
async function route() {
  clearInterval(state.timer);
  for (const u of state.urls.splice(0)) URL.revokeObjectURL(u);
  if (!state.key) return showLogin();
  const hash = location.hash || "#/environments";
  for (const a of document.querySelectorAll("nav a")) {
    if (hash.startsWith(a.getAttribute("href"))) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
  try {
    if (!state.me) {
      state.me = await api("GET", "/v1/me");
      $("#who").textContent = `${state.me.prefix} · ${state.me.role}${state.me.environment ? ` · ${state.me.environment} only` : ""}`;
      $("#logout").hidden = false;
    }
    if (hash.startsWith("#/env/")) await environmentPage(decodeURIComponent(hash.slice(6)));
    else if (hash.startsWith("#/jobs")) await jobsPage();
    else if (hash.startsWith("#/try")) await tryPage();
    else await environmentsPage();
  } catch (e) {
    if (e.status === 401) { sessionStorage.removeItem(KEY); state.key = null; state.me = null; return showLogin(e.message); }
    showError(view(), e);
  }
}
function showLogin(message) {
  $("#login").hidden = false;
  view().replaceChildren(message ? h("p", { class: "error", role: "alert" }, message) : "");
  $("#key").focus();
}
document.addEventListener("DOMContentLoaded", () => {
  $("#login-form").addEventListener("submit", (e) => {
    e.preventDefault();
    state.key = $("#key").value.trim();
    sessionStorage.setItem(KEY, state.key);
    $("#key").value = "";
    $("#login").hidden = true;
    state.me = null;
    route();
  });
  $("#logout").addEventListener("click", () => {
    sessionStorage.removeItem(KEY); state.key = null; state.me = null;
    $("#who").textContent = ""; $("#logout").hidden = true; showLogin();
  });
  window.addEventListener("hashchange", route);
  route();
});
