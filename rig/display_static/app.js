// The live force page: a websocket feed (see rig/display.py) drawn on a <canvas>. No libraries.
"use strict";

const COLORS = { m: "#4fc3f7", e: "#ffb74d", p: "#ce93d8" };
const LIMIT_COLORS = { force_limit_n: "#ef5350", estimate_limit_n: "#ffa726",
                       predict_limit_n: "#ab47bc" };
const LIMIT_NAMES = { force_limit_n: "force limit", estimate_limit_n: "estimate limit",
                      predict_limit_n: "predict limit" };
const MAX_POINTS = 50000;

const state = { m: [], e: [], p: [], next: { m: 0, e: 0, p: 0 }, now: 0, recvAt: 0, windowS: 10, status: null,
                samples: 0, updates: 0, frames: 0, images: 0 };
const $ = (id) => document.getElementById(id);

function append(key, points, first) {
  // `first` is the running index of points[0]: skip samples already held (snapshot/update overlap).
  const series = state[key];
  let added = 0;
  for (let i = 0; i < points.length; i++) {
    if (first + i >= state.next[key]) {
      series.push(points[i]);
      added++;
    }
  }
  state.next[key] = Math.max(state.next[key], first + points.length);
  if (series.length > MAX_POINTS) series.splice(0, series.length - MAX_POINTS);
  return added;
}

function trim(series, tMin) {
  let i = 0;
  while (i < series.length && series[i][0] < tMin) i++;
  if (i) series.splice(0, i);
}

function fmt(v, digits = 3) {
  return v === null || v === undefined ? "-" : Number(v).toFixed(digits);
}

function onMessage(msg) {
  if (msg.type === "image") { drawImages(msg); return; }
  if (msg.type === "snapshot") {
    state.m = []; state.e = []; state.p = [];
    state.next = { m: msg.m0, e: msg.e0, p: msg.p0 };
  }
  state.samples += append("m", msg.m || [], msg.m0 || 0);
  append("e", msg.e || [], msg.e0 || 0);
  append("p", msg.p || [], msg.p0 || 0);
  state.now = msg.now;
  state.recvAt = performance.now();
  state.windowS = msg.window_s || state.windowS;
  state.status = msg;
  state.updates++;
  const tMin = state.now - state.windowS - 1;
  trim(state.m, tMin); trim(state.e, tMin); trim(state.p, tMin);
  showStatus(msg);
  draw();
}

function showStatus(s) {
  const latch = s.latch || {};
  const banner = $("banner");
  $("clear").hidden = !(latch.stopped && control);
  if (latch.stopped) {
    banner.hidden = false;
    $("banner-cause").textContent = latch.cause;
    document.body.dataset.latch = "stopped";
    $("latch").textContent = "latch: STOPPED";
  } else {
    banner.hidden = true;
    $("banner-cause").textContent = "";
    document.body.dataset.latch = "clear";
    $("latch").textContent = "latch: clear";
  }
  $("last-measured").textContent = fmt(s.last.measured);
  $("last-estimated").textContent = fmt(s.last.estimated);
  $("last-predicted").textContent = fmt(s.last.predicted);
  $("limit-force").textContent = fmt(s.limits.force_limit_n, 2);
  $("limit-estimate").textContent = fmt(s.limits.estimate_limit_n, 2);
  $("limit-predict").textContent = fmt(s.limits.predict_limit_n, 2);
  const h = s.health;
  const rates = Object.entries(h.rate_hz).map(([k, v]) => `${k} ${v.toFixed(1)} Hz`);
  $("health-rates").textContent = rates.length ? rates.join(", ") : "no messages yet";
  const gaps = Object.entries(h.gaps).map(([k, v]) => `${k} ${v}`);
  $("health-gaps").textContent = (gaps.length ? gaps.join(", ") : "none") +
    `; malformed ${h.malformed}`;
  const lat = h.latency_ms;
  $("health-latency").textContent = lat
    ? `last ${fmt(lat.last, 1)} ms, p50 ${fmt(lat.p50, 1)} ms, p99 ${fmt(lat.p99, 1)} ms; ` +
      `skipped ${h.skipped}`
    : "no estimates yet";
  $("health-model").textContent = h.model ? `${h.model}, f = ${h.horizon}, frame ${h.frame_index}` : "-";
  $("sample-count").textContent = String(state.samples);
  $("update-count").textContent = String(state.updates);
  $("client-drops").textContent = String(h.client_drops);
  // the newest image's age now (it grows when the images stop coming)
  if (h.image && h.image.age_s !== null) $("image-age").textContent = `${Math.round(h.image.age_s * 1000)} ms`;
  const ev = $("events");
  ev.replaceChildren(...(s.events || []).slice().reverse().map((e) => {
    const li = document.createElement("li");
    li.textContent = `${e.t.toFixed(2)} s  ${e.kind}  ${e.detail}`;
    return li;
  }));
}

function draw() {
  const canvas = $("plot");
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(100, canvas.clientWidth), h = Math.max(100, canvas.clientHeight);
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const pad = { l: 52, r: 16, t: 14, b: 30 };
  const pw = w - pad.l - pad.r, ph = h - pad.t - pad.b;
  // the server's clock, advanced locally between updates so the plot scrolls smoothly
  const now = state.now + (performance.now() - state.recvAt) / 1000;
  const t0 = now - state.windowS;
  const limits = state.status ? state.status.limits : {};
  let top = 0.5;
  for (const s of [state.m, state.e, state.p]) for (const p of s) if (p[0] >= t0) top = Math.max(top, p[1] * 1.1);
  for (const v of Object.values(limits)) if (v !== null) top = Math.max(top, v * 1.2);
  const x = (t) => pad.l + ((t - t0) / state.windowS) * pw;
  const y = (v) => pad.t + ph - (v / top) * ph;

  ctx.strokeStyle = "#2a313c"; ctx.fillStyle = "#8a93a3"; ctx.lineWidth = 1;
  ctx.font = "12px system-ui, sans-serif";
  const step = niceStep(top / 5);
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (let v = 0; v <= top + 1e-9; v += step) {
    ctx.beginPath(); ctx.moveTo(pad.l, y(v)); ctx.lineTo(pad.l + pw, y(v)); ctx.stroke();
    ctx.fillText(v.toFixed(step < 0.1 ? 2 : 1), pad.l - 6, y(v));
  }
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (let s = 0; s <= state.windowS; s += niceStep(state.windowS / 5)) {
    const xs = pad.l + pw - (s / state.windowS) * pw;
    ctx.beginPath(); ctx.moveTo(xs, pad.t); ctx.lineTo(xs, pad.t + ph); ctx.stroke();
    ctx.fillText(s === 0 ? "now" : `-${s} s`, xs, pad.t + ph + 6);
  }
  ctx.save();
  ctx.translate(12, pad.t + ph / 2); ctx.rotate(-Math.PI / 2);
  ctx.fillText("force (N)", 0, 0);
  ctx.restore();

  ctx.save();
  ctx.beginPath(); ctx.rect(pad.l, pad.t, pw, ph); ctx.clip();
  let labelX = pad.l + 6;  // labels side by side: limits are often close together
  for (const [k, v] of Object.entries(limits)) {
    if (v === null) continue;
    ctx.strokeStyle = LIMIT_COLORS[k]; ctx.setLineDash([8, 5]); ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(pad.l, y(v)); ctx.lineTo(pad.l + pw, y(v)); ctx.stroke();
    ctx.setLineDash([]); ctx.fillStyle = LIMIT_COLORS[k]; ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    const label = `${LIMIT_NAMES[k]} ${v.toFixed(2)} N`;
    ctx.fillText(label, labelX, y(v) - 2);
    labelX += ctx.measureText(label).width + 18;
  }
  for (const [key, dash] of [["m", []], ["e", []], ["p", [4, 3]]]) {
    const s = state[key];
    ctx.strokeStyle = COLORS[key]; ctx.lineWidth = 2; ctx.setLineDash(dash);
    ctx.beginPath();
    let started = false;
    for (const p of s) {
      if (p[0] < t0 - 1) continue;
      if (!started) { ctx.moveTo(x(p[0]), y(p[1])); started = true; } else ctx.lineTo(x(p[0]), y(p[1]));
    }
    ctx.stroke();
  }
  ctx.restore();
  ctx.setLineDash([]);
  let lx = pad.l + pw - 330;
  ctx.textBaseline = "top"; ctx.textAlign = "left";
  for (const [key, name] of [["m", "measured"], ["e", "estimated"], ["p", "predicted"]]) {
    ctx.fillStyle = COLORS[key]; ctx.fillRect(lx, pad.t + 4, 14, 4);
    ctx.fillStyle = "#e6e9ef"; ctx.fillText(name, lx + 18, pad.t);
    lx += 110;
  }
  state.frames++;
  $("plot-frames").textContent = String(state.frames);
}

function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (raw <= m * p) return m * p;
  return 10 * p;
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { $("conn").textContent = "live"; document.body.dataset.connection = "open"; };
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  ws.onclose = () => {
    $("conn").textContent = "disconnected: retrying";
    document.body.dataset.connection = "closed";
    setTimeout(connect, 1000);
  };
}

// --- the OCT images (rig/images.py): B-scan rows are x, columns depth; depth map rows x, cols y
function bytesOf(b64) {
  const text = atob(b64);
  const out = new Uint8Array(text.length);
  for (let i = 0; i < text.length; i++) out[i] = text.charCodeAt(i);
  return out;
}

function drawImages(msg) {
  const b = msg.bscan, bs = bytesOf(b.b64);
  const bc = $("bscan");
  if (bc.width !== b.rows || bc.height !== b.cols) { bc.width = b.rows; bc.height = b.cols; }
  const bctx = bc.getContext("2d");
  const img = bctx.createImageData(b.rows, b.cols);
  for (let x = 0; x < b.rows; x++) {
    for (let z = 0; z < b.cols; z++) {
      const v = bs[x * b.cols + z], i = (z * b.rows + x) * 4;
      img.data[i] = img.data[i + 1] = img.data[i + 2] = v; img.data[i + 3] = 255;
    }
  }
  bctx.putImageData(img, 0, 0);
  const d = msg.depth, ds = bytesOf(d.b64);
  const dc = $("depthmap"), dctx = dc.getContext("2d");
  const cw = dc.width / d.rows, ch = dc.height / d.cols;
  for (let x = 0; x < d.rows; x++) {
    for (let y = 0; y < d.cols; y++) {
      const v = 255 - ds[x * d.cols + y];  // deeper is darker
      dctx.fillStyle = `rgb(${v},${Math.round(v * 0.85)},${Math.round(v * 0.6)})`;
      dctx.fillRect(x * cw, y * ch, Math.ceil(cw), Math.ceil(ch));
    }
  }
  dctx.strokeStyle = "#4fc3f7"; dctx.lineWidth = 2;  // the row the B-scan shows
  dctx.beginPath(); dctx.moveTo(0, (msg.needle_y + 0.5) * ch); dctx.lineTo(dc.width, (msg.needle_y + 0.5) * ch);
  dctx.stroke();
  state.images++;
  $("needle-y").textContent = String(msg.needle_y);
  $("image-frame").textContent = String(msg.frame_index);
  $("image-age").textContent = `${Math.round(msg.age_s * 1000)} ms`;
  $("image-dip").textContent = fmt(msg.dip_samples, 1);
  $("image-count").textContent = String(state.images);
}

// --- STOP and clear: the session's control endpoint (rig/control.py), named in the URL's #fragment
const control = (() => {
  const p = new URLSearchParams(location.hash.slice(1));
  const port = p.get("control"), token = p.get("token");
  if (!port || !/^[0-9]{1,5}$/.test(port) || !token) return null;
  return { base: `${location.protocol}//127.0.0.1:${port}`, token };
})();

async function post(path, body) {
  const r = await fetch(control.base + path, {
    method: "POST", mode: "cors", cache: "no-store",
    headers: { "Content-Type": "application/json", "X-Rig-Token": control.token },
    body: JSON.stringify(body || {}),
  });
  let data = {};
  try { data = await r.json(); } catch (e) { /* no JSON body */ }
  return { ok: r.ok, status: r.status, data };
}

function say(text, outcome) {
  $("control-state").textContent = text;
  document.body.dataset.stop = outcome;
}

async function sendStop() {
  say("STOP: sending", "sending");
  try {
    const r = await post("/stop");
    if (r.ok) say(r.data.latched ? "STOP sent: the latch is set (operator)" :
                  `STOP sent: the latch was already set (${r.data.cause})`, "sent");
    else say(`STOP refused (${r.status}): ${r.data.error || "no reason given"}`, "failed");
  } catch (e) {
    say(`STOP not delivered: ${e}. Use the hexapod's own stop.`, "failed");
  }
}

async function askClear() {
  try {
    const s = await post("/status");
    if (!s.ok) return say(`clear refused (${s.status}): ${s.data.error || ""}`, "failed");
    if (!s.data.stopped) return say("the latch is not set", "sent");
    if (!s.data.clear_allowed) {
      return say("the session is not asking to clear this stop: answer at its terminal", "failed");
    }
    const what = s.data.detail ? `${s.data.cause}: ${s.data.detail}` : s.data.cause;
    if (!window.confirm(`Clear the stop "${what}"?\n\nThe latch is released and the tip backs out.`)) {
      return say("clear cancelled: the latch stays set", "sent");
    }
    const r = await post("/clear", { t_ns: s.data.t_ns, cause: s.data.cause });
    if (r.ok) say(`clear sent: ${r.data.cause} (the session clears and retracts)`, "cleared");
    else say(`clear refused (${r.status}): ${r.data.error || ""}`, "failed");
  } catch (e) {
    say(`clear not delivered: ${e}`, "failed");
  }
}

if (control) {
  $("stop").disabled = false;
  say("STOP ready", "ready");
}
$("stop").addEventListener("click", sendStop);
$("clear").addEventListener("click", askClear);
window.addEventListener("resize", draw);
connect();
