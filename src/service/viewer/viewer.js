// hairbake's viewer: the service's API from a page (same origin; no build step, no library).
// Submit a bake (the scene checked against proto/scene.schema.json first), watch it on its
// event stream, look at its frames (exposure, frame slider, play, compare with another bake or
// frame, each frame's timings), see its whole plan, run and read its accuracy ladder (a table and
// the error-against-time plot), and list the farm's bakes and jobs by state.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { token: sessionStorage.getItem("hairbake-token") || "", schema: null, bake: null, frames: 1, images: new Map(), playing: false, events: null, started: null, flip: false, drawn: 0, retry: 1000, ladder: null, ladderEvents: null };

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
  if (!state.fullPlan) showPlan(bake.plan || [], "(the occlusion half, which the bake followed)");
}

function showPlan(choices, note) {
  const plan = $("plan");
  plan.hidden = choices.length === 0;
  $("plan-note").textContent = note;
  plan.tBodies[0].replaceChildren(...choices.map((c) => {
    const tr = row([c.effect, c.decision, c.reason, `${c.cost_seconds.toFixed(2)} s`]);
    tr.cells[3].className = "num";
    return tr;
  }));
}

/** The whole plan the bake's frames are shaded with (the environment half too). */
async function fullPlan(id) {
  try {
    const plan = await (await api("GET", `/v1/bakes/${id}/plan`)).json();
    if (!state.bake || state.bake.id !== id) return;
    state.fullPlan = plan;
    showPlan(plan.choices, `(the whole plan its frames are shaded with; planned in ${seconds(plan.seconds)}${plan.cached ? ", environment half from the plan cache" : ""})`);
  } catch (e) {
    if (e instanceof ApiError && state.bake && state.bake.id === id) $("plan-note").textContent = `(the occlusion half; the rest could not be read: ${e.message})`;
  }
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
  if (bake.kind === "ladder") return watchLadderOf(bake);
  if (state.events) state.events.close();
  if (!state.bake || state.bake.id !== bake.id) {
    state.started = null;
    state.fullPlan = null;
    resetLook();
    resetLadder();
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
  $("ladder-run").disabled = false;
  fullPlan(bake.id);
  lookLadder();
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

/** A Server-Timing header (`name;dur=ms;desc=text, ...`) as a sentence. */
function describeTiming(header) {
  if (!header) return "no timings";
  const metrics = header.split(",").map((part) => {
    const [name, ...params] = part.trim().split(";");
    const m = { name };
    for (const p of params) {
      const [k, v] = p.split("=");
      m[k.trim()] = (v || "").replace(/^"|"$/g, "");
    }
    return m;
  });
  const cache = metrics.find((m) => m.name === "cache");
  if (cache) return `from the cache (${cache.desc || "?"}${cache.dur ? `, read in ${cache.dur} ms` : ""})`;
  const total = metrics.find((m) => m.name === "total");
  const parts = metrics.filter((m) => m.name !== "total" && m.dur !== undefined).map((m) => `${m.name} ${m.dur}`);
  return `rendered in ${total ? total.dur : "?"} ms (${parts.join(", ")} ms)`;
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
    $("frame-caption").textContent = `${flipped ? "compared bake, " : ""}frame ${n}, ${entry.image.width} x ${entry.image.height}; ${describeTiming(entry.timing)}`;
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

// ---- measure: the accuracy ladder ------------------------------------------------------------

function ladderQuery() {
  return { truth_samples: Number($("truth-samples").value) || 64, quick: $("ladder-quick").checked };
}

function resetLadder() {
  if (state.ladderEvents) state.ladderEvents.close();
  state.ladder = null;
  $("ladder-run").disabled = true;
  $("ladder-cancel").hidden = true;
  $("ladder-progress").value = 0;
  $("ladder-state").textContent = "no ladder yet";
  $("ladder").hidden = true;
  $("ladder-figure").hidden = true;
}

/** Which ladder question is current: a reply to an older one (another bake, other settings) is
 * dropped. */
let ladderAsked = 0;

/** The ladder of the bake being looked at with the form's settings, if one was asked for. */
async function lookLadder() {
  if (!state.bake) return;
  const asked = ++ladderAsked;
  const q = ladderQuery();
  try {
    const record = await (await api("GET", `/v1/bakes/${state.bake.id}/ladder?truth_samples=${q.truth_samples}&quick=${q.quick}`)).json();
    if (asked === ladderAsked) watchLadder(record);
  } catch (e) {
    if (asked !== ladderAsked) return;
    if (!(e instanceof ApiError)) throw e;
    if (state.ladderEvents) state.ladderEvents.close();
    $("ladder").hidden = true;
    $("ladder-figure").hidden = true;
    $("ladder-cancel").hidden = true;
    $("ladder-progress").value = 0;
    $("ladder-state").textContent = e.status === 404 ? "not run with these settings yet" : `unavailable: ${e.message}`;
  }
}

async function runLadder(event) {
  event.preventDefault();
  if (!state.bake) return;
  const asked = ++ladderAsked;
  try {
    const record = await (await api("POST", `/v1/bakes/${state.bake.id}/ladder`, ladderQuery())).json();
    if (asked === ladderAsked) watchLadder(record);
  } catch (e) {
    if (!(e instanceof ApiError)) throw e;
    if (asked === ladderAsked) $("ladder-state").textContent = `refused (${e.status}): ${e.message}`;
  }
}

/** A ladder row picked in the farm's list: the bake it measures, then the ladder. */
async function watchLadderOf(record) {
  const of = new URL(record.ladder, location.href);
  $("truth-samples").value = of.searchParams.get("truth_samples");
  $("ladder-quick").checked = of.searchParams.get("quick") === "true";
  const bakeId = of.pathname.split("/")[3];
  if (!state.bake || state.bake.id !== bakeId) watch(await (await api("GET", `/v1/bakes/${bakeId}`)).json());
  else lookLadder();
}

function showLadderState(record) {
  state.ladder = record;
  $("ladder-progress").value = record.progress;
  const running = record.state === "queued" || record.state === "running";
  $("ladder-cancel").hidden = !running;
  let text = `ladder ${record.id.slice(0, 12)}: ${record.state}`;
  if (running) text += `, ${Math.round(100 * record.progress)} % of its steps`;
  else if (record.state === "succeeded") text += ` in ${seconds(record.seconds || 0)}`;
  else if (record.state === "failed") text += `: ${record.error}`;
  $("ladder-state").textContent = text;
}

function watchLadder(record) {
  if (state.ladderEvents) state.ladderEvents.close();
  showLadderState(record);
  if (record.state === "succeeded") {
    // (The service answers a ladder whose result is lost as queued again, so a result is there.)
    if (record.result) showLadder(record.result);
    return;
  }
  $("ladder").hidden = true;
  $("ladder-figure").hidden = true;
  if (record.state !== "queued" && record.state !== "running") return;
  const events = new EventSource(`/v1/bakes/${record.id}/events`);
  state.ladderEvents = events;
  events.addEventListener("progress", (e) => {
    const r = JSON.parse(e.data);
    if (!state.ladder || state.ladder.id !== r.id) return events.close();
    showLadderState(r);
    if (r.state !== "queued" && r.state !== "running") {
      events.close();
      if (r.state === "succeeded") lookLadder();
    }
  });
  events.onerror = () => {
    events.close();
    setTimeout(() => { if (state.ladder && state.ladder.id === record.id) lookLadder(); }, 2000);
  };
}

async function cancelLadder() {
  if (!state.ladder) return;
  try {
    showLadderState(await (await api("DELETE", `/v1/bakes/${state.ladder.id}`)).json());
  } catch (e) {
    if (e instanceof ApiError) $("ladder-state").textContent = `cancel refused (${e.status}): ${e.message}`;
  }
}

/** Below this many hair pixels a ladder's errors are flagged as saying little. */
const LADDER_FEW_PIXELS = 100;

const percent = (x) => `${(100 * x).toFixed(2)} %`;
const signed = (x) => `${x >= 0 ? "+" : ""}${(100 * x).toFixed(2)} %`;

function showLadder(result) {
  const few = result.hair_pixels < LADDER_FEW_PIXELS ? ` (only ${result.hair_pixels}: errors this few pixels judge say little; use more strands or a larger image)` : "";
  $("ladder-reference").textContent = `${result.truth_samples} samples per point, ${seconds(result.reference_seconds)}, its own noise ${percent(result.reference_noise)}; ${result.hair_pixels} hair pixels${few} and ${result.skin_pixels} skin pixels${result.quick ? "; quick ladder" : ""}`;
  const body = $("ladder").tBodies[0];
  body.replaceChildren(...result.rungs.map((r) => {
    const tr = row([`${r.name}${r.front ? " *" : ""}`, r.method, r.parameters, `${r.seconds.toFixed(2)} s`, `${r.frame_seconds.toFixed(2)} s`, `${r.speed_up.toFixed(r.speed_up < 10 ? 1 : 0)}x`, percent(r.rmse), signed(r.mean), r.psnr_db == null ? "n/a" : `${r.psnr_db.toFixed(1)} dB`, signed(r.skin_mean)]);
    for (const td of [...tr.cells].slice(3)) td.className = "num";
    tr.dataset.rung = r.name;
    return tr;
  }));
  $("ladder").hidden = false;
  $("ladder-plot").replaceChildren(ladderPlot(result));
  $("ladder-figure").hidden = false;
}

const SVG = "http://www.w3.org/2000/svg";

function svg(name, attributes, text) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attributes)) e.setAttribute(k, String(v));
  if (text !== undefined) e.textContent = text;
  return e;
}

/** Ticks of a log axis over [lo, hi]: 1, 2, 5 times powers of ten (only the powers when
 * those are more than eight), with the axis widened to the ticks around the data. */
function logTicks(lo, hi) {
  const all = [];
  for (let k = Math.floor(Math.log10(lo)) - 1; k <= Math.ceil(Math.log10(hi)); k++) for (const m of [1, 2, 5]) all.push(m * Math.pow(10, k));
  const below = all.filter((t) => t <= lo * (1 + 1e-9)).pop();
  const above = all.find((t) => t >= hi * (1 - 1e-9));
  let ticks = all.filter((t) => t >= below && t <= above);
  if (ticks.length > 8) ticks = ticks.filter((t) => Math.abs(Math.log10(t) - Math.round(Math.log10(t))) < 1e-9 || t === below || t === above);
  return ticks;
}

function tickLabel(t, unit) {
  const text = t >= 1 ? String(Math.round(t * 100) / 100) : t.toPrecision(1);
  return `${text}${unit}`;
}

/** Relative RMSE against time, both on log axes; the Pareto front joined. Labels for the front
 * and the default path where they do not overlap one already placed. */
function ladderPlot(result) {
  const rungs = result.rungs.filter((r) => r.seconds > 0 && Number.isFinite(r.rmse) && r.rmse > 0);
  const [W, H, left, right, top, bottom] = [640, 340, 60, 16, 12, 40];
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "ladder-plot-title" });
  root.append(svg("title", { id: "ladder-plot-title" }, `Relative RMSE against time for ${rungs.length} rungs`));
  if (rungs.length === 0) return root;
  const xt = logTicks(Math.min(...rungs.map((r) => r.seconds)), Math.max(...rungs.map((r) => r.seconds)));
  const yt = logTicks(Math.min(...rungs.map((r) => r.rmse)), Math.max(...rungs.map((r) => r.rmse)));
  const scale = (ticks, a, b) => (v) => a + (b - a) * (Math.log10(v) - Math.log10(ticks[0])) / (Math.log10(ticks[ticks.length - 1]) - Math.log10(ticks[0]) || 1);
  const X = scale(xt, left, W - right);
  const Y = scale(yt, H - bottom, top);
  for (const t of xt) {
    root.append(svg("line", { class: "grid", x1: X(t), x2: X(t), y1: top, y2: H - bottom }));
    root.append(svg("text", { x: X(t), y: H - bottom + 14, "text-anchor": "middle" }, tickLabel(t, " s")));
  }
  for (const e of yt) {
    root.append(svg("line", { class: "grid", x1: left, x2: W - right, y1: Y(e), y2: Y(e) }));
    root.append(svg("text", { x: left - 6, y: Y(e) + 4, "text-anchor": "end" }, tickLabel(100 * e, " %")));
  }
  root.append(svg("line", { class: "axis", x1: left, x2: W - right, y1: H - bottom, y2: H - bottom }));
  root.append(svg("line", { class: "axis", x1: left, x2: left, y1: top, y2: H - bottom }));
  root.append(svg("text", { x: (left + W - right) / 2, y: H - 6, "text-anchor": "middle" }, "time (log scale)"));
  root.append(svg("text", { x: 12, y: (top + H - bottom) / 2, transform: `rotate(-90 12 ${(top + H - bottom) / 2})`, "text-anchor": "middle" }, "relative RMSE (log scale)"));
  const front = rungs.filter((r) => r.front).sort((a, b) => a.seconds - b.seconds);
  if (front.length > 1) root.append(svg("polyline", { class: "front", points: front.map((r) => `${X(r.seconds)},${Y(r.rmse)}`).join(" ") }));
  const placed = [];
  for (const r of rungs) {
    const colour = r.name.startsWith("default-path") ? "#b45309" : r.name.startsWith("reference") ? "#444" : "#0b57d0";
    const [x, y] = [X(r.seconds), Y(r.rmse)];
    const mark = r.name.startsWith("reference")
      ? svg("rect", { x: x - 4, y: y - 4, width: 8, height: 8 })
      : svg("circle", { cx: x, cy: y, r: 4.5 });
    mark.setAttribute("stroke", colour);
    mark.setAttribute("stroke-width", "1.5");
    mark.setAttribute("fill", r.front ? colour : "#fff");
    mark.dataset.rung = r.name;
    mark.append(svg("title", {}, `${r.name}: ${r.seconds.toFixed(2)} s, RMSE ${percent(r.rmse)}, mean ${signed(r.mean)}`));
    root.append(mark);
    if (r.front || r.name === "default-path") {
      // About 6 px a character at 11 px; right of the mark, or left of it near the edge.
      const w = 6 * r.name.length;
      const lx = x + 7 + w > W - right ? x - 7 - w : x + 7;
      const box = [lx, y - 16, lx + w, y - 4];
      if (!placed.some((b) => box[0] < b[2] && b[0] < box[2] && box[1] < b[3] && b[1] < box[3])) {
        placed.push(box);
        root.append(svg("text", { x: lx, y: y - 6 }, r.name));
      }
    }
  }
  return root;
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
      const tr = row([code, b.kind || "bake", b.state, `${Math.round(100 * b.progress)} %`, b.seconds == null ? "" : b.seconds.toFixed(1)]);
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
  const filter = $("job-filter").value;
  if (filter) query.set("state", filter);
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
  $("job-filter").addEventListener("change", () => listJobs(false));
  $("ladder-form").addEventListener("submit", (e) => runLadder(e).catch((err) => { $("ladder-state").textContent = String(err); }));
  $("ladder-cancel").addEventListener("click", cancelLadder);
  for (const id of ["truth-samples", "ladder-quick"]) $(id).addEventListener("change", () => lookLadder().catch(() => {}));
  $("scene-json").addEventListener("input", () => { document.querySelector("input[name=scene-kind][value=json]").checked = true; });
  listBakes(false);
  listJobs(false);
});
