// PrefPI ranking page. State lives here and, as a draft, on the server (PUT /api/draft), so a
// reload keeps it. Every check that matters is repeated by the server on submit; this page only
// shows the server's verdict.
"use strict";

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

const S = {
  server: null,        // last GET /api/state
  token: null,         // which iteration/session the cards were built for
  mode: "pick",        // "pick": the preferred subset; "order": all rollouts best first
  picked: [],          // preferred episodes, most preferred first
  order: [],           // every episode, best first (order mode)
  marks: {},           // episode -> success as judged by the person
  showMetrics: false, hideFailed: false, speed: 1, paused: false,
  compare: [],         // up to two episodes
  submitted: false,
};

// ---- derived ------------------------------------------------------------------------------

function rollout(ep) { return S.server.rollouts.find(r => r.episode === ep); }
function episodes() { return S.server.rollouts.map(r => r.episode); }
function ok(ep) { return ep in S.marks ? S.marks[ep] : rollout(ep).success; }
function nSuccessful() { return episodes().filter(ok).length; }
function needed() { return S.server.top_m[nSuccessful()]; }  // the driver's count, served by the page

// ---- server -------------------------------------------------------------------------------

async function api(method, path, body) {
  const res = await fetch(path, {
    method, headers: body ? {"Content-Type": "application/json"} : {},
    body: body ? JSON.stringify(body) : undefined, cache: "no-store",
  });
  let data = {};
  try { data = await res.json(); } catch (e) { data = {error: `HTTP ${res.status}`}; }
  return {status: res.status, data};
}

let draftTimer = null;
let draftGen = 0;  // the latest change; an older save's answer must not mark the draft saved
function saveDraft() {
  if (!S.server || S.submitted) return;
  clearTimeout(draftTimer);
  const gen = ++draftGen;
  draftTimer = setTimeout(() => {
    api("PUT", "/api/draft", {
      iteration: S.server.iteration, token: S.server.token,
      draft: {mode: S.mode, picked: S.picked, order: S.order, marks: S.marks,
              showMetrics: S.showMetrics, hideFailed: S.hideFailed, speed: S.speed},
    }).then(r => {
      if (gen !== draftGen) return;  // a later change is on its way
      document.body.dataset.draftSaved = r.status === 200 ? "1" : "0";
      if (r.status !== 200) showMessage("error", `Your choices could not be saved: ${r.data.error || `HTTP ${r.status}`}`);
    }).catch(() => showMessage("error", "The driver is not reachable: your last choices are not saved yet."));
  }, 150);
  document.body.dataset.draftSaved = "0";
}

async function poll() {
  let r;
  try { r = await api("GET", "/api/state"); } catch (e) {
    $("#status").textContent = "the driver is not reachable (stopped?) — retrying…"; return;
  }
  const st = r.data;
  if (st.status === "idle") {
    S.server = null; S.token = null;
    $("#grid").replaceChildren();
    $("#title").textContent = "PrefPI ranking";
    $("#status").textContent = st.message || "waiting for rollouts";
    return;
  }
  if (st.token !== S.token) build(st); else update(st);
}

// ---- building the cards -------------------------------------------------------------------

function build(st) {
  S.server = st; S.token = st.token;
  S.compare = []; S.submitted = false; S.paused = false;
  const d = st.draft || {};
  const eps = new Set(st.rollouts.map(r => r.episode));
  const keep = list => (Array.isArray(list) ? list.map(Number).filter(e => eps.has(e)) : []);
  S.mode = d.mode === "order" ? "order" : "pick";
  S.picked = keep(d.picked);
  S.order = keep(d.order);
  S.marks = {};
  for (const [k, v] of Object.entries(d.marks || {})) if (eps.has(Number(k))) S.marks[Number(k)] = !!v;
  S.showMetrics = !!d.showMetrics; S.hideFailed = !!d.hideFailed; S.speed = Number(d.speed) || 1;
  completeOrder();
  $("#show-metrics").checked = S.showMetrics;
  $("#hide-failed").checked = S.hideFailed;
  $("#speed").value = String(S.speed);
  $("#message").textContent = ""; $("#message").className = "";
  const grid = $("#grid");
  onScreen.disconnect();
  grid.replaceChildren(...st.rollouts.map(makeCard));
  $("#compare").hidden = true;
  update(st);
  render();
}

function completeOrder() {
  const seen = new Set(S.order);
  for (const e of episodes()) if (!seen.has(e)) S.order.push(e);
}

function makeCard(r) {
  const card = $("#card-template").content.firstElementChild.cloneNode(true);
  card.dataset.episode = r.episode;
  $(".ep", card).textContent = `Episode ${r.episode}`;
  const table = $(".metrics", card);
  const names = Object.keys(r.metrics).sort();
  table.replaceChildren(...names.map(k => {
    const tr = document.createElement("tr");
    const v = r.metrics[k];
    tr.innerHTML = "<td></td><td></td>";
    tr.cells[0].textContent = k;
    tr.cells[1].textContent = Number.isFinite(v) ? Number(v.toPrecision(4)).toString() : String(v);
    return tr;
  }));
  if (r.failure_reason) table.insertAdjacentHTML("beforeend", `<tr><td>failure</td><td></td></tr>`),
    table.rows[table.rows.length - 1].cells[1].textContent = r.failure_reason;
  $(".pick-btn", card).onclick = () => togglePick(r.episode);
  $(".mark-btn", card).onclick = () => toggleMark(r.episode);
  $(".replay-btn", card).onclick = () => replay(card);
  $(".compare-btn", card).onclick = () => toggleCompare(r.episode);
  const input = $(".rank-input", card);
  input.max = String(S.server.rollouts.length);
  input.onchange = () => moveTo(r.episode, Number(input.value) - 1);
  const handle = $(".drag", card);
  handle.addEventListener("dragstart", ev => { ev.dataTransfer.setData("text/plain", String(r.episode)); });
  card.addEventListener("dragover", ev => { ev.preventDefault(); card.classList.add("dragover"); });
  card.addEventListener("dragleave", () => card.classList.remove("dragover"));
  card.addEventListener("drop", ev => {
    ev.preventDefault(); card.classList.remove("dragover");
    const ep = Number(ev.dataTransfer.getData("text/plain"));
    if (Number.isInteger(ep) && ep !== r.episode) moveTo(ep, S.order.indexOf(r.episode));
  });
  return card;
}

// Fifty rollouts x several cameras: only the videos on screen play (the rest pause until scrolled to).
const onScreen = new IntersectionObserver(entries => {
  for (const e of entries) {
    if (e.isIntersecting && !S.paused) e.target.play().catch(() => {}); else if (!e.isIntersecting) e.target.pause();
  }
});

function makeVideo(url) {
  const v = document.createElement("video");
  v.src = url; v.muted = true; v.loop = true; v.autoplay = !S.paused; v.playsInline = true;
  v.preload = "auto"; v.controls = true; v.playbackRate = S.speed;
  v.addEventListener("loadedmetadata", () => { v.playbackRate = S.speed; });
  return v;
}

const NO_VIDEO = "no video recorded (steer with --record_video=true to watch rollouts ranked by a scorer)";

function fillViews(container, r, {large = false} = {}) {
  const views = Object.keys(r.videos);
  const have = new Set($$("video", container).map(v => v.dataset.view));
  if (views.length === 0) {
    if (!$(".placeholder", container)) {
      const done = S.server.status !== "preparing";
      container.innerHTML = `<div class="view"><div class="placeholder">${done ? NO_VIDEO : "encoding…"}</div></div>`;
    } else if (S.server.status !== "preparing") {
      $(".placeholder", container).textContent = NO_VIDEO;
    }
    return;
  }
  if (views.every(v => have.has(v))) return;
  $$(".placeholder", container).forEach(p => p.parentElement.remove());
  for (const view of views) {
    if (have.has(view)) continue;
    const box = document.createElement("div");
    box.className = "view";
    const label = document.createElement("div");
    label.className = "label"; label.textContent = view;
    const v = makeVideo(r.videos[view]);
    v.dataset.view = view; v.dataset.episode = r.episode;
    if (large) v.autoplay = true; else onScreen.observe(v);
    box.append(v, label);
    container.append(box);
  }
}

// ---- updates from the server --------------------------------------------------------------

function update(st) {
  S.server = st;
  for (const r of st.rollouts) {
    const card = $(`#grid .card[data-episode="${r.episode}"]`);
    if (card) fillViews($(".views", card), r);
  }
  const p = st.progress;
  $("#progress").hidden = st.status !== "preparing";
  $("#progress-bar").style.width = `${p.total ? (100 * p.done / p.total) : 0}%`;
  $("#progress-text").textContent = `preparing videos ${p.done}/${p.total}`;
  $("#title").textContent = `Iteration ${st.iteration} — ${st.rollouts.length} rollouts`;
  if (st.status === "submitted" && !S.submitted) {
    S.submitted = true;
    showMessage("ok", `Iteration ${st.iteration} was submitted: preferred ${fmt(st.submitted.preferred)}. ` +
                      "The driver continues; the next iteration will show here when its rollouts are ready.");
  }
  let status = st.status === "preparing" ? "preparing videos…" : st.status === "submitted" ? "submitted ✓" : "ranking";
  if (st.video_error) status += ` — some videos failed: ${st.video_error}`;
  $("#status").textContent = status;
  render();
}

// ---- actions ------------------------------------------------------------------------------

function togglePick(ep) {
  const i = S.picked.indexOf(ep);
  if (i >= 0) S.picked.splice(i, 1);
  else if (!ok(ep)) return showMessage("error", `Episode ${ep} is marked failed: only successful rollouts can be ` +
                                                "preferred. Mark it succeeded first if it did succeed.");
  else S.picked.push(ep);
  clearMessageIfError(); changed();
}

function toggleMark(ep) {
  const r = rollout(ep);
  const now = !ok(ep);
  if (now === r.success) delete S.marks[ep]; else S.marks[ep] = now;
  if (!now) S.picked = S.picked.filter(e => e !== ep);
  changed();
}

function moveTo(ep, index) {
  const i = S.order.indexOf(ep);
  if (i < 0 || !Number.isInteger(index)) return;
  index = Math.max(0, Math.min(S.order.length - 1, index));
  S.order.splice(i, 1);
  S.order.splice(index, 0, ep);
  changed();
}

function movePicked(ep, delta) {
  const i = S.picked.indexOf(ep), j = i + delta;
  if (i < 0 || j < 0 || j >= S.picked.length) return;
  [S.picked[i], S.picked[j]] = [S.picked[j], S.picked[i]];
  changed();
}

function setMode(mode) {
  if (mode === "order" && S.mode !== "order") {  // carry the picks over as the top of the order
    S.order = [...S.picked, ...S.order.filter(e => !S.picked.includes(e))];
  }
  S.mode = mode; changed();
}

function replay(root) {
  for (const v of $$("video", root)) { v.currentTime = 0; v.playbackRate = S.speed; v.play().catch(() => {}); }
}

function toggleCompare(ep) {
  const i = S.compare.indexOf(ep);
  if (i >= 0) S.compare.splice(i, 1); else S.compare.push(ep);
  if (S.compare.length > 2) S.compare.shift();
  if (S.compare.length === 2) openCompare();
  render();
}

function openCompare() {
  const body = $("#compare-body");
  body.replaceChildren(...S.compare.map(ep => {
    const r = rollout(ep);
    const card = $("#card-template").content.firstElementChild.cloneNode(true);
    card.dataset.episode = ep;
    $(".ep", card).textContent = `Episode ${ep}`;
    $(".rank-label", card).remove(); $(".drag", card).remove(); $(".compare-btn", card).remove();
    $(".metrics", card).replaceWith($(`#grid .card[data-episode="${ep}"] .metrics`).cloneNode(true));
    $(".pick-btn", card).onclick = () => togglePick(ep);
    $(".mark-btn", card).onclick = () => toggleMark(ep);
    $(".replay-btn", card).onclick = () => replay(card);
    fillViews($(".views", card), r, {large: true});
    return card;
  }));
  $("#compare").hidden = false;
  replay(body);
  render();
}

function closeCompare() {
  $("#compare").hidden = true;
  $("#compare-body").replaceChildren();  // stops its videos
  S.compare = [];
  render();
}

async function submit() {
  if (!S.server) return;
  const body = {iteration: S.server.iteration, token: S.server.token, mode: S.mode, success_overrides: S.marks};
  if (S.mode === "pick") body.picked = S.picked; else body.order = S.order;
  $("#submit").disabled = true;
  let r;
  try { r = await api("POST", "/api/submit", body); } catch (e) {
    $("#submit").disabled = false;
    return showMessage("error", "Could not reach the driver to submit (is it still running?). Your choices are kept.");
  }
  if (r.status === 200 && r.data.ok) {
    S.submitted = true;
    showMessage("ok", `Saved. The driver prefers ${fmt(r.data.preferred)} and continues; ` +
                      "the next iteration will show here when its rollouts are ready.");
  } else {
    $("#submit").disabled = false;
    showMessage("error", `Not accepted: ${r.data.error || `HTTP ${r.status}`}`);
  }
  render();
}

// ---- rendering ----------------------------------------------------------------------------

function fmt(list) { return list && list.length ? list.map(e => `#${e}`).join(", ") : "none"; }
function showMessage(kind, text) { const m = $("#message"); m.className = kind; m.textContent = text; }
function clearMessageIfError() { if ($("#message").className === "error") showMessage("", ""); }
function changed() { render(); saveDraft(); }

function render() {
  if (!S.server) return;
  document.body.classList.toggle("order-mode", S.mode === "order");
  document.body.classList.toggle("show-metrics", S.showMetrics);
  document.body.classList.toggle("submitted", S.submitted);
  $("#mode-pick").classList.toggle("on", S.mode === "pick");
  $("#mode-order").classList.toggle("on", S.mode === "order");
  $("#submit").disabled = S.submitted;
  const need = needed(), n = nSuccessful(), tf = S.server.top_fraction;
  const count = $("#count");
  const rule = `ceil(${tf} × ${n} successful) = ${need}`;
  if (S.mode === "pick") {
    count.textContent = n === 0
      ? "No rollout is successful: the driver selects none. Mark successes by eye, or submit as is."
      : `Preferred ${S.picked.length} / ${need} — the driver uses ${rule}`;
    count.classList.toggle("done", S.picked.length === need);
  } else {
    count.textContent = `Ordering all ${S.order.length} — the driver uses the top ${need} successful of your order (${rule})`;
    count.classList.add("done");
  }
  count.dataset.needed = String(need);
  // tray: the picks, most preferred first, reorderable
  const tray = $("#tray");
  tray.replaceChildren(...S.picked.map((ep, i) => {
    const chip = document.createElement("span");
    chip.className = "chip"; chip.dataset.episode = ep;
    chip.innerHTML = `<b>${i + 1}.</b> #${ep}<button title="more preferred">↑</button><button title="less preferred">↓</button><button title="remove">✕</button>`;
    const [up, down, rm] = $$("button", chip);
    up.onclick = () => movePicked(ep, -1); down.onclick = () => movePicked(ep, 1); rm.onclick = () => togglePick(ep);
    return chip;
  }));
  const allEps = episodes();
  for (const card of $$(".card")) {
    const ep = Number(card.dataset.episode), r = rollout(ep);
    if (!r) continue;
    const inGrid = card.parentElement && card.parentElement.id === "grid";
    const pickIndex = S.picked.indexOf(ep), rankIndex = S.order.indexOf(ep);
    card.classList.toggle("picked", S.mode === "pick" ? pickIndex >= 0 : (ok(ep) && S.order.filter(ok).indexOf(ep) < need));
    card.classList.toggle("failed", !ok(ep));
    card.classList.toggle("comparing", S.compare.includes(ep) && inGrid);
    card.classList.toggle("hidden", inGrid && S.hideFailed && !ok(ep));
    if (inGrid) card.style.order = String(S.mode === "order" ? rankIndex : allEps.indexOf(ep));
    $(".rank-badge", card).textContent = S.mode === "pick" ? (pickIndex >= 0 ? `★${pickIndex + 1}` : "") : `${rankIndex + 1}.`;
    const input = $(".rank-input", card);
    if (input && document.activeElement !== input) input.value = String(rankIndex + 1);
    const verdict = $(".verdict", card);
    const marked = ep in S.marks;
    verdict.className = "verdict " + (ok(ep) ? "ok" : (r.detected === null && !marked ? "unknown" : "bad")) + (marked ? " marked" : "");
    verdict.textContent = ok(ep) ? "success" : (r.detected === null && !marked ? "no detector" : "failed");
    $(".mark-btn", card).textContent = ok(ep) ? "✗ mark failed" : "✓ mark succeeded";
    $(".pick-btn", card).textContent = pickIndex >= 0 ? "★ preferred" : "☆ prefer";
    const cmp = $(".compare-btn", card);
    if (cmp) cmp.textContent = S.compare.includes(ep) ? "⇆ comparing…" : "⇆ compare";
  }
}

// ---- wiring -------------------------------------------------------------------------------

$("#mode-pick").onclick = () => setMode("pick");
$("#mode-order").onclick = () => setMode("order");
$("#submit").onclick = submit;
$("#show-metrics").onchange = e => { S.showMetrics = e.target.checked; changed(); };
$("#hide-failed").onchange = e => { S.hideFailed = e.target.checked; changed(); };
$("#speed").onchange = e => {
  S.speed = Number(e.target.value) || 1;
  for (const v of $$("video")) v.playbackRate = S.speed;
  changed();
};
$("#replay-all").onclick = () => { S.paused = false; $("#pause-all").textContent = "❚❚ pause all"; replay(document); };
$("#pause-all").onclick = () => {
  S.paused = !S.paused;
  for (const v of $$("video")) S.paused ? v.pause() : v.play().catch(() => {});
  $("#pause-all").textContent = S.paused ? "▶ play all" : "❚❚ pause all";
};
$("#compare-close").onclick = closeCompare;
$("#compare-replay").onclick = () => replay($("#compare-body"));
document.addEventListener("keydown", e => { if (e.key === "Escape" && !$("#compare").hidden) closeCompare(); });

poll();
setInterval(poll, 1500);
