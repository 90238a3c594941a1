// BiliVLA operator console: one WebSocket to the console service (status JSON, JPEG frames, acks),
// commands back over it (estop falls back to HTTP while it reconnects). Plain ES module, no build.
//
// Honesty rules of this page:
//  * the overlay drawn on a frame is the step decided on that very frame (same seq), never a newer one;
//  * no data from the service for LINK_TIMEOUT_MS, or the service reporting the edge lost, shows
//    EDGE LOST and disables motion commands; E-STOP is never disabled;
//  * a command is "sent" when the service acknowledged it and "done" only when the edge's state shows it.
import { drawFocus, drawFrame, stepOverlay } from "./overlay.js";

const LINK_TIMEOUT_MS = 1000;
const CONFIRM_TIMEOUT_MS = 1500;
const NOTICE_MS = 15_000;
const MOVING = new Set(["autonomous", "fallback"]);
const EXPECT = { enable: "autonomous", pause: "paused", resume: "autonomous", reset: "idle", estop: "estop" };

const $ = (id) => document.getElementById(id);
const canvas = $("video");
const ctx = canvas.getContext("2d");
const decisionCtx = $("decision").getContext("2d");
const spark = $("sparkline").getContext("2d");

// Read by the browser tests and the estop benchmark (tests/console, bench/console_estop.py).
const diag = (window.__bilivla = {
  frames: 0, liveFrames: 0, lastFrameId: null, lastFrameSeq: null, focusRadiusPx: null,
  estops: [], status: null, acks: [], notices: [], wsOpen: false,
  wsOpens: 0, wsCloses: [], messages: 0, // the link's history, for a test's failure message
  edgeOk: () => edgeOk(), // what the page believes (its link to the service included)
});

let ws = null;
let backoffMs = 250;
let lastMessageAt = -Infinity;
let status = null;
let nextId = 1;
let frame = null; // the live view: the newest frame of either kind { id, seq, image, refs }
let stepFrame = null; // the newest frame a model step was decided on (seq set)
let decoding = false;
const queued = { live: null, step: null };
let lastEstopAt = -Infinity;
// E-STOP feedback: "ready", "sent" (waiting for the edge's state), "unconfirmed" (not seen within 1 s:
// stays until the edge shows ESTOP, because an operator must never believe a stop that did not happen).
let estopFeedback = "ready";

// ------------------------------------------------------------------------------------------ link
function connect() {
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`;
  const socket = new WebSocket(url);
  socket.binaryType = "arraybuffer";
  socket.onopen = () => {
    ws = socket;
    diag.wsOpen = true;
    diag.wsOpens += 1;
    backoffMs = 250;
  };
  socket.onmessage = (ev) => {
    lastMessageAt = performance.now();
    diag.messages += 1;
    if (typeof ev.data === "string") onText(JSON.parse(ev.data));
    else onFrame(ev.data);
  };
  socket.onclose = (ev) => {
    if (ws === socket) ws = null;
    diag.wsOpen = false;
    diag.wsCloses.push({ code: ev.code, reason: ev.reason, t_ms: Math.round(performance.now()) });
    if (diag.wsCloses.length > 20) diag.wsCloses.shift();
    if (ev.code === 1008 && ev.reason === "log in first") {
      // The session is gone (expired, or the token was changed): the login page, not a silent console.
      notice("LOGGED OUT: log in again (E-STOP here is not delivered meanwhile: use the hardware emergency stop)", true);
      location.reload();
      return;
    }
    render();
    setTimeout(connect, backoffMs);
    backoffMs = Math.min(1000, backoffMs * 2);
  };
}

function linkOk() {
  return ws !== null && performance.now() - lastMessageAt < LINK_TIMEOUT_MS;
}

function edgeOk() {
  return linkOk() && status !== null && !status.edge.lost;
}

function onText(msg) {
  if (msg.type === "status") {
    status = msg;
    diag.status = msg;
    settleExpectations();
    render();
  } else if (msg.type === "ack") {
    diag.acks.push(msg);
    if (!msg.ok) notice(`NOT SENT: ${msg.error}`, true);
  }
}

function onFrame(buffer) {
  const view = new DataView(buffer);
  const headerLength = view.getUint32(0);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, headerLength)));
  const jpeg = new Blob([new Uint8Array(buffer, 4 + headerLength)], { type: "image/jpeg" });
  // A step's frame (seq set) is kept for its decision's overlay; every frame is the live view.
  queued[header.seq === null ? "live" : "step"] = { id: header.frame, seq: header.seq, jpeg };
  if (!decoding) decodeNext();
}

async function decodeNext() {
  // Only the newest frame of each kind is decoded: a slow page skips frames, it never lags behind.
  decoding = true;
  while (queued.step || queued.live) {
    const kind = queued.step ? "step" : "live";
    const { id, seq, jpeg } = queued[kind];
    queued[kind] = null;
    try {
      const image = await createImageBitmap(jpeg);
      const decoded = { id, seq, image, refs: 1 };
      if (kind === "step") {
        release(stepFrame);
        stepFrame = decoded;
        decoded.refs += 1;
        diag.lastFrameSeq = seq;
      } else {
        diag.liveFrames += 1;
      }
      if (!frame || id >= frame.id) {
        release(frame);
        frame = decoded;
      } else {
        release(decoded);
      }
      diag.frames += 1;
      diag.lastFrameId = Math.max(diag.lastFrameId ?? 0, id);
      drawView();
    } catch (err) {
      notice(`a frame could not be decoded: ${err}`, true);
    }
  }
  decoding = false;
}

function release(decoded) {
  // One bitmap may be both the live view and the step's frame: closed when neither holds it.
  if (decoded && --decoded.refs === 0) decoded.image.close();
}

// ------------------------------------------------------------------------------------------ commands
function send(command) {
  const id = nextId++;
  const what = command.control || `stage ${command.stage}`;
  const stopping = command.control === "estop" || command.control === "pause";
  const open = ws !== null && ws.readyState === WebSocket.OPEN;
  if (!open && !stopping) {
    notice(`${what} not sent: no link to the console service`, true);
    return;
  }
  if (open) ws.send(JSON.stringify({ type: "command", id, ...command }));
  if (stopping && !linkOk()) {
    // Stopping must not depend on a WebSocket that is closed or silent: plain HTTP to the same service
    // as well (a second estop or pause is harmless on the edge).
    fetch(`/api/control/${command.control}`, { method: "POST", headers: { "X-Bilivla-Console": "1" } })
      .then((r) => { if (!r.ok) throw new Error(`HTTP ${r.status}`); })
      .catch((err) => notice(`${what.toUpperCase()} NOT DELIVERED (${err.message}): use the cart's hardware emergency stop`, true));
  }
  expect(command);
}

const expectations = new Set(); // commands sent and not yet seen done on the edge

function expect(command) {
  // The edge may refuse (e.g. enable without a stage); EdgeState does not say why, so say what we saw.
  const wanted = command.control ? EXPECT[command.control] : command.stage;
  const field = command.control ? "mode" : "stage";
  const what = command.control || `stage ${command.stage}`;
  const pending = { field, wanted };
  expectations.add(pending);
  settleExpectations();
  setTimeout(() => {
    if (!expectations.delete(pending)) return; // seen done in time
    const state = status && status.state;
    if (!edgeOk()) notice(`${what}: no confirmation, the page has lost the edge`, true);
    else notice(`${what} sent, but the edge shows ${field} ${state ? state[field] : "unknown"}: it may have refused it (see the edge's log)`, true);
  }, CONFIRM_TIMEOUT_MS);
}

function settleExpectations() {
  const state = edgeOk() && status.state;
  if (!state) return;
  for (const pending of expectations) if (state[pending.field] === pending.wanted) expectations.delete(pending);
}

function estop(ev, via) {
  // Every press sends (a repeated estop repeats the quick stop on the edge: harmless).
  const now = performance.now();
  lastEstopAt = now;
  diag.estops.push({ t_ms: performance.timeOrigin + (ev && ev.timeStamp ? ev.timeStamp : now), via });
  estopFeedback = "sent";
  send({ control: "estop" });
  renderEstop();
}

function renderEstop() {
  const confirmed = edgeOk() && status.state && status.state.mode === "estop";
  if (confirmed) estopFeedback = "ready";
  else if (estopFeedback === "sent" && performance.now() - lastEstopAt > 1000) estopFeedback = "unconfirmed";
  const button = $("estop");
  button.disabled = false;
  button.classList.toggle("sent", estopFeedback !== "ready");
  $("estop-sub").textContent = confirmed ? "ACTIVE on the edge"
    : estopFeedback === "sent" ? "sent: waiting for the edge"
    : estopFeedback === "unconfirmed" ? "NOT CONFIRMED: use the hardware stop"
    : "Space / Esc";
}

let noticeTimer = null;

function notice(text, important = false) {
  // Stamped with the time, and gone after NOTICE_MS, so an old warning is never read as a new one.
  diag.notices.push({ t_ms: Date.now(), text });
  const el = $("notice");
  el.textContent = `${new Date().toLocaleTimeString()} ${text}`;
  el.style.color = important ? "#ff8a8a" : "";
  clearTimeout(noticeTimer);
  noticeTimer = setTimeout(() => { el.textContent = ""; }, NOTICE_MS);
}

// ------------------------------------------------------------------------------------------ wiring
function wire() {
  const stop = $("estop");
  // The E-STOP is a form for the page without this script (index.html); here each press is sent below.
  $("estop-form").addEventListener("submit", (ev) => ev.preventDefault());
  // A pointer press acts on pointerdown (like a mushroom button, no wait for the release); the click
  // that follows it is the same press. A click without pointerdown (Enter on the focused button) acts.
  let pointerPressAt = -Infinity;
  stop.addEventListener("pointerdown", (ev) => { pointerPressAt = performance.now(); estop(ev, "pointer"); });
  stop.addEventListener("click", (ev) => {
    if (performance.now() - pointerPressAt < 1000) { pointerPressAt = -Infinity; return; }
    estop(ev, "click");
  });
  window.addEventListener("keydown", (ev) => {
    if (ev.key === " " || ev.key === "Escape") {
      ev.preventDefault();
      ev.stopPropagation();
      if (!ev.repeat) estop(ev, "key");
      if (ev.key === "Escape") $("confirm").classList.add("hidden");
    }
  }, true);
  // Space must never also activate the focused button (say, Enable) when it is released.
  window.addEventListener("keyup", (ev) => { if (ev.key === " ") { ev.preventDefault(); ev.stopPropagation(); } }, true);

  for (const btn of document.querySelectorAll("[data-stage]")) {
    btn.addEventListener("click", () => send({ stage: btn.dataset.stage }));
  }
  for (const btn of document.querySelectorAll("[data-control]")) {
    btn.addEventListener("click", () => send({ control: btn.dataset.control }));
  }
  $("btn-reset").addEventListener("click", () => {
    const state = status && status.state;
    $("confirm-text").textContent =
      `The cart is in ${state ? state.mode.toUpperCase() : "an unknown mode"}` +
      (state && state.fault ? `: ${state.fault}` : "") +
      ". Reset returns it to IDLE; the drives stay held and autonomy needs a new Enable.";
    $("confirm").classList.remove("hidden");
    render();
  });
  $("confirm-yes").addEventListener("click", () => {
    $("confirm").classList.add("hidden");
    send({ control: "reset" });
  });
  $("confirm-no").addEventListener("click", () => $("confirm").classList.add("hidden"));
}

// ------------------------------------------------------------------------------------------ rendering
function render() {
  const link = linkOk();
  const lost = !edgeOk();
  const state = status && status.state;
  const mode = state ? state.mode : null;

  $("cart-id").textContent = status ? status.cart_id : "…";
  const pill = $("link");
  pill.textContent = !link ? "CONSOLE LINK LOST" : lost ? "EDGE LOST" : "EDGE OK";
  pill.className = `pill ${lost ? "pill-bad" : "pill-ok"}`;
  $("lost").classList.toggle("hidden", !lost);
  $("lost-reason").textContent = !link
    ? "No data from the console service: the service or the network to it is down. Everything shown is old."
    : status ? status.edge.reason : "";

  const modeEl = $("mode");
  modeEl.textContent = mode ? `MODE ${mode.toUpperCase()}${lost ? " (last known)" : ""}` : "MODE —";
  modeEl.className = `mode mode-${lost || !mode ? "unknown" : mode}`;
  $("stage").textContent = state && state.stage_label ? `stage: ${state.stage_label}` : "stage: none";
  for (const btn of document.querySelectorAll("[data-stage]")) {
    btn.classList.toggle("active", !!state && state.stage === btn.dataset.stage);
    btn.disabled = lost;
  }
  $("btn-enable").disabled = lost || mode !== "idle" || !(state && state.stage);
  $("btn-resume").disabled = lost || mode !== "paused";
  $("btn-reset").disabled = lost || !(mode === "fault" || mode === "estop");
  $("confirm-yes").disabled = $("btn-reset").disabled;
  // Pause only ever stops: it stays available whenever the page cannot tell the mode.
  $("btn-pause").disabled = !lost && !MOVING.has(mode);
  renderEstop();

  const fault = $("fault");
  fault.classList.toggle("hidden", !(state && state.fault));
  fault.textContent = state && state.fault ? `fault: ${state.fault}` : "";

  const model = state && state.model;
  $("model").textContent = model ? `${model.name} ${model.version} (${model.digest.slice(0, 12) || "no digest"})` : "— (no decision yet)";
  $("server-alive").textContent = state ? (state.server_alive ? "yes" : "NO") : "—";
  $("servers").textContent = status && status.servers.length ? status.servers.join(", ") : "none";

  if (status) {
    renderLatency(status.latency);
    renderFallbacks(status, state);
    renderJoints(status.limits, state);
  }
  drawView();
}

function reasonText(reason) {
  return reason.replaceAll("_", " ");
}

function drawView() {
  const view = $("view");
  const step = status && status.step;
  // The overlay of a step is drawn only on the frame that step was decided on.
  const onFrame = frame && frame.seq !== null && step && step.seq === frame.seq ? step : null;
  drawFrame(ctx, frame ? frame.image : null, onFrame ? stepOverlay(onFrame) : null);
  const radius = status ? status.focus_radius_px : null;
  if (frame && radius) {
    drawFocus(ctx, radius, frame.image.width);
    diag.focusRadiusPx = radius;
  }
  const decided = stepFrame && step && step.seq === stepFrame.seq ? step : null;
  drawFrame(decisionCtx, stepFrame ? stepFrame.image : null, decided ? stepOverlay(decided) : null);
  $("decision-info").textContent = stepFrame
    ? `step #${stepFrame.seq} on frame #${stepFrame.id}${decided ? (decided.decision ? "" : " · no valid decision") : " · decision pending"}`
    : "no model step yet";

  const age = status && status.frame ? status.frame.age_s : null;
  $("frame-info").textContent = frame
    ? `frame #${frame.id}${age !== null ? ` · ${age.toFixed(1)} s old` : ""}${onFrame ? ` · step #${onFrame.seq}${onFrame.decision ? "" : " · no valid decision on this frame"}` : " · live"}`
    : "no frame yet (waiting for the edge's camera preview)";
  const stale = frame && age !== null && age > 1.0;
  view.classList.toggle("is-stale", !!stale);
  $("stale").classList.toggle("hidden", !stale);
  $("stale").textContent = stale ? `LAST FRAME · ${age.toFixed(1)} s old · no live frame from the edge` : "";

  // The supervisor overrode the model on this frame, or has done something since (wall contact, fault).
  const last = status && status.last_command;
  let override = onFrame && onFrame.reason ? onFrame : null;
  if (last && last.reason && stepFrame && last.seq >= stepFrame.seq) override = last;
  const banner = $("override");
  banner.classList.toggle("hidden", !override);
  view.classList.toggle("overridden", !!override);
  if (override) {
    const asked = override.requested_action ? ` · model asked ${override.requested_action}` : " · no valid model decision";
    banner.textContent = `SUPERVISOR OVERRIDE: ${reasonText(override.reason)} → executed ${override.executed_action || "hold"}${asked}`;
  }

  $("step-line").textContent = step
    ? `step #${step.seq}: ${step.decision ? `${step.decision.target} ${step.decision.action}` : "no valid decision"}` +
      ` → executed ${step.executed_action || "hold"}${step.reason ? ` (${reasonText(step.reason)})` : ""}` +
      `${step.clamped ? " · clamped" : ""}${step.latency_ms !== null ? ` · ${step.latency_ms.toFixed(1)} ms` : ""}`
    : "no decision yet";
  $("command-line").textContent = last
    ? `last command #${last.seq}: ${last.executed_action || "hold"}${last.reason ? ` (${reasonText(last.reason)})` : ""} in ${last.mode}` +
      (status.last_command_age_s !== null ? ` · ${status.last_command_age_s.toFixed(1)} s ago` : "")
    : "";
}

function renderLatency(lat) {
  const { width: w, height: h } = spark.canvas;
  spark.clearRect(0, 0, w, h);
  const samples = lat.samples_ms;
  const top = Math.max(lat.deadline_ms ? lat.deadline_ms * 1.1 : 0, ...samples, 1);
  if (lat.deadline_ms) {
    const y = h - (lat.deadline_ms / top) * (h - 2);
    spark.strokeStyle = "rgb(230,40,40)";
    spark.setLineDash([4, 3]);
    spark.beginPath(); spark.moveTo(0, y); spark.lineTo(w, y); spark.stroke();
    spark.setLineDash([]);
  }
  if (samples.length > 1) {
    spark.strokeStyle = "#4aa3ff";
    spark.lineWidth = 1.5;
    spark.beginPath();
    samples.forEach((v, i) => {
      const x = (i / (samples.length - 1)) * (w - 1);
      const y = h - 1 - (v / top) * (h - 2);
      if (i === 0) spark.moveTo(x, y); else spark.lineTo(x, y);
    });
    spark.stroke();
  }
  const fmt = (v) => (v === null ? "—" : `${v.toFixed(1)} ms`);
  $("latency").textContent = `p50 ${fmt(lat.p50_ms)} · p99 ${fmt(lat.p99_ms)} · ${lat.n} steps` +
    (lat.deadline_ms ? ` · deadline ${lat.deadline_ms.toFixed(0)} ms` : "");
}

function renderFallbacks(snap, state) {
  const rows = Object.entries(snap.fallbacks).sort((a, b) => b[1] - a[1]);
  const body = $("fallbacks").tBodies[0];
  body.replaceChildren(...(rows.length ? rows : [["none seen", ""]]).map(([reason, n]) => {
    const tr = document.createElement("tr");
    const a = document.createElement("td"); a.textContent = reasonText(reason);
    const b = document.createElement("td"); b.className = "n"; b.textContent = String(n);
    tr.append(a, b);
    return tr;
  }));
  $("fallback-note").textContent = `seen by this console in the last ${Math.round(snap.watching_s)} s` +
    (state && state.last_fallback ? ` · edge's last: ${reasonText(state.last_fallback)} (${state.fallback_steps} steps)` : "");
}

const JOINTS = [["theta_x", "bend X"], ["theta_y", "bend Y"], ["theta_z", "insertion"]];

function renderJoints(limits, state) {
  const box = $("joints");
  if (!box.childElementCount) {
    for (const [key, label] of JOINTS) {
      const row = document.createElement("div");
      row.className = "joint";
      row.id = `joint-${key}`;
      row.innerHTML = `<div class="joint-head"><span>${label}</span><span class="val"></span></div>` +
        `<div class="bar"><div class="zero"></div><div class="set"></div><div class="act"></div></div>`;
      box.append(row);
    }
  }
  for (const [key] of JOINTS) {
    const [lo, hi] = limits[key];
    const row = $(`joint-${key}`);
    const pos = (v) => `${Math.min(100, Math.max(0, ((v - lo) / (hi - lo)) * 100))}%`;
    row.querySelector(".zero").style.left = pos(0);
    if (!state) { row.querySelector(".val").textContent = "—"; continue; }
    // state.actual is null when a drive's position report is not fresh: unknown, never drawn as 0.
    const set = state.setpoint[key], act = state.actual ? state.actual[key] : null;
    const known = act === null ? [set] : [set, act];
    row.querySelector(".set").style.left = pos(set);
    row.querySelector(".act").style.display = act === null ? "none" : "";
    if (act !== null) row.querySelector(".act").style.left = pos(act);
    const actual = act === null ? "actual UNKNOWN" : `actual ${act.toFixed(2)} rad`;
    row.querySelector(".val").textContent = `set ${set.toFixed(2)} · ${actual}  [${lo.toFixed(1)}, ${hi.toFixed(1)}]`;
    row.classList.toggle("unknown", act === null);
    const margin = limits.max_step_rad; // one more command could reach the limit
    const worst = Math.max(lo - Math.min(...known), Math.max(...known) - hi);
    row.classList.toggle("over", worst > 0);
    row.classList.toggle("near", worst <= 0 && (Math.min(...known) - lo < margin || hi - Math.max(...known) < margin));
  }
  $("limits-source").textContent =
    `blue: set-point, white: actual, yellow: within one step (${limits.max_step_rad} rad) of a limit · limits: ${limits.source || "?"}`;
}

wire();
// Back from the no-script E-STOP form (POST /api/estop → /?estop=sent): that press counts as sent, so the
// button says "waiting for the edge" until the edge shows ESTOP, or NOT CONFIRMED after a second.
if (new URLSearchParams(location.search).get("estop") === "sent") {
  lastEstopAt = performance.now();
  estopFeedback = "sent";
  diag.estops.push({ t_ms: Date.now(), via: "form" });
  history.replaceState(null, "", "/");
  renderEstop();
}
connect();
setInterval(render, 200); // the link timeout must show even when nothing arrives
render();
