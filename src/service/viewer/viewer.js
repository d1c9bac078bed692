// hairbake's viewer: the service's API from a page (same origin; no build step, no library).
// Submit a bake (the scene checked against proto/scene.schema.json first), watch it on its
// event stream, look at its frames (exposure, frame slider, play, compare with another bake or
// frame), and list the farm's bakes and jobs.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { token: sessionStorage.getItem("hairbake-token") || "", schema: null, bake: null, frames: 1, images: new Map(), playing: false, events: null, started: null, flip: false, drawn: 0, retry: 1000 };

/** Decoded frames kept, at most (the least recently used closed first). */
const KEEP_FRAMES = 48;

// ---- HTTP ------------------------------------------------------------------------------------

/** A problem document's detail as a list of {field, message} (the service joins field errors as
 * "path: message; path: message"). */
function fieldErrors(detail) {
  return String(detail || "").split("; ").filter((s) => s.length).map((part) => {
    const at = part.indexOf(": ");
    const field = at > 0 && !part.slice(0, at).includes(" ") ? part.slice(0, at) : "";
    return { field, message: field ? part.slice(at + 2) : part };
  });
}

class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

async function api(method, path, body, extraHeaders) {
  const headers = Object.assign({}, extraHeaders || {});
  if (state.token) headers["Authorization"] = `Bearer ${state.token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (response.status === 401) showTokenForm("the server asks for a bearer token");
  if (!response.ok && response.status !== 304) {
    let problem = { title: response.statusText, detail: "" };
    try { problem = await response.json(); } catch (_) { /* not a problem document */ }
    throw new ApiError(response.status, problem);
  }
  return response;
}

// ---- token -----------------------------------------------------------------------------------

function showTokenForm(why) {
  $("token-form").hidden = false;
  $("token-state").textContent = why;
}

function setupToken() {
  if (document.body.dataset.token === "required") showTokenForm(state.token ? "token set for this tab" : "the server needs a bearer token");
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    state.token = $("token").value.trim();
    sessionStorage.setItem("hairbake-token", state.token);
    $("token").value = "";
    $("token-state").textContent = state.token ? "token set for this tab" : "no token";
  });
}

// ---- the scene schema: a JSON Schema subset (what schemars writes) ------------------------------

function resolve(schema, root) {
  while (schema && schema.$ref) schema = root.$defs[schema.$ref.replace("#/$defs/", "")];
  return schema || {};
}

function typeOf(v) {
  if (v === null) return "null";
  if (Array.isArray(v)) return "array";
  if (typeof v === "number") return Number.isInteger(v) ? "integer" : "number";
  return typeof v;
}

/** Errors of `value` against `schema` as [{field, message}], `path` its dotted path. */
function validate(value, schema, root, path) {
  schema = resolve(schema, root);
  const errors = [];
  const here = (message) => errors.push({ field: path, message });
  if (schema.oneOf || schema.anyOf) {
    const options = schema.oneOf || schema.anyOf;
    const results = options.map((o) => validate(value, o, root, path));
    const fits = results.filter((r) => r.length === 0).length;
    if (schema.oneOf ? fits === 1 : fits >= 1) return errors;
    // The option the value comes closest to (fewest errors, then the deepest) names the fault.
    if (fits > 1) return [{ field: path, message: "matches more than one form" }];
    results.sort((a, b) => a.length - b.length || b[0].field.length - a[0].field.length);
    return results[0];
  }
  if (schema.type !== undefined) {
    const types = Array.isArray(schema.type) ? schema.type : [schema.type];
    const t = typeOf(value);
    if (!types.includes(t) && !(t === "integer" && types.includes("number"))) {
      here(`must be ${types.join(" or ")}, got ${t}`);
      return errors;
    }
  }
  if (schema.enum && !schema.enum.some((e) => JSON.stringify(e) === JSON.stringify(value))) here(`must be one of ${schema.enum.map((e) => JSON.stringify(e)).join(", ")}`);
  if (schema.const !== undefined && JSON.stringify(schema.const) !== JSON.stringify(value)) here(`must be ${JSON.stringify(schema.const)}`);
  if (typeof value === "number") {
    if (schema.minimum !== undefined && value < schema.minimum) here(`must be at least ${schema.minimum}, got ${value}`);
    if (schema.maximum !== undefined && value > schema.maximum) here(`must be at most ${schema.maximum}, got ${value}`);
  }
  if (Array.isArray(value)) {
    if (schema.minItems !== undefined && value.length < schema.minItems) here(`needs at least ${schema.minItems} items, got ${value.length}`);
    if (schema.maxItems !== undefined && value.length > schema.maxItems) here(`takes at most ${schema.maxItems} items, got ${value.length}`);
    const items = schema.prefixItems || null;
    value.forEach((v, i) => {
      const s = items ? items[i] : schema.items;
      if (s) errors.push(...validate(v, s, root, `${path}[${i}]`));
    });
  }
  if (value && typeof value === "object" && !Array.isArray(value)) {
    const props = schema.properties || {};
    for (const key of schema.required || []) if (!(key in value)) errors.push({ field: path ? `${path}.${key}` : key, message: "is required" });
    for (const [key, v] of Object.entries(value)) {
      const field = path ? `${path}.${key}` : key;
      if (props[key]) errors.push(...validate(v, props[key], root, field));
      else if (schema.additionalProperties === false) errors.push({ field, message: "unknown field" });
      else if (typeof schema.additionalProperties === "object") errors.push(...validate(v, schema.additionalProperties, root, field));
    }
  }
  return errors;
}

async function schema() {
  if (!state.schema) state.schema = await (await api("GET", "/scene.schema.json")).json();
  return state.schema;
}

// ---- submit ----------------------------------------------------------------------------------

function showErrors(title, errors) {
  const box = $("errors");
  box.replaceChildren();
  if (!errors.length && !title) return;
  const heading = document.createElement("p");
  heading.textContent = title;
  box.append(heading);
  if (errors.length) {
    const list = document.createElement("ul");
    for (const e of errors) {
      const item = document.createElement("li");
      if (e.field) {
        const code = document.createElement("code");
        code.textContent = e.field;
        item.append(code, `: ${e.message}`);
      } else item.textContent = e.message;
      item.dataset.field = e.field;
      list.append(item);
    }
    box.append(list);
  }
}

async function submitBake(event) {
  event.preventDefault();
  showErrors("", []);
  let scene = $("builtin").value;
  if (document.querySelector("input[name=scene-kind]:checked").value === "json") {
    const file = $("scene-file").files[0];
    const text = file ? await file.text() : $("scene-json").value;
    try {
      scene = JSON.parse(text || "{}");
    } catch (e) {
      showErrors("The scene is not JSON", [{ field: "", message: e.message }]);
      return;
    }
    const errors = validate(scene, await schema(), await schema(), "");
    if (errors.length) {
      showErrors("The scene does not match proto/scene.schema.json (not sent)", errors.map((e) => ({ field: e.field ? `scene.${e.field}` : "scene", message: e.message })));
      return;
    }
  }
  const body = { scene, rays: Number($("rays").value) || 64, source: $("source").value };
  if ($("strands").value) body.strands = Number($("strands").value);
  try {
    const response = await api("POST", "/v1/bakes", body);
    watch(await response.json());
  } catch (e) {
    if (!(e instanceof ApiError)) throw e;
    showErrors(`The service refused the bake (${e.status} ${e.problem.title || ""})`, fieldErrors(e.problem.detail));
  }
}

// ---- watch -----------------------------------------------------------------------------------

function seconds(s) {
  if (s < 60) return `${s.toFixed(1)} s`;
  const whole = Math.round(s);
  return `${Math.floor(whole / 60)} min ${whole % 60} s`;
}

function showStatus(bake) {
  state.bake = bake;
  $("bake-id").textContent = bake.id;
  $("bake-state").textContent = bake.state;
  $("progress").value = bake.progress;
  $("cancel").disabled = !(bake.state === "queued" || bake.state === "running");
  let text = `${Math.round(100 * bake.progress)} %`;
  if (bake.state === "running") {
    const now = performance.now() / 1000;
    if (!state.started || bake.progress < state.started.p) state.started = { t: now, p: bake.progress };
    const rate = (bake.progress - state.started.p) / (now - state.started.t);
    if (rate > 0) text += `, about ${seconds((1 - bake.progress) / rate)} left`;
  } else if (bake.state === "succeeded") text = `done in ${seconds(bake.seconds || 0)}`;
  else if (bake.state === "failed") text = `failed: ${bake.error}`;
  else if (bake.state === "canceled") text = "canceled";
  $("progress-text").textContent = text;
  const plan = $("plan");
  const choices = bake.plan || [];
  plan.hidden = choices.length === 0;
  plan.tBodies[0].replaceChildren(...choices.map((c) => row([c.effect, c.decision, c.reason, `${c.cost_seconds.toFixed(2)} s`])));
}

function row(cells) {
  const tr = document.createElement("tr");
  for (const c of cells) {
    const td = document.createElement("td");
    if (c instanceof Node) td.append(c);
    else td.textContent = c;
    tr.append(td);
  }
  return tr;
}

/** Forgets the frames drawn for another bake. */
function resetLook() {
  stopPlay();
  for (const entry of state.images.values()) if (entry.image) entry.image.close();
  state.images.clear();
  state.flip = false;
  state.frames = 1;
  $("frame-slider").max = "0";
  $("frame-slider").value = "0";
  $("frame-count").textContent = "1";
  $("frame-number").textContent = "0";
  $("frame-caption").textContent = "no frame yet";
  const canvas = $("frame-canvas");
  canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
  delete canvas.dataset.frame;
}

function watch(bake) {
  if (state.events) state.events.close();
  if (!state.bake || state.bake.id !== bake.id) {
    state.started = null;
    resetLook();
  }
  showStatus(bake);
  if (bake.state === "succeeded") return ready(bake);
  if (bake.state !== "queued" && bake.state !== "running") return;
  const events = new EventSource(`/v1/bakes/${bake.id}/events`);
  state.events = events;
  events.addEventListener("progress", (e) => {
    const b = JSON.parse(e.data);
    state.retry = 1000;
    showStatus(b);
    if (b.state !== "queued" && b.state !== "running") {
      events.close();
      if (b.state === "succeeded") ready(b);
    }
  });
  events.onerror = () => {
    // The stream ended or the server is busy or gone: poll, and go on watching while it runs,
    // waiting longer after each failure (up to half a minute).
    events.close();
    const again = () => setTimeout(async () => {
      if (!state.bake || state.bake.id !== bake.id) return;
      try {
        watch(await (await api("GET", `/v1/bakes/${bake.id}`)).json());
      } catch (_) {
        $("progress-text").textContent = "connection lost; trying again";
        state.retry = Math.min(30000, state.retry * 2);
        again();
      }
    }, state.retry);
    again();
  };
}

async function cancel() {
  if (!state.bake) return;
  try {
    showStatus(await (await api("DELETE", `/v1/bakes/${state.bake.id}`)).json());
  } catch (e) {
    if (!(e instanceof ApiError)) return showErrors("Cancel failed", [{ field: "", message: String(e) }]);
    showErrors(`Cancel refused (${e.status})`, fieldErrors(e.problem.detail));
  }
}

// ---- look ------------------------------------------------------------------------------------

function ready(bake) {
  state.frames = bake.frames || 1;
  $("frame-slider").max = String(state.frames - 1);
  $("frame-slider").value = "0";
  $("frame-count").textContent = String(state.frames);
  show(0);
}

/** The decoded frame `n` of bake `id`: fetched once (the browser's cache revalidates it by its
 * ETag), the last `KEEP_FRAMES` kept decoded. */
async function frameImage(id, n) {
  const key = `${id}/${n}`;
  const known = state.images.get(key);
  if (known) {
    // Most recently used last.
    state.images.delete(key);
    state.images.set(key, known);
    return known.image ? known : known.pending;
  }
  const pending = (async () => {
    const response = await api("GET", `/v1/bakes/${encodeURIComponent(id)}/frames/${n}`);
    const image = await createImageBitmap(await response.blob());
    return { image, timing: response.headers.get("Server-Timing") };
  })();
  const slot = { pending };
  state.images.set(key, slot);
  try {
    const entry = await pending;
    if (state.images.get(key) === slot) state.images.set(key, entry);
    else entry.image.close();
    while (state.images.size > KEEP_FRAMES) {
      const [oldest, value] = state.images.entries().next().value;
      if (value.image) value.image.close();
      state.images.delete(oldest);
    }
    return entry;
  } catch (e) {
    if (state.images.get(key) === slot) state.images.delete(key);
    throw e;
  }
}

/** sRGB 8-bit to sRGB 8-bit through linear light times 2^stops. */
function exposureTable(stops) {
  const gain = Math.pow(2, stops);
  const table = new Uint8ClampedArray(256);
  for (let i = 0; i < 256; i++) {
    const c = i / 255;
    const linear = c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4);
    const l = Math.min(1, linear * gain);
    table[i] = Math.round(255 * (l <= 0.0031308 ? 12.92 * l : 1.055 * Math.pow(l, 1 / 2.4) - 0.055));
  }
  return table;
}

function draw(canvas, image, stops) {
  canvas.width = image.width;
  canvas.height = image.height;
  const g = canvas.getContext("2d");
  g.drawImage(image, 0, 0);
  if (stops !== 0) {
    const pixels = g.getImageData(0, 0, canvas.width, canvas.height);
    const t = exposureTable(stops);
    const d = pixels.data;
    for (let i = 0; i < d.length; i += 4) { d[i] = t[d[i]]; d[i + 1] = t[d[i + 1]]; d[i + 2] = t[d[i + 2]]; }
    g.putImageData(pixels, 0, 0);
  }
}

/** A heat map of |a - b| / max(a, b) per pixel (luminance), black 0 to white 100 %. */
function drawDifference(canvas, a, b) {
  const w = Math.min(a.width, b.width), h = Math.min(a.height, b.height);
  const read = (image) => {
    const c = new OffscreenCanvas(w, h);
    const g = c.getContext("2d");
    g.drawImage(image, 0, 0);
    return g.getImageData(0, 0, w, h).data;
  };
  const [da, db] = [read(a), read(b)];
  canvas.width = w;
  canvas.height = h;
  const g = canvas.getContext("2d");
  const out = g.createImageData(w, h);
  let sum = 0;
  for (let i = 0; i < da.length; i += 4) {
    const la = 0.2126 * da[i] + 0.7152 * da[i + 1] + 0.0722 * da[i + 2];
    const lb = 0.2126 * db[i] + 0.7152 * db[i + 1] + 0.0722 * db[i + 2];
    const e = Math.abs(la - lb) / Math.max(la, lb, 1);
    sum += e;
    // Black, red, yellow, white.
    out.data[i] = Math.min(255, 765 * e);
    out.data[i + 1] = Math.min(255, Math.max(0, 765 * e - 255));
    out.data[i + 2] = Math.min(255, Math.max(0, 765 * e - 510));
    out.data[i + 3] = 255;
  }
  g.putImageData(out, 0, 0);
  return sum / (w * h);
}

/** Draws frame `n` (and what it is compared with); a later call supersedes an earlier one
 * still waiting for its images. */
async function show(n) {
  if (!state.bake || state.bake.state !== "succeeded") return;
  const generation = ++state.drawn;
  const id = state.bake.id;
  $("frame-number").textContent = String(n);
  try {
    const entry = await frameImage(id, n);
    const mode = $("compare-mode").value;
    const other = mode === "off" ? null : await frameImage($("compare-bake").value.trim() || id, $("compare-frame").value === "" ? n : Number($("compare-frame").value));
    if (generation !== state.drawn) return;
    const stops = Number($("exposure").value);
    const flipped = mode === "flip" && state.flip;
    draw($("frame-canvas"), flipped ? other.image : entry.image, stops);
    const canvas = $("frame-canvas");
    canvas.dataset.frame = String(n);
    canvas.setAttribute("aria-label", `Shaded frame ${n}${flipped ? " of the compared bake" : ""}`);
    $("frame-caption").textContent = `${flipped ? "compared bake, " : ""}frame ${n}, ${entry.image.width} x ${entry.image.height}${entry.timing ? `; ${entry.timing}` : ""}`;
    compare(mode, entry.image, other && other.image, stops);
  } catch (e) {
    if (generation === state.drawn) $("frame-caption").textContent = `frame ${n}: ${e.message}`;
  }
  // The next few, ahead of the slider.
  for (let k = 1; k <= 3 && n + k < state.frames; k++) frameImage(id, n + k).catch(() => {});
}

function compare(mode, image, other, stops) {
  const figure = $("compare-figure");
  figure.hidden = mode === "off" || mode === "flip";
  $("flip").hidden = mode !== "flip";
  const label = `bake ${($("compare-bake").value.trim() || state.bake.id).slice(0, 12)}, frame ${$("compare-frame").value === "" ? "the same" : $("compare-frame").value}`;
  if (mode === "side") {
    draw($("compare-canvas"), other, stops);
    $("compare-caption").textContent = label;
  } else if (mode === "diff") {
    const mean = drawDifference($("compare-canvas"), image, other);
    $("compare-caption").textContent = `relative difference against ${label}, mean ${(100 * mean).toFixed(1)} %`;
  }
}

function stopPlay() {
  state.playing = false;
  $("play").setAttribute("aria-pressed", "false");
}

/** Plays the frames in a loop, each shown before the next is asked for (at most 8 a second). */
async function play() {
  if (state.playing || state.frames < 2) return stopPlay();
  state.playing = true;
  $("play").setAttribute("aria-pressed", "true");
  while (state.playing) {
    const started = performance.now();
    const slider = $("frame-slider");
    slider.value = String((Number(slider.value) + 1) % state.frames);
    await show(Number(slider.value));
    await new Promise((r) => setTimeout(r, Math.max(0, 125 - (performance.now() - started))));
  }
}

// ---- farm ------------------------------------------------------------------------------------

let bakesAfter = null, jobsAfter = null;

/** Table row `tr` made a button (click, Enter or Space) that runs `pick`, its failure shown as
 * `failed`. */
function selectable(tr, failed, pick) {
  tr.className = "selectable";
  tr.tabIndex = 0;
  tr.setAttribute("role", "button");
  const run = () => pick().catch((e) => showErrors(failed, [{ field: "", message: String(e.message || e) }]));
  tr.addEventListener("click", run);
  tr.addEventListener("keydown", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); run(); } });
  return tr;
}

async function listBakes(more) {
  const filter = $("bake-filter").value;
  const query = new URLSearchParams({ limit: "20" });
  if (filter) query.set("state", filter);
  if (more && bakesAfter) query.set("after", bakesAfter);
  try {
    const page = await (await api("GET", `/v1/bakes?${query}`)).json();
    const rows = page.bakes.map((b) => {
      const code = document.createElement("code");
      code.textContent = b.id.slice(0, 16);
      const tr = row([code, b.state, `${Math.round(100 * b.progress)} %`, b.seconds == null ? "" : b.seconds.toFixed(1)]);
      return selectable(tr, "Reading the bake failed", () => api("GET", `/v1/bakes/${b.id}`).then((r) => r.json()).then(watch));
    });
    const body = $("bakes").tBodies[0];
    if (more) body.append(...rows); else body.replaceChildren(...rows);
    bakesAfter = page.next;
    $("bakes-more").hidden = !page.next;
  } catch (e) { showErrors(`Listing bakes failed (${e.status})`, fieldErrors(e.problem && e.problem.detail)); }
}

async function listJobs(more) {
  const query = new URLSearchParams({ limit: "20" });
  if (more && jobsAfter) query.set("after", jobsAfter);
  try {
    const page = await (await api("GET", `/v1/jobs?${query}`)).json();
    const rows = page.jobs.map((j) => {
      const code = document.createElement("code");
      code.textContent = j.id.slice(0, 16);
      const bake = document.createElement("code");
      bake.textContent = j.bake.slice(0, 16);
      const tr = row([code, bake, j.state, String(j.priority)]);
      return selectable(tr, "Reading the job failed", () => jobFrames(j.id));
    });
    const body = $("jobs").tBodies[0];
    if (more) body.append(...rows); else body.replaceChildren(...rows);
    jobsAfter = page.next;
    $("jobs-more").hidden = !page.next;
  } catch (e) { showErrors(`Listing jobs failed (${e.status})`, fieldErrors(e.problem && e.problem.detail)); }
}

/** Thumbnails shown of a job's frames, at most (the rest listed by state only). */
const STRIP_FRAMES = 48;

async function jobFrames(id) {
  const job = await (await api("GET", `/v1/jobs/${id}`)).json();
  const strip = $("job-frames");
  for (const img of strip.querySelectorAll("img")) if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  const wanted = [];
  strip.replaceChildren(...job.frames.map((f, i) => {
    const figure = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = `frame ${f.frame}, ${f.state}`;
    const caption = document.createElement("figcaption");
    caption.textContent = `${f.frame}: ${f.state}${f.error ? ` (${f.error})` : ""}`;
    figure.append(img, caption);
    // The job's own frames (cached as it rendered them); PNGs only, a few at a time.
    if (f.state === "done" && i < STRIP_FRAMES && f.url.includes("format=png")) wanted.push([img, f.url]);
    return figure;
  }));
  const next = async () => {
    for (let item = wanted.shift(); item; item = wanted.shift()) {
      try { item[0].src = URL.createObjectURL(await (await api("GET", item[1])).blob()); } catch (_) { item[0].alt += " (not fetched)"; }
    }
  };
  await Promise.all([next(), next(), next()]);
}

// ---- wiring ----------------------------------------------------------------------------------

window.addEventListener("DOMContentLoaded", () => {
  setupToken();
  $("bake-form").addEventListener("submit", (e) => submitBake(e).catch((err) => showErrors("Submit failed", [{ field: "", message: String(err) }])));
  $("cancel").addEventListener("click", cancel);
  $("frame-slider").addEventListener("input", () => show(Number($("frame-slider").value)));
  $("exposure").addEventListener("input", () => {
    const v = Number($("exposure").value);
    $("exposure-value").textContent = `${v >= 0 ? "+" : ""}${v.toFixed(2)}`;
    show(Number($("frame-slider").value));
  });
  for (const id of ["compare-mode", "compare-bake", "compare-frame"]) $(id).addEventListener("change", () => { state.flip = false; show(Number($("frame-slider").value)); });
  $("flip").addEventListener("click", () => { state.flip = !state.flip; $("flip").setAttribute("aria-pressed", String(state.flip)); show(Number($("frame-slider").value)); });
  $("scene-file").addEventListener("change", () => { document.querySelector("input[name=scene-kind][value=json]").checked = true; });
  $("play").addEventListener("click", play);
  $("refresh").addEventListener("click", () => { listBakes(false); listJobs(false); });
  $("bake-filter").addEventListener("change", () => listBakes(false));
  $("bakes-more").addEventListener("click", () => listBakes(true));
  $("jobs-more").addEventListener("click", () => listJobs(true));
  $("scene-json").addEventListener("input", () => { document.querySelector("input[name=scene-kind][value=json]").checked = true; });
  listBakes(false);
  listJobs(false);
});
