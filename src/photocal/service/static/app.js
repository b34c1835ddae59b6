// photocal's page: upload a photo, see its camera and horizon, stand an object on its ground.
// Plain JavaScript, no build step, nothing fetched from elsewhere.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { file: null, results: {}, current: null, marker: null, busy: false };

function token() { return sessionStorage.getItem("photocal-token") || ""; }

async function api(path, options = {}) {
  const headers = Object.assign({}, options.headers || {});
  if (token()) headers["Authorization"] = "Bearer " + token();
  const response = await fetch(path, Object.assign({}, options, { headers }));
  if (response.status === 401) {
    $("auth").hidden = false;
    $("token").focus();
    throw new Error("this service needs an access token");
  }
  if (!response.ok) {
    let message = response.status + " " + response.statusText;
    try { message = (await response.json()).error || message; } catch (e) { /* not JSON */ }
    throw new Error(message);
  }
  return response;
}

function say(text) { $("status").textContent = text; }
function fail(error) {
  $("error").textContent = error.message || String(error);
  $("error").hidden = false;
  say("");
}
function clearError() { $("error").hidden = true; $("error").textContent = ""; }

function fmt(value, std, unit) {
  if (value === null || value === undefined) return "unknown";
  const s = std === null || std === undefined ? "" : " ± " + std.toFixed(1);
  return value.toFixed(1) + s + unit;
}

async function calibrate(refine) {
  const key = refine ? "fused" : "network";
  if (state.results[key]) return state.results[key];
  const form = new FormData();
  form.append("image", state.file, state.file.name || "photo");
  form.append("refine", refine ? "true" : "false");
  const response = await api("/v1/calibrate", { method: "POST", body: form });
  state.results[key] = await response.json();
  return state.results[key];
}

function show(result) {
  state.current = result;
  $("vfov").textContent = fmt(result.vfov_deg, result.vfov_std_deg, "°");
  $("pitch").textContent = fmt(result.pitch_deg, result.pitch_std_deg, "°");
  $("roll").textContent = fmt(result.roll_deg, result.roll_std_deg, "°");
  $("focal").textContent = result.focal_px.toFixed(0) + " px";
  const lines = result.fusion.model === "network"
    ? "the network alone"
    : result.fusion.model + " model of " + result.fusion.inliers + " line segments";
  $("source").textContent = "field of view from " + result.vfov_source + "; " + lines;
  const list = $("warnings");
  list.replaceChildren(...result.warnings.map((w) => {
    const li = document.createElement("li");
    li.textContent = w;
    return li;
  }));
  const svg = $("overlay");
  svg.setAttribute("viewBox", "0 0 " + result.width + " " + result.height);
  svg.setAttribute("preserveAspectRatio", "none");
  const line = $("horizon");
  if (result.horizon_left_px && result.horizon_right_px) {
    line.setAttribute("x1", result.horizon_left_px[0]);
    line.setAttribute("y1", result.horizon_left_px[1]);
    line.setAttribute("x2", result.horizon_right_px[0]);
    line.setAttribute("y2", result.horizon_right_px[1]);
    line.style.display = "";
  } else {
    line.style.display = "none";
  }
  const json = new Blob([JSON.stringify(result, null, 2)], { type: "application/json" });
  $("download-json").href = URL.createObjectURL(json);
  $("download-overlay").removeAttribute("href");
  api(result.overlay_url).then((r) => r.blob()).then((blob) => {
    $("download-overlay").href = URL.createObjectURL(blob);
  }).catch(() => {});
  $("result").hidden = false;
  say("Calibrated " + (result.path || "the photo") + ".");
}

async function handle(file) {
  if (!file) return;
  clearError();
  state.file = file;
  state.results = {};
  state.marker = null;
  $("marker").style.display = "none";
  $("composite").hidden = true;
  $("download-composite").hidden = true;
  $("photo").src = URL.createObjectURL(file);
  say("Calibrating…");
  try {
    show(await calibrate(!$("network-only").checked));
  } catch (error) {
    fail(error);
  }
}

function placeMarker(x, y) {
  const r = state.current;
  state.marker = [Math.min(Math.max(x, 0), r.width), Math.min(Math.max(y, 0), r.height)];
  const m = $("marker");
  m.setAttribute("cx", state.marker[0]);
  m.setAttribute("cy", state.marker[1]);
  m.setAttribute("r", Math.max(r.width, r.height) / 120);
  m.style.display = "";
}

async function insertAt(x, y) {
  if (state.busy || !state.current) return;
  clearError();
  placeMarker(x, y);
  state.busy = true;
  const bar = $("progress");
  bar.hidden = false;
  bar.value = 0;
  try {
    const form = new FormData();
    form.append("result_id", state.current.id);
    form.append("x", String(state.marker[0]));
    form.append("y", String(state.marker[1]));
    form.append("mesh", $("mesh").value);
    form.append("camera_height", $("camera-height").value);
    form.append("spp", $("quality").value);
    const job = await (await api("/v1/insert", { method: "POST", body: form })).json();
    say("Rendering the object…");
    for (;;) {
      await new Promise((done) => setTimeout(done, 400));
      const s = await (await api(job.url)).json();
      bar.value = s.progress;
      if (s.state === "failed") throw new Error(s.error || "the render failed");
      if (s.state === "done") {
        const blob = await (await api(s.result_url)).blob();
        const url = URL.createObjectURL(blob);
        $("composite").src = url;
        $("composite").hidden = false;
        $("download-composite").href = url;
        $("download-composite").hidden = false;
        $("composite").scrollIntoView({ block: "nearest" });
        say("Inserted a " + $("mesh").value + " " + s.info.distance_m.toFixed(1) + " m away.");
        break;
      }
    }
  } catch (error) {
    fail(error);
  } finally {
    state.busy = false;
    bar.hidden = true;
  }
}

function imagePoint(event) {
  const img = $("photo");
  const box = img.getBoundingClientRect();
  return [
    (event.clientX - box.left) / box.width * state.current.width,
    (event.clientY - box.top) / box.height * state.current.height,
  ];
}

async function loadMeshes() {
  try {
    const { meshes } = await (await api("/v1/meshes")).json();
    $("mesh").replaceChildren(...meshes.map((name) => {
      const o = document.createElement("option");
      o.value = name;
      o.textContent = name;
      return o;
    }));
  } catch (error) { /* shown when the user acts */ }
}

function init() {
  const drop = $("drop");
  $("file").addEventListener("change", (e) => handle(e.target.files[0]));
  drop.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); $("file").click(); }
  });
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    handle(e.dataTransfer.files[0]);
  });
  window.addEventListener("paste", (e) => {
    const item = [...(e.clipboardData || {}).items || []].find((i) => i.type.startsWith("image/"));
    if (item) handle(item.getAsFile());
  });
  $("network-only").addEventListener("change", async (e) => {
    if (!state.file) return;
    clearError();
    say("Calibrating…");
    try { show(await calibrate(!e.target.checked)); } catch (error) { fail(error); }
  });
  const stage = $("stage");
  stage.addEventListener("click", (e) => { if (state.current) insertAt(...imagePoint(e)); });
  stage.addEventListener("keydown", (e) => {
    if (!state.current) return;
    const r = state.current;
    const step = (e.shiftKey ? 0.05 : 0.01) * Math.max(r.width, r.height);
    const at = state.marker || [r.width / 2, r.height * 0.8];
    const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] };
    if (moves[e.key]) {
      e.preventDefault();
      placeMarker(at[0] + moves[e.key][0], at[1] + moves[e.key][1]);
    } else if (e.key === "Enter") {
      e.preventDefault();
      insertAt(...at);
    }
  });
  $("token-save").addEventListener("click", () => {
    sessionStorage.setItem("photocal-token", $("token").value.trim());
    $("auth").hidden = true;
    loadMeshes();
    if (state.file) handle(state.file);
  });
  loadMeshes();
}

init();
