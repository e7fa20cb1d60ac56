// fairway rider page: choose pickup and drop-off, call a cart, watch it come, cancel it.
// Plain JavaScript, no build step. Talks to fleet-web's API (dispatcher/web/app.py) and its event stream.
// Map coordinates: course metres (x east, y north, origin bottom-left); the SVG's user units are metres with
// y flipped (svgY = height_m - y) so that north is up.
"use strict";

const $ = (sel) => document.querySelector(sel);
const SVGNS = "http://www.w3.org/2000/svg";
const params = new URLSearchParams(location.search);
const KIOSK = params.get("kiosk");
const KIOSK_RESET_S = Math.max(2, Number(params.get("reset_s")) || 20);
const CANCELLABLE = new Set(["requested", "queued", "assigned", "to_pickup"]);
const STEP_OF = {requested: "wait", queued: "wait", assigned: "coming", to_pickup: "coming", boarding: "boarding",
                 to_dropoff: "riding", stranded: "riding", completed: "arrived"};
const STEPS = ["wait", "coming", "boarding", "riding", "arrived"];

const state = {
  course: null,
  places: [],
  byName: new Map(),
  choice: {pickup: null, dropoff: null},   // {kind: place|point|geo|text, ...}
  tapTarget: "pickup",
  rides: new Map(),                         // ride_id -> {view, receivedAt}
  dismissed: new Set(),
  site: {state: "connecting", up: false, message: "Connecting…"},
  serverOk: false,
  requestId: null,
  asking: false,
  showForm: true,
  follow: true,
  view: null,                               // current viewBox [x, y, w, h] in SVG units
  kioskTimer: null,
  events: null,
};

// --- small helpers ------------------------------------------------------------------------------------------
function el(tag, attrs = {}, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
function svg(tag, attrs = {}) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}
function newId() {
  const b = new Uint8Array(9);
  crypto.getRandomValues(b);
  return Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
}
function norm(s) { return s.toLowerCase().replace(/[-_\s]+/g, " ").trim(); }
function duration(s) {
  s = Math.max(0, Math.round(s));
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60), r = s % 60;
  if (m >= 10) return `${m} min`;
  return r ? `${m} min ${r} s` : `${m} min`;
}
async function api(method, path, body) {
  const opts = {method, headers: {}, credentials: "same-origin"};
  if (body !== undefined) {
    opts.headers["content-type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  let resp;
  try {
    resp = await fetch(path, opts);
  } catch (e) {
    const err = new Error("This page cannot reach its server. Check your connection; it keeps trying.");
    err.info = {code: "offline", title: "No connection.", message: err.message, suggestions: []};
    throw err;
  }
  const data = await resp.json().catch(() => ({}));
  if (!resp.ok) {
    const info = data.error || {code: "http_" + resp.status, title: `The server answered ${resp.status}.`,
                                message: "", suggestions: []};
    const err = new Error(info.message || info.title);
    err.info = info;
    err.status = resp.status;
    throw err;
  }
  return data;
}

// --- course and map ----------------------------------------------------------------------------------------
async function loadCourse() {
  const course = await api("GET", "/api/course");
  state.course = course;
  state.places = course.places;
  for (const p of course.places) state.byName.set(p.name, p);
  $("#course-name").textContent = "· " + course.title;
  document.title = `Call a cart · ${course.title}`;
  const m = $("#map");
  const img = $("#map-image");
  img.addEventListener("load", () => { m.dataset.ready = "1"; }, {once: true});
  img.setAttribute("href", "/" + course.map.url);
  img.setAttribute("width", course.width_m);
  img.setAttribute("height", course.height_m);
  state.view = [0, 0, course.width_m, course.height_m];
  m.setAttribute("viewBox", state.view.join(" "));
  const layer = $("#places-layer");
  for (const p of course.places) {
    const c = svg("circle", {cx: p.x, cy: course.height_m - p.y, r: 4, class: "place"});
    const t = svg("title");
    t.textContent = p.label;
    c.appendChild(t);
    layer.appendChild(c);
  }
  m.addEventListener("click", onMapTap);
  resizeMarkers();
}

function toSvg(x, y) { return [x, state.course.height_m - y]; }

function unit() {
  // metres per CSS pixel at the current zoom
  const m = $("#map");
  const r = m.getBoundingClientRect();
  if (!r.width || !state.view) return 1;
  return Math.max(state.view[2] / r.width, state.view[3] / r.height);
}

function setView(v) {
  const W = state.course.width_m, H = state.course.height_m;
  let [x, y, w, h] = v;
  w = Math.min(Math.max(w, 60), W); h = Math.min(Math.max(h, 40), H);
  x = Math.min(Math.max(x, 0), W - w); y = Math.min(Math.max(y, 0), H - h);
  state.view = [x, y, w, h];
  $("#map").setAttribute("viewBox", state.view.map((n) => n.toFixed(1)).join(" "));
  resizeMarkers();
}
function zoom(f) {
  const [x, y, w, h] = state.view;
  setView([x + w * (1 - f) / 2, y + h * (1 - f) / 2, w * f, h * f]);
}
function fitAll() {
  state.follow = true;
  setView([0, 0, state.course.width_m, state.course.height_m]);
  autoFit();
}
function autoFit() {
  // while following a ride: frame its cart and where it goes next
  if (!state.follow || !state.course) return;
  const pts = [];
  for (const {view} of state.rides.values()) {
    if (view.ended || state.dismissed.has(view.ride_id)) continue;
    const target = ["boarding", "to_dropoff", "stranded"].includes(view.state) ? view.dropoff : view.pickup;
    if (view.pose) pts.push([view.pose.x, view.pose.y]);
    if (target && target.x !== undefined) pts.push([target.x, target.y]);
  }
  if (pts.length < 1) return;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => state.course.height_m - p[1]);
  const pad = 60;
  let x0 = Math.min(...xs) - pad, x1 = Math.max(...xs) + pad, y0 = Math.min(...ys) - pad, y1 = Math.max(...ys) + pad;
  const r = $("#map").getBoundingClientRect();
  const aspect = r.width && r.height ? r.width / r.height : 1.4;
  // at least 240 m across, and never magnified past 1.25 screen pixels per image pixel (the map would blur)
  const minW = Math.max(240, (r.width || 0) / (state.course.map.px_per_m * 1.25));
  let w = Math.max(x1 - x0, minW), h = Math.max(y1 - y0, minW / aspect);
  if (w / h > aspect) h = w / aspect; else w = h * aspect;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  setView([cx - w / 2, cy - h / 2, w, h]);
}

function resizeMarkers() {
  const u = unit();
  document.querySelectorAll("#places-layer .place").forEach((c) => c.setAttribute("r", (5 * u).toFixed(2)));
  const m = $("#map");
  m.style.setProperty("--u", u);
  document.querySelectorAll("[data-scale]").forEach((g) => placeMarker(g));
}

function placeMarker(g) {
  const u = unit();
  const x = Number(g.dataset.x), y = Number(g.dataset.y), rot = Number(g.dataset.rot || 0);
  g.setAttribute("transform", `translate(${x.toFixed(2)} ${y.toFixed(2)}) rotate(${rot.toFixed(1)}) scale(${u.toFixed(3)})`);
}

function onMapTap(ev) {
  if (!state.course || state.asking) return;
  if (!$("#ask").offsetParent) return;  // the form is not shown
  const m = $("#map");
  const pt = m.createSVGPoint();
  pt.x = ev.clientX; pt.y = ev.clientY;
  const p = pt.matrixTransform(m.getScreenCTM().inverse());
  const x = p.x, y = state.course.height_m - p.y;
  const reach = 28 * unit();
  let best = null, bestD = Infinity;
  for (const pl of state.places) {
    const d = Math.hypot(pl.x - x, pl.y - y);
    if (d < bestD) { best = pl; bestD = d; }
  }
  const field = state.tapTarget;
  if (best && bestD <= reach) {
    choose(field, {kind: "place", name: best.name, label: best.label});
  } else {
    choose(field, {kind: "point", x: Math.round(x * 10) / 10, y: Math.round(y * 10) / 10,
                   label: `Map point (${Math.round(x)} m, ${Math.round(y)} m)`});
  }
  if (field === "pickup" && !state.choice.dropoff) setTapTarget("dropoff");
}

function setTapTarget(t) {
  state.tapTarget = t;
  document.querySelectorAll("#tap-target button").forEach((b) =>
    b.setAttribute("aria-pressed", String(b.dataset.target === t)));
}

// --- pins for pickup / drop-off and the carts ---------------------------------------------------------------
function drawPins() {
  const layer = $("#pins-layer");
  layer.replaceChildren();
  const add = (loc, cls, letter) => {
    if (!loc || loc.x === undefined) return;
    const [sx, sy] = toSvg(loc.x, loc.y);
    const g = svg("g", {class: "pin " + cls, "data-scale": "1"});
    g.dataset.x = sx; g.dataset.y = sy;
    g.appendChild(svg("path", {d: "M0 0 C -6 -9 -11 -14 -11 -21 A 11 11 0 1 1 11 -21 C 11 -14 6 -9 0 0 Z"}));
    const t = svg("text", {x: 0, y: -17, "text-anchor": "middle"});
    t.textContent = letter;
    g.appendChild(t);
    layer.appendChild(g);
    placeMarker(g);
  };
  const shown = new Set();
  for (const {view} of state.rides.values()) {
    if (view.ended || state.dismissed.has(view.ride_id)) continue;
    add(view.pickup, "pin-pickup", "A");
    add(view.dropoff, "pin-dropoff", "B");
    shown.add(view.ride_id);
  }
  if (!shown.size && $("#ask").offsetParent) {
    add(locOf(state.choice.pickup), "pin-pickup", "A");
    add(locOf(state.choice.dropoff), "pin-dropoff", "B");
  }
  if (state.me) {
    const [sx, sy] = toSvg(state.me.x, state.me.y);
    const g = svg("g", {class: "me", "data-scale": "1"});
    g.dataset.x = sx; g.dataset.y = sy;
    g.appendChild(svg("circle", {r: 8}));
    layer.appendChild(g);
    placeMarker(g);
  }
}

function locOf(choice) {
  if (!choice) return null;
  if (choice.kind === "place") {
    const p = state.byName.get(choice.name);
    return p ? {x: p.x, y: p.y} : null;
  }
  if (choice.kind === "point" || choice.kind === "geo") return {x: choice.x, y: choice.y};
  return null;
}

function drawCart(view) {
  const layer = $("#carts-layer");
  let g = layer.querySelector(`[data-ride="${CSS.escape(view.ride_id)}"]`);
  const pose = view.pose;
  if (!pose || view.ended) {
    if (g) g.remove();
    return;
  }
  if (!g) {
    g = svg("g", {class: "cart", "data-scale": "1", "data-ride": view.ride_id});
    g.appendChild(svg("circle", {r: 13, class: "cart-body"}));
    g.appendChild(svg("path", {d: "M 13 -6 L 22 0 L 13 6 Z", class: "cart-nose"}));
    const t = svg("text", {x: 0, y: 5, "text-anchor": "middle", class: "cart-label"});
    g.appendChild(t);
    const title = svg("title");
    g.appendChild(title);
    layer.appendChild(g);
  }
  const num = (view.cart_label || "").replace(/^Cart\s+/, "");
  g.querySelector(".cart-label").textContent = num.length <= 3 ? num : "";
  g.querySelector("title").textContent = view.cart_label || "your cart";
  g.querySelector(".cart-label").setAttribute("transform", `rotate(${(pose.heading * 180 / Math.PI).toFixed(1)})`);
  const [sx, sy] = toSvg(pose.x, pose.y);
  g.dataset.x = sx; g.dataset.y = sy;
  g.dataset.rot = (-pose.heading * 180 / Math.PI).toFixed(1);
  g.dataset.px = pose.x; g.dataset.py = pose.y;
  placeMarker(g);
}

function describeMap() {
  const parts = ["The course map."];
  for (const {view} of state.rides.values()) {
    if (view.ended || !view.pose || state.dismissed.has(view.ride_id)) continue;
    const target = ["boarding", "to_dropoff"].includes(view.state) ? view.dropoff : view.pickup;
    if (target && target.x !== undefined) {
      const d = Math.hypot(view.pose.x - target.x, view.pose.y - target.y);
      parts.push(`${view.cart_label} is ${Math.round(d)} m from ${target.label}.`);
    }
  }
  $("#map-desc").textContent = parts.join(" ");
}

// --- choosing places -----------------------------------------------------------------------------------------
function choose(field, choice) {
  state.choice[field] = choice;
  state.requestId = null;
  const input = $("#" + field);
  input.value = choice ? choice.label || choice.text || "" : "";
  input.removeAttribute("aria-invalid");
  closeList(field);
  $("#" + field + "-hint").textContent = "";
  drawPins();
  renderQuick();
}

function matches(query) {
  const q = norm(query);
  if (!q) return state.places;
  return state.places.filter((p) => norm(p.label).includes(q) || norm(p.name).includes(q));
}

function openList(field) {
  const input = $("#" + field);
  const list = $("#" + field + "-list");
  const found = matches(input.value).slice(0, 30);
  list.replaceChildren();
  found.forEach((p, i) => {
    const li = el("li", {role: "option", id: `${field}-opt-${i}`, "data-name": p.name, "aria-selected": "false"},
                  p.label);
    li.addEventListener("mousedown", (e) => e.preventDefault());
    li.addEventListener("click", () => { choose(field, {kind: "place", name: p.name, label: p.label}); input.focus(); });
    list.appendChild(li);
  });
  list.hidden = found.length === 0;
  input.setAttribute("aria-expanded", String(!list.hidden));
  input.removeAttribute("aria-activedescendant");
}
function closeList(field) {
  const list = $("#" + field + "-list");
  list.hidden = true;
  $("#" + field).setAttribute("aria-expanded", "false");
  $("#" + field).removeAttribute("aria-activedescendant");
}
function moveActive(field, delta) {
  const list = $("#" + field + "-list");
  if (list.hidden) openList(field);
  const opts = Array.from(list.children);
  if (!opts.length) return;
  let i = opts.findIndex((o) => o.getAttribute("aria-selected") === "true");
  i = i < 0 ? (delta > 0 ? 0 : opts.length - 1) : (i + delta + opts.length) % opts.length;
  opts.forEach((o, j) => o.setAttribute("aria-selected", String(j === i)));
  $("#" + field).setAttribute("aria-activedescendant", opts[i].id);
  opts[i].scrollIntoView({block: "nearest"});
}

function setupCombo(field) {
  const input = $("#" + field);
  input.addEventListener("input", () => {
    state.choice[field] = input.value.trim() ? {kind: "text", text: input.value.trim()} : null;
    state.requestId = null;
    input.removeAttribute("aria-invalid");
    openList(field);
    drawPins();
  });
  input.addEventListener("focus", () => { if (!KIOSK) openList(field); setTapTarget(field); });
  input.addEventListener("blur", () => setTimeout(() => closeList(field), 120));
  input.addEventListener("keydown", (e) => {
    const list = $("#" + field + "-list");
    if (e.key === "ArrowDown") { e.preventDefault(); moveActive(field, 1); }
    else if (e.key === "ArrowUp") { e.preventDefault(); moveActive(field, -1); }
    else if (e.key === "Escape") { closeList(field); }
    else if (e.key === "Enter") {
      const active = input.getAttribute("aria-activedescendant");
      if (active && !list.hidden) {
        e.preventDefault();
        const name = document.getElementById(active).dataset.name;
        const p = state.byName.get(name);
        choose(field, {kind: "place", name: p.name, label: p.label});
      } else {
        closeList(field);
      }
    }
  });
}

function renderQuick() {
  // kiosk: every place as a large button for the drop-off
  if (!KIOSK) return;
  const list = $("#quick-list");
  list.replaceChildren();
  for (const p of state.places) {
    if (state.choice.pickup && state.choice.pickup.name === p.name) continue;
    const li = el("li");
    const b = el("button", {type: "button", class: "quick-place",
                            "aria-pressed": String(!!state.choice.dropoff && state.choice.dropoff.name === p.name)},
                 p.label);
    b.addEventListener("click", () => choose("dropoff", {kind: "place", name: p.name, label: p.label}));
    li.appendChild(b);
    list.appendChild(li);
  }
}

function wire(choice) {
  if (!choice) return null;
  if (choice.kind === "place") return choice.name;
  if (choice.kind === "text") return choice.text;
  if (choice.kind === "point") return {x: choice.x, y: choice.y};
  if (choice.kind === "geo") return {lat: choice.lat, lon: choice.lon};
  return null;
}

async function whereAmI() {
  const hint = $("#pickup-hint");
  if (!navigator.geolocation) {
    hint.textContent = "This browser cannot tell where you are. Choose your pickup from the list or the map.";
    return;
  }
  hint.textContent = "Finding where you are…";
  navigator.geolocation.getCurrentPosition(async (pos) => {
    try {
      const r = await api("POST", "/api/locate", {lat: pos.coords.latitude, lon: pos.coords.longitude,
                                                  accuracy_m: pos.coords.accuracy});
      if (!r.inside) {
        state.me = null;
        hint.textContent = r.message;
        drawPins();
        return;
      }
      state.me = {x: r.x, y: r.y};
      const near = r.nearest ? ` (near ${r.nearest.label})` : "";
      choose("pickup", {kind: "geo", lat: r.lat, lon: r.lon, x: r.x, y: r.y, label: "Where I am" + near});
      hint.textContent = r.message || `Your pickup is where you are now${near}.`;
      setTapTarget("dropoff");
    } catch (e) {
      hint.textContent = e.info ? e.info.message : String(e);
    }
  }, (err) => {
    hint.textContent = err.code === 1
      ? "The page may not use your location (it was refused). Choose your pickup from the list or the map."
      : "Your phone could not find where you are. Choose your pickup from the list or the map.";
  }, {enableHighAccuracy: true, timeout: 15000, maximumAge: 10000});
}

// --- asking for a ride ---------------------------------------------------------------------------------------
function showFormError(info) {
  const box = $("#form-error");
  box.replaceChildren();
  if (!info) { box.hidden = true; return; }
  box.appendChild(el("p", {class: "error-title"}, info.title || "The request was refused."));
  if (info.message && info.message !== info.title) box.appendChild(el("p", {}, info.message));
  const field = info.field;
  if (field) $("#" + field).setAttribute("aria-invalid", "true");
  if (info.suggestions && info.suggestions.length) {
    const p = el("p", {class: "suggest"}, "Did you mean ");
    info.suggestions.forEach((s, i) => {
      const b = el("button", {type: "button", class: "suggestion"}, s.label);
      b.addEventListener("click", () => {
        choose(field || "dropoff", {kind: "place", name: s.name, label: s.label});
        showFormError(null);
        $("#ask-button").focus();
      });
      if (i) p.appendChild(document.createTextNode(i === info.suggestions.length - 1 ? " or " : ", "));
      p.appendChild(b);
    });
    p.appendChild(document.createTextNode("?"));
    box.appendChild(p);
  }
  box.hidden = false;
}

async function ask(e) {
  e.preventDefault();
  if (state.asking) return;
  const pickup = wire(state.choice.pickup), dropoff = wire(state.choice.dropoff);
  if (!pickup || !dropoff) {
    const field = !pickup ? "pickup" : "dropoff";
    showFormError({title: `Choose a ${field === "pickup" ? "pickup" : "drop-off"}.`, field, suggestions: []});
    $("#" + field).focus();
    return;
  }
  showFormError(null);
  state.requestId = state.requestId || newId();
  state.asking = true;
  const button = $("#ask-button");
  button.disabled = true;
  button.textContent = "Calling a cart…";
  try {
    const r = await api("POST", "/api/rides", {pickup, dropoff, passengers: Number($("#passengers").value),
                                               request_id: state.requestId});
    state.requestId = null;
    upsertRide(r.ride);
    state.showForm = false;
    state.follow = true;
    render();
    $("#rides-title").focus();
  } catch (err) {
    const info = err.info || {title: String(err), suggestions: []};
    if (info.code !== "offline" && info.code !== "site_unreachable") state.requestId = null;  // a new question
    showFormError(info);
  } finally {
    state.asking = false;
    button.textContent = "Call a cart";
    updateAskButton();
  }
}

async function cancelRide(rideId, card) {
  const box = card.querySelector(".card-error");
  const button = card.querySelector(".cancel");
  button.disabled = true;
  button.textContent = "Cancelling…";
  box.hidden = true;
  try {
    const r = await api("POST", `/api/rides/${encodeURIComponent(rideId)}/cancel`);
    upsertRide(r.ride);
  } catch (err) {
    const info = err.info || {title: String(err)};
    box.replaceChildren(el("p", {class: "error-title"}, info.title), el("p", {}, info.message || ""));
    box.hidden = false;
  } finally {
    button.textContent = "Cancel ride";
    button.disabled = false;
    render();
  }
}

async function dismiss(rideId) {
  state.dismissed.add(rideId);
  state.rides.delete(rideId);
  api("POST", `/api/rides/${encodeURIComponent(rideId)}/dismiss`).catch(() => {});
  if (!visibleRides().length) state.showForm = true;
  render();
}

// --- rides --------------------------------------------------------------------------------------------------
function upsertRide(view) {
  const old = state.rides.get(view.ride_id);
  if (old && old.view.updated_ts > view.updated_ts) {  // an older view (e.g. a late reply): keep the newer
    if (view.pose) old.view.pose = view.pose;
    return;
  }
  setRide(view);
}
function setRide(view) {
  const now = performance.now();
  const old = state.rides.get(view.ride_id);
  const endedAt = view.ended ? (old && old.endedAt) || now : null;
  state.rides.set(view.ride_id, {view, receivedAt: now, endedAt});
}
const ENDED_SHOWN_MS = 60000;  // with other rides open, an ended one is put away after a minute
function visibleRides() {
  const all = Array.from(state.rides.values()).filter(({view}) => !state.dismissed.has(view.ride_id));
  const open = all.some(({view}) => !view.ended);
  const now = performance.now();
  // open rides first (oldest first), then ended ones (latest first)
  return all.filter((e) => !(open && e.endedAt && now - e.endedAt > ENDED_SHOWN_MS))
    .sort((a, b) => (a.view.ended - b.view.ended) ||
                    (a.view.ended ? b.view.updated_ts - a.view.updated_ts : a.view.created_ts - b.view.created_ts));
}

function etaText(entry) {
  const v = entry.view;
  if (v.eta_s === null || v.eta_s === undefined || v.ended) return null;
  const left = v.eta_s - (performance.now() - entry.receivedAt) / 1000 * (v.eta_rate || 1);
  const when = left <= 1 ? "any moment now" : "in " + duration(left);
  if (v.state === "to_dropoff") return `Arriving at ${v.dropoff.label} ${when}`;
  if (["assigned", "to_pickup"].includes(v.state)) return `At ${v.pickup.label} ${when}`;
  return null;
}

function renderRides() {
  const list = $("#ride-list");
  const rides = visibleRides();
  const seen = new Set();
  for (const entry of rides) {
    const v = entry.view;
    seen.add(v.ride_id);
    let card = list.querySelector(`[data-ride="${CSS.escape(v.ride_id)}"]`);
    if (!card) {
      card = $("#ride-card").content.firstElementChild.cloneNode(true);
      card.dataset.ride = v.ride_id;
      card.querySelector(".headline").setAttribute("aria-live", "polite");
      card.querySelector(".cancel").addEventListener("click", () => cancelRide(v.ride_id, card));
      card.querySelector(".dismiss").addEventListener("click", () => dismiss(v.ride_id));
      list.appendChild(card);
    }
    card.dataset.state = v.state;
    card.dataset.phase = v.phase;
    card.querySelector(".badge").textContent = v.cart_label || (v.ended ? "" : "No cart yet");
    card.querySelector(".state-line").hidden = !v.cart_label && v.ended;
    const head = card.querySelector(".headline");
    if (head.textContent !== v.headline) head.textContent = v.headline;
    card.querySelector(".detail").textContent = v.detail;
    card.querySelector(".from").textContent = v.pickup ? v.pickup.label : "";
    card.querySelector(".to").textContent = v.dropoff ? v.dropoff.label : "";
    const step = STEP_OF[v.state];
    const at = STEPS.indexOf(step);
    card.querySelectorAll(".steps li").forEach((li, i) => {
      li.classList.toggle("done", at >= 0 && i < at);
      li.classList.toggle("now", i === at);
      if (i === at) li.setAttribute("aria-current", "step"); else li.removeAttribute("aria-current");
    });
    card.querySelector(".steps").hidden = !step;
    const cancel = card.querySelector(".cancel");
    cancel.hidden = !(v.cancellable && CANCELLABLE.has(v.state));
    card.querySelector(".dismiss").hidden = !v.ended || !!KIOSK;
    const eta = card.querySelector(".eta");
    const text = etaText(entry);
    eta.hidden = !text;
    if (text) eta.textContent = text;
    drawCart(v);
  }
  for (const card of Array.from(list.children)) if (!seen.has(card.dataset.ride)) card.remove();
  for (const g of Array.from($("#carts-layer").children)) if (!seen.has(g.dataset.ride)) g.remove();
  $("#rides-title").textContent = rides.length > 1 ? "Your rides" : "Your ride";
}

function render() {
  const rides = visibleRides();
  const tracking = rides.length > 0;
  $("#rides").hidden = !tracking;
  $("#ask").hidden = tracking && !state.showForm;
  document.body.classList.toggle("tracking", !!$("#ask").hidden);
  $("#another").hidden = !tracking || state.showForm;
  renderRides();
  drawPins();
  autoFit();
  describeMap();
  updateAskButton();
  if (KIOSK) kioskCheck(rides);
}

let shownCount = 0;
function tick() {
  const shown = visibleRides();
  if (shown.length !== shownCount) { shownCount = shown.length; render(); }
  for (const entry of shown) {
    const card = document.querySelector(`#ride-list [data-ride="${CSS.escape(entry.view.ride_id)}"] .eta`);
    const text = etaText(entry);
    if (card) { card.hidden = !text; if (text) card.textContent = text; }
  }
}

// --- site state and live updates ----------------------------------------------------------------------------
function renderSite() {
  const pill = $("#site-status");
  const banner = $("#banner");
  let text, cls, msg = null;
  if (!state.serverOk) {
    text = "Offline"; cls = "pill-down";
    msg = "This page has lost its connection to its server. It reconnects by itself; your ride goes on.";
  } else if (state.site.up) {
    text = "Carts online"; cls = "pill-up";
  } else {
    text = state.site.state === "connecting" ? "Connecting…" : "Cart system unreachable"; cls = "pill-down";
    msg = state.site.message;
  }
  pill.textContent = text;
  pill.className = "pill " + cls;
  banner.hidden = !msg;
  banner.textContent = msg || "";
  document.body.dataset.site = state.serverOk ? state.site.state : "offline";
  updateAskButton();
}
function updateAskButton() {
  const ok = state.serverOk && state.site.up;
  const b = $("#ask-button");
  b.disabled = state.asking || !ok;
  b.title = ok ? "" : "You can call a cart again once the cart system is back.";
}

function connect() {
  if (state.events) state.events.close();
  const es = new EventSource("/api/events");
  state.events = es;
  es.addEventListener("open", () => { state.serverOk = true; renderSite(); });
  es.addEventListener("error", () => {
    if (es.readyState !== EventSource.OPEN) { state.serverOk = false; renderSite(); }
  });
  es.addEventListener("snapshot", (e) => {
    const data = JSON.parse(e.data);
    state.serverOk = true;
    state.site = data.site;
    const ids = new Set();
    for (const v of data.rides) { ids.add(v.ride_id); setRide(v); }
    for (const id of Array.from(state.rides.keys())) if (!ids.has(id)) state.rides.delete(id);
    state.showForm = visibleRides().length === 0;
    renderSite();
    render();
  });
  es.addEventListener("ride", (e) => { upsertRide(JSON.parse(e.data)); render(); });
  es.addEventListener("pose", (e) => {
    const p = JSON.parse(e.data);
    const entry = state.rides.get(p.ride_id);
    if (!entry) return;
    entry.view.pose = p;
    drawCart(entry.view);
    autoFit();
    describeMap();
  });
  es.addEventListener("site", (e) => { state.site = JSON.parse(e.data); renderSite(); });
}

// --- kiosk ------------------------------------------------------------------------------------------------------
function kioskCheck(rides) {
  // the rider has left the kiosk once the cart has them (or the ride ended): start over after a while
  // (not while someone else is filling in the form for the next ride)
  const gone = rides.length && rides.every(({view}) => view.ended || ["boarding", "to_dropoff"].includes(view.state))
    && !(state.showForm && state.choice.dropoff);
  const note = $("#kiosk-reset");
  if (!gone) {
    if (state.kioskTimer) { clearInterval(state.kioskTimer); state.kioskTimer = null; }
    note.hidden = true;
    return;
  }
  if (state.kioskTimer) return;
  let left = KIOSK_RESET_S;
  note.hidden = false;
  note.textContent = `Have a good round! This screen starts over in ${left} s.`;
  state.kioskTimer = setInterval(() => {
    left -= 1;
    note.textContent = `Have a good round! This screen starts over in ${Math.max(0, left)} s.`;
    if (left <= 0) kioskReset();
  }, 1000);
}

async function kioskReset() {
  if (state.kioskTimer) { clearInterval(state.kioskTimer); state.kioskTimer = null; }
  try { await api("POST", "/api/session/reset"); } catch (e) { /* the next stream starts a new session anyway */ }
  state.rides.clear();
  state.dismissed.clear();
  state.showForm = true;
  $("#kiosk-reset").hidden = true;
  kioskDefaults();
  showFormError(null);
  connect();
  fitAll();
  render();
}

function kioskDefaults() {
  $("#passengers").value = "1";
  choose("dropoff", null);
  const here = KIOSK ? state.byName.get(KIOSK) : null;
  if (here) {
    choose("pickup", {kind: "place", name: here.name, label: here.label});
    $("#pickup-hint").textContent = `You are here: this screen is at ${here.label}.`;
    setTapTarget("dropoff");
  } else if (KIOSK) {
    $("#pickup-hint").textContent = `This kiosk's place "${KIOSK}" is not on the course: choose the pickup.`;
  }
}

function pickupFromLink() {
  // a QR code on a tee sign opens the page with ?pickup=tee-7
  const name = params.get("pickup");
  const p = name && !KIOSK ? state.byName.get(name) : null;
  if (p) {
    choose("pickup", {kind: "place", name: p.name, label: p.label});
    setTapTarget("dropoff");
  }
}

// --- start --------------------------------------------------------------------------------------------------------
async function start() {
  if (KIOSK) {
    document.body.classList.add("kiosk");
    $("#locate").hidden = true;
    $("#quick").hidden = false;
  }
  setupCombo("pickup");
  setupCombo("dropoff");
  $("#ask").addEventListener("submit", ask);
  $("#locate").addEventListener("click", whereAmI);
  $("#another").addEventListener("click", () => { state.showForm = true; render(); $("#dropoff").focus(); });
  document.querySelectorAll("#tap-target button").forEach((b) =>
    b.addEventListener("click", () => setTapTarget(b.dataset.target)));
  $("#zoom-in").addEventListener("click", () => { state.follow = false; zoom(0.6); });
  $("#zoom-out").addEventListener("click", () => { state.follow = false; zoom(1 / 0.6); });
  $("#zoom-fit").addEventListener("click", fitAll);
  window.addEventListener("resize", () => { resizeMarkers(); autoFit(); });
  for (;;) {
    try { await loadCourse(); break; } catch (e) {
      state.serverOk = false;
      renderSite();
      await new Promise((r) => setTimeout(r, 2000));
    }
  }
  kioskDefaults();
  pickupFromLink();
  renderQuick();
  connect();
  setInterval(tick, 1000);
  render();
}

document.addEventListener("DOMContentLoaded", start);
