// vsfl view: the pages of the researcher's workbench. Plain JavaScript, no framework, nothing
// loaded from the network: the data comes from the JSON API of `vsfl view` (vsfl/view/app.py),
// charts are inline SVG drawn here, pictures are PNGs drawn by the server.
"use strict";

const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
  "#bcbd22", "#17becf"];
const SVGNS = "http://www.w3.org/2000/svg";
let pageTimers = [];  // intervals of the page shown; cleared on navigation

// ------------------------------------------------------------------------------ helpers
function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "text") el.textContent = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

function s(tag, attrs, ...children) {
  const el = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined) continue;
    if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else el.setAttribute(k, v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

async function api(path) {
  const response = await fetch(path);
  const data = await response.json();
  if (!response.ok) throw new Error(data.error || `HTTP ${response.status}`);
  return data;
}

function pct(v, digits = 1) { return v === null || v === undefined ? "n/a" : `${(100 * v).toFixed(digits)}%`; }
function num(v, digits = 3) {
  if (v === null || v === undefined) return "n/a";
  if (Number.isInteger(v)) return v.toLocaleString("en");
  return Math.abs(v) >= 1000 ? Math.round(v).toLocaleString("en") : Number(v.toPrecision(digits)).toString();
}
function main() { return document.getElementById("main"); }
function fill(el, ...children) {  // replaceChildren, leaving out null, undefined and false
  el.replaceChildren(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
  return el;
}
function setPage(title, crumbs, ...content) {
  document.title = `${title} · vsfl view`;
  const c = document.getElementById("crumbs");
  c.replaceChildren(...crumbs.flatMap(([text, href]) => [" / ", href ? h("a", { href }, text) : text]));
  fill(main(), ...content);
}
function showError(err) { fill(main(), h("p", { class: "error", id: "page-error" }, String(err.message || err))); }
function every(ms, fn) { const t = setInterval(fn, ms); pageTimers.push(t); return t; }

// ------------------------------------------------------------------------------ charts
function niceTicks(lo, hi, count = 5) {
  if (!(hi > lo)) { hi = lo + 1; }
  const raw = (hi - lo) / count, mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((v) => v >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

function tickLabel(t, ticks) {  // as many decimals as the tick step needs
  const step = ticks.length > 1 ? Math.abs(ticks[1] - ticks[0]) : 1;
  if (Math.abs(t) >= 1000) return Math.round(t).toLocaleString("en");
  return t.toFixed(Math.max(0, Math.min(8, -Math.floor(Math.log10(step) + 1e-9))));
}

// series: [{label, colour, points: [[x, y]], dashed}]; options: title, xLabel, yMin, yMax, width, height, percent
function lineChart(series, options = {}) {
  const W = options.width || 460, H = options.height || 260, L = 58, R = 12, T = 26, B = 40;
  const pts = series.flatMap((se) => se.points).filter((p) => p[1] !== null && p[0] !== null);
  const svgEl = s("svg", { class: "chart", width: W, height: H + 18 * Math.ceil(series.length / 3), viewBox: null });
  svgEl.append(s("text", { x: L, y: 16, "font-weight": "600" }, options.title || ""));
  if (!pts.length) {
    svgEl.append(s("text", { x: L, y: H / 2 }, "no data"));
    return svgEl;
  }
  let x0 = Math.min(...pts.map((p) => p[0])), x1 = Math.max(...pts.map((p) => p[0]));
  let y0 = options.yMin ?? Math.min(...pts.map((p) => p[1])), y1 = options.yMax ?? Math.max(...pts.map((p) => p[1]));
  if (x1 === x0) x1 = x0 + 1;
  if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
  const X = (x) => L + (x - x0) / (x1 - x0) * (W - L - R), Y = (y) => T + (1 - (y - y0) / (y1 - y0)) * (H - T - B);
  const axis = s("g", { class: "axis" });
  const yTicks = niceTicks(y0, y1), xTicks = niceTicks(x0, x1);
  for (const t of yTicks) {
    axis.append(s("line", { class: "grid", x1: L, x2: W - R, y1: Y(t), y2: Y(t) }));
    axis.append(s("text", { x: L - 4, y: Y(t) + 4, "text-anchor": "end" }, options.percent ? pct(t, 0) : tickLabel(t, yTicks)));
  }
  for (const t of xTicks) {
    axis.append(s("line", { x1: X(t), x2: X(t), y1: H - B, y2: H - B + 4 }));
    axis.append(s("text", { x: X(t), y: H - B + 16, "text-anchor": "middle" }, tickLabel(t, xTicks)));
  }
  axis.append(s("path", { d: `M${L},${T}V${H - B}H${W - R}`, fill: "none" }));
  axis.append(s("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle" }, options.xLabel || ""));
  svgEl.append(axis);
  series.forEach((se, i) => {
    const colour = se.colour || COLOURS[i % COLOURS.length];
    const good = se.points.filter((p) => p[1] !== null && p[0] !== null);
    if (good.length === 1) {
      svgEl.append(s("circle", { cx: X(good[0][0]), cy: Y(good[0][1]), r: 3, fill: colour }));
    } else if (good.length) {
      const d = good.map((p, k) => `${k ? "L" : "M"}${X(p[0]).toFixed(1)},${Y(p[1]).toFixed(1)}`).join("");
      svgEl.append(s("path", { d, fill: "none", stroke: colour, "stroke-width": se.dashed ? 1.2 : 1.8,
        "stroke-dasharray": se.dashed ? "5 4" : null }, s("title", {}, se.label)));
    }
    const lx = L + (i % 3) * ((W - L) / 3), ly = H + 4 + 18 * Math.floor(i / 3);
    svgEl.append(s("rect", { x: lx, y: ly, width: 12, height: 3, fill: colour }));
    svgEl.append(s("text", { x: lx + 16, y: ly + 5 }, se.label.length > 26 ? se.label.slice(0, 25) + "…" : se.label));
  });
  return svgEl;
}

function heatColour(v) {
  if (v === null || v === undefined) return "#d8d8d8";
  const t = Math.max(0, Math.min(1, v));  // white -> dark green
  const r = Math.round(255 - t * (255 - 0)), g = Math.round(255 - t * (255 - 100)), b = Math.round(255 - t * (255 - 40));
  return `rgb(${r},${g},${b})`;
}

// ------------------------------------------------------------------------------ home
async function homePage() {
  const items = await api("/api/items");
  const collections = h("table", { id: "collections" },
    h("tr", {}, h("th", {}, "pool / suite"), h("th", {}, "kind"), h("th", { class: "num" }, "levels"),
      h("th", {}, "generator · model · variant"), h("th", {}, "file")),
    items.collections.map((c) => h("tr", {},
      h("td", {}, h("a", { href: `#/collection/${c.id}` }, c.name)), h("td", {}, c.kind),
      h("td", { class: "num" }, c.levels),
      h("td", {}, [c.meta.generator, c.meta.model, c.meta.variant].filter(Boolean).join(" · ") || "—"),
      h("td", { class: "muted" }, c.path || ""))));
  const runs = items.runs.length ? h("table", { id: "runs" },
    h("tr", {}, h("th", {}, "run"), h("th", {}, "kind"), h("th", {}, "method"), h("th", {}, "preset"),
      h("th", { class: "num" }, "seeds"), h("th", { class: "num" }, "steps"), h("th", { class: "num" }, "evaluations"),
      h("th", {}, "last zero-shot success")),
    items.runs.map((r) => h("tr", {},
      h("td", {}, h("a", { href: `#/run/${r.id}` }, r.name)), h("td", {}, r.kind), h("td", {}, r.method || "—"),
      h("td", {}, r.preset || ""), h("td", { class: "num" }, (r.seeds || []).length),
      h("td", { class: "num" }, num(r.steps)), h("td", { class: "num" }, r.evaluations),
      h("td", {}, Object.entries(r.final_success).map(([k, v]) => `${k} ${pct(v)}`).join(", "))))) :
    h("p", { class: "muted" }, "no run given (vsfl view RUN_FOLDER ...)");
  const sweeps = items.sweeps.length ? h("ul", { id: "sweeps" }, items.sweeps.map((w) =>
    h("li", {}, h("a", { href: `#/sweep/${w.id}` }, w.name), ` — ${w.runs.length} runs`))) : null;
  setPage("home", [], h("h1", {}, "vsfl view"),
    h("h2", {}, "Pools and suites"), collections, h("h2", {}, "Runs"), runs,
    sweeps && h("h2", {}, "Sweeps"), sweeps);
}

// ------------------------------------------------------------------------------ a pool or suite
function tileFor(cid, row, extra) {
  const stats = [`random ${pct(row.random_success)}`, `solvable ${row.solvable || "n/a"}`,
    `VLM ${row.vlm_score ?? "n/a"}`].join(" · ");
  const source = [row.generator, row.model, row.variant].filter((v) => v !== null && v !== undefined).join(" · ");
  return h("a", { class: "tile", href: `#/level/${cid}/${row.index}`, "data-index": row.index, title: row.name },
    h("img", { loading: "lazy", width: 160, height: 160, alt: row.name,
      src: `/api/collection/${cid}/level/${row.index}/picture.png?size=160` }),
    h("div", { class: "caption" }, row.name), h("div", { class: "stats" }, stats),
    extra ? h("div", { class: "stats" }, extra) : null,
    h("div", { class: "src" }, source || `${row.blocks} blocks, ${row.eliminable} eliminable`));
}

const SORTS = {
  index: (r) => r.index, name: (r) => r.name, random: (r) => r.random_success, vlm: (r) => r.vlm_score,
  blocks: (r) => r.blocks, eliminable: (r) => r.eliminable,
};

async function collectionPage(cid, tab) {
  const data = await api(`/api/collection/${cid}`);
  const rows = data.rows;
  const crumbs = [[data.name, null]];
  const tabs = h("div", { class: "tabs" },
    h("a", { href: `#/collection/${cid}`, class: tab === "log" ? "" : "active" }, "Gallery"),
    data.has_log ? h("a", { href: `#/collection/${cid}/log`, class: tab === "log" ? "active" : "", id: "log-tab" },
      "Attempt log") : null);
  const meta = Object.entries(data.meta || {}).filter(([, v]) => v !== null && v !== undefined)
    .map(([k, v]) => `${k}: ${v}`).join(" · ");
  const header = [h("h1", {}, `${data.name} `, h("span", { class: "muted" }, `(${data.kind}, ${data.levels} levels)`)),
    h("p", { class: "muted" }, data.path || ""), meta ? h("p", {}, meta) : null,
    h("p", { id: "summary" },
      `random-policy success: mean ${pct(data.random_success_mean)} over ${data.random_success_known} measured levels · `,
      `solvable: ${data.solvable_yes} yes of ${data.solvable_known} known · `,
      `VLM score: mean ${num(data.vlm_score_mean)} over ${data.vlm_score_known} scored`),
    data.random_success_known < data.levels ? h("p", { class: "note" },
      "levels without a random-policy figure: none was found for them (`vsfl headroom` for suites; ",
      "`vsfl ground POOL --out DIR` then `vsfl view POOL --ground DIR` for pools)") : null,
    data.vlm_score_known < data.levels && data.kind === "pool" ? h("p", { class: "note" },
      "levels without a VLM score: `vsfl score POOL` writes NAME.scores.jsonl beside the pool") : null,
    data.notes.map((n) => h("p", { class: "note" }, n))];
  if (tab === "log") {
    setPage(`${data.name} log`, crumbs, ...header, tabs, h("p", { class: "muted" }, "loading the attempt log…"));
    return logView(cid, data, header, tabs, crumbs);
  }
  const generators = [...new Set(rows.map((r) => r.generator).filter(Boolean))];
  const q = h("input", { type: "search", id: "filter-text", placeholder: "name, hash, description…" });
  const solvable = h("select", { id: "filter-solvable" }, ["any", "yes", "no", "unknown", "n/a"].map((v) => h("option", { value: v }, v)));
  const rmin = h("input", { type: "number", id: "filter-random-min", min: 0, max: 100, step: 1, placeholder: "0" });
  const rmax = h("input", { type: "number", id: "filter-random-max", min: 0, max: 100, step: 1, placeholder: "100" });
  const vmin = h("input", { type: "number", id: "filter-vlm-min", min: 0, max: 100, step: 1, placeholder: "—" });
  const gen = h("select", { id: "filter-generator" }, h("option", { value: "" }, "any"), generators.map((g) => h("option", { value: g }, g)));
  const sort = h("select", { id: "sort" }, Object.keys(SORTS).map((k) => h("option", { value: k }, k)));
  const order = h("select", { id: "order" }, h("option", { value: "asc" }, "ascending"), h("option", { value: "desc" }, "descending"));
  const count = h("span", { id: "shown-count" });
  const gallery = h("div", { id: "gallery" });
  function apply() {
    const text = q.value.trim().toLowerCase();
    const lo = rmin.value === "" ? null : Number(rmin.value) / 100, hi = rmax.value === "" ? null : Number(rmax.value) / 100;
    const vm = vmin.value === "" ? null : Number(vmin.value);
    let shown = rows.filter((r) => {
      if (text && ![r.name, r.hash, r.description, r.think, r.generator, r.variant].some((f) => f && String(f).toLowerCase().includes(text))) return false;
      const sv = solvable.value;
      if (sv !== "any" && (sv === "n/a" ? r.solvable !== null : r.solvable !== sv)) return false;
      if (lo !== null && !(r.random_success !== null && r.random_success >= lo)) return false;
      if (hi !== null && !(r.random_success !== null && r.random_success <= hi)) return false;
      if (vm !== null && !(r.vlm_score !== null && r.vlm_score >= vm)) return false;
      if (gen.value && r.generator !== gen.value) return false;
      return true;
    });
    const key = SORTS[sort.value], sign = order.value === "desc" ? -1 : 1;
    shown = shown.slice().sort((a, b) => {
      const ka = key(a), kb = key(b);
      if (ka === kb) return a.index - b.index;
      if (ka === null || ka === undefined) return 1;
      if (kb === null || kb === undefined) return -1;
      return (ka < kb ? -1 : 1) * sign;
    });
    gallery.replaceChildren(...shown.map((r) => tileFor(cid, r)));
    count.textContent = `${shown.length} of ${rows.length} levels shown`;
  }
  for (const el of [q, solvable, rmin, rmax, vmin, gen, sort, order]) el.addEventListener("input", apply);
  const controls = h("div", { class: "controls" },
    h("label", {}, "filter ", q), h("label", {}, "solvable ", solvable),
    h("label", {}, "random success % ", rmin, "–", rmax), h("label", {}, "VLM score ≥ ", vmin),
    generators.length > 1 ? h("label", {}, "generator ", gen) : null,
    h("label", {}, "sort by ", sort), order, count);
  setPage(data.name, crumbs, ...header, tabs, controls, gallery);
  apply();
}

async function logView(cid, data, header, tabs, crumbs) {
  const log = await api(`/api/collection/${cid}/log`);
  const status = h("select", { id: "log-status" }, h("option", { value: "" }, "any"),
    Object.keys(log.by_status).map((k) => h("option", { value: k }, k)));
  const reason = h("select", { id: "log-reason" }, h("option", { value: "" }, "any"),
    Object.keys(log.by_reason).map((k) => h("option", { value: k }, k)));
  const text = h("input", { type: "search", id: "log-text", placeholder: "detail…" });
  const count = h("span", { id: "log-count" });
  const table = h("table", { id: "log-table" });
  const head = h("tr", {}, ["attempt", "status", "reason", "detail", "seed", "tokens in/out", "latency s", "created"].map((c) => h("th", {}, c)));
  function apply() {
    const t = text.value.trim().toLowerCase();
    const shown = log.rows.filter((r) => (!status.value || r.status === status.value) &&
      (!reason.value || String(r.reason) === reason.value) &&
      (!t || String(r.detail || "").toLowerCase().includes(t)));
    table.replaceChildren(head, ...shown.slice(0, 2000).map((r) => h("tr", { class: r.status },
      h("td", { class: "num" }, r.attempt), h("td", {}, r.status), h("td", {}, r.reason || ""),
      h("td", {}, r.detail || ""), h("td", { class: "num" }, r.seed ?? ""),
      h("td", { class: "num" }, `${r.prompt_tokens ?? ""}/${r.completion_tokens ?? ""}`),
      h("td", { class: "num" }, r.latency_s ?? ""), h("td", { class: "muted" }, r.created_at || ""))));
    count.textContent = `${shown.length} of ${log.attempts} attempts` + (shown.length > 2000 ? " (first 2000 listed)" : "");
  }
  for (const el of [status, reason, text]) el.addEventListener("input", apply);
  const chips = h("p", { id: "log-counts" },
    Object.entries(log.by_status).map(([k, v]) => h("span", { class: `chip ${k}` }, `${k}: ${v}`)),
    Object.entries(log.by_reason).map(([k, v]) => h("span", { class: "chip rejected" }, `${k}: ${v}`)));
  setPage(`${data.name} log`, crumbs, ...header, tabs, h("p", { class: "muted" }, log.log), chips,
    h("div", { class: "controls" }, h("label", {}, "status ", status), h("label", {}, "reason ", reason),
      h("label", {}, "detail ", text), count), table);
  apply();
}

// ------------------------------------------------------------------------------ a level
async function levelPage(cid, index) {
  const data = await api(`/api/collection/${cid}/level/${index}`);
  const c = data.collection, row = data.row;
  const picture = `/api/collection/${cid}/level/${index}/picture.png?size=300`;
  const img = h("img", { id: "replay-frame", src: picture, "data-frame": "-1", width: 300, height: 300, alt: row.name });
  const slider = h("input", { type: "range", id: "replay-slider", min: 0, max: 0, value: 0, disabled: true });
  const playButton = h("button", { id: "replay-play", disabled: true }, "pause");
  const label = h("span", { id: "replay-label", class: "muted" }, "the level as it starts");
  const timeline = h("div", { id: "timeline" });
  const status = h("p", { id: "replay-status", class: "muted" }, "choose a plan or a policy and press play");
  const outcome = h("div", { id: "replay-outcome" });
  const gif = h("a", { id: "gif-link", style: "display:none" }, "download the GIF");
  let replay = null, frame = 0, playing = false, hold = 0, images = [];

  function preload() {  // the frames in order, three requests at a time (the server draws them)
    const id = replay.id, count = replay.frames;
    images = new Array(count);
    let next = 0;
    const one = () => {
      if (next >= count || replay.id !== id) return;
      const k = next++, im = new Image();
      im.onload = () => { images[k] = im; one(); };
      im.onerror = one;
      im.src = `/api/replay/${id}/frame/${k}.png`;
    };
    for (let i = 0; i < 3; i++) one();
  }
  function show(k) {
    frame = k;
    img.src = images[k] ? images[k].src : `/api/replay/${replay.id}/frame/${k}.png`;
    img.dataset.frame = String(k);
    slider.value = k;
    label.textContent = `frame ${k + 1} / ${replay.frames} · t = ${replay.times[k].toFixed(2)} s`;
    const cursor = document.getElementById("timeline-cursor");
    if (cursor) cursor.setAttribute("x", String(timelineX(replay.times[k])));
  }
  function tick() {
    if (!replay || !playing) return;
    if (frame >= replay.frames - 1) {
      if (++hold < replay.fps) return;  // hold the last frame for a second, then loop
      hold = 0;
      show(0);
      return;
    }
    if (images[frame + 1]) show(frame + 1);  // else wait until the server has drawn it
  }
  const TW = 300, TL = 8;
  function timelineX(t) { return TL + (t / 15) * (TW - 2 * TL); }
  function drawTimeline() {
    const svgEl = s("svg", { width: TW, height: 46, id: "timeline-svg" });
    svgEl.append(s("rect", { x: TL, y: 18, width: TW - 2 * TL, height: 8, fill: "#eee", stroke: "#ccc" }));
    svgEl.append(s("rect", { x: TL, y: 18, width: timelineX(replay.time_s) - TL, height: 8, fill: replay.solved ? "#bfe3c0" : "#f3c9c9" }));
    for (const t of [0, 3, 6, 9, 12, 15]) svgEl.append(s("text", { x: timelineX(t), y: 40, "text-anchor": "middle" }, `${t}s`));
    for (const click of replay.clicks) {
      const x = timelineX(click.time_s);
      const mark = s("g", { class: "click-mark", style: "cursor:pointer", onclick: () => { playing = false; playButton.textContent = "play"; show(click.shown_frame); } },
        s("line", { x1: x, x2: x, y1: 10, y2: 30, stroke: click.block === null ? "#999" : "#d62728", "stroke-width": 2 }),
        s("text", { x, y: 9, "text-anchor": "middle" }, click.block === null ? "·" : `b${click.block}`),
        s("title", {}, `click at ${click.time_s.toFixed(2)} s` + (click.block === null ? ", removed nothing" : `, removed block ${click.block}`) +
          (click.action ? ` (action ${click.action})` : "")));
      svgEl.append(mark);
    }
    svgEl.append(s("rect", { id: "timeline-cursor", x: TL, y: 14, width: 2, height: 16, fill: "#1f5fbf" }));
    timeline.replaceChildren(svgEl);
  }
  async function play(query) {
    status.textContent = "simulating…";
    status.className = "muted";
    try {
      replay = await api(`/api/replay?collection=${cid}&level=${index}&${query}`);
    } catch (err) {
      status.textContent = String(err.message || err);
      status.className = "error";
      return;
    }
    slider.max = replay.frames - 1;
    slider.disabled = false;
    playButton.disabled = false;
    playButton.textContent = "pause";
    preload();
    drawTimeline();
    const what = replay.mode === "plan" ? `plan ${JSON.stringify(replay.plan)}` :
      `${replay.run_name} checkpoint ${replay.iteration}, lane ${replay.lane} (${Object.entries(replay.lane_label).map(([k, v]) => `${k} ${v}`).join(", ")}), ` +
      `${replay.greedy ? "greedy" : `stochastic, seed ${replay.seed}`}`;
    status.textContent = `${what}: ${replay.solved ? `solved at ${replay.time_s.toFixed(2)} s` : "not solved in 15 s"} (pymunk reference)`;
    status.className = replay.solved ? "ok" : "";
    fill(outcome,
      replay.note ? h("p", { class: "note" }, replay.note) : null,
      replay.actions ? h("p", { class: "muted" }, `actions per 0.4 s decision: ${replay.actions.join(" ")}`) : null,
      h("p", { class: "muted" }, `${replay.clicks.length} click(s): ` + (replay.clicks.map((k) =>
        `${k.time_s.toFixed(2)} s → ${k.block === null ? "nothing" : `block ${k.block}`}`).join(", ") || "none")));
    gif.href = `/api/replay/${replay.id}/replay.gif`;
    gif.setAttribute("download", `${row.name}-replay.gif`);
    gif.style.display = "";
    frame = 0; hold = 0; playing = true;
    show(0);
  }
  slider.addEventListener("input", () => { if (replay) { playing = false; playButton.textContent = "play"; show(Number(slider.value)); } });
  playButton.addEventListener("click", () => { playing = !playing; playButton.textContent = playing ? "pause" : "play"; });
  every(Math.round(1000 / 15), tick);

  // plan controls
  const planText = h("textarea", { id: "plan-text", rows: 2 }, JSON.stringify(data.plans[0].plan));
  const planSelect = h("select", { id: "plan-select", oninput: () => { planText.value = JSON.stringify(data.plans[planSelect.value].plan); } },
    data.plans.map((p, i) => h("option", { value: i }, p.label)));
  const planButton = h("button", { id: "play-plan", onclick: () => play(`plan=${encodeURIComponent(planText.value)}`) }, "play plan");
  // policy controls
  let policyBox = h("p", { class: "muted" }, "no run with a checkpoint given: `vsfl view RUN_FOLDER ...` to replay a policy");
  if (data.policies.length) {
    const runSel = h("select", { id: "policy-run" }, data.policies.map((p, i) => h("option", { value: i }, `${p.name} (${p.method || "?"})`)));
    const ckSel = h("select", { id: "policy-checkpoint" });
    const lane = h("input", { type: "number", id: "policy-lane", min: 0, value: 0 });
    const mode = h("select", { id: "policy-mode" }, h("option", { value: "0" }, "stochastic"), h("option", { value: "1" }, "greedy"));
    const seed = h("input", { type: "number", id: "policy-seed", min: 0, value: 0 });
    const fill = () => {
      const p = data.policies[runSel.value];
      ckSel.replaceChildren(...p.checkpoints.slice().reverse().map((k) => h("option", { value: k }, `iteration ${k}`)));
      if (p.lanes) lane.max = p.lanes - 1; else lane.removeAttribute("max");  // fine-tuning: seeds x levels
    };
    runSel.addEventListener("input", fill);
    fill();
    const button = h("button", { id: "play-policy", onclick: () => {
      const p = data.policies[runSel.value];
      play(`run=${p.run}&checkpoint=${ckSel.value}&lane=${lane.value}&greedy=${mode.value}&seed=${seed.value}`);
    } }, "play policy");
    policyBox = h("div", { class: "controls" }, h("label", {}, "run ", runSel), h("label", {}, "checkpoint ", ckSel),
      h("label", {}, "lane (seed) ", lane), h("label", {}, "actions ", mode), h("label", {}, "seed ", seed), button,
      h("span", { class: "muted" }, data.batched_backend
        ? "the first episode on the training env, its actions replayed on pymunk (the first play compiles: seconds)"
        : `the first episode on the pymunk reference, as the evaluation plays this level (the batched simulator cannot run it: ${data.batched_refusal})`));
  }
  const info = h("table", { id: "level-info" }, Object.entries(row)
    .filter(([k]) => !["plan", "suite_plan", "example_hashes", "example_success"].includes(k))
    .map(([k, v]) => h("tr", {}, h("th", {}, k), h("td", {}, v === null || v === undefined ? "n/a" :
      (k === "random_success" ? pct(v) : typeof v === "object" ? JSON.stringify(v) : String(v))))));
  const nav = h("p", {},
    index > 0 ? h("a", { href: `#/level/${cid}/${index - 1}`, id: "prev-level" }, "← previous") : null, " ",
    index + 1 < c.levels ? h("a", { href: `#/level/${cid}/${index + 1}`, id: "next-level" }, "next →") : null);
  setPage(row.name, [[c.name, `#/collection/${cid}`], [row.name, null]],
    h("h1", {}, row.name, h("span", { class: "muted" }, ` (level ${index} of ${c.name})`)), nav, onlineNote(data.online),
    h("div", { class: "layout" },
      h("div", { class: "panel", id: "player" }, img, h("div", { class: "bar" }, playButton, slider), label, timeline, status, outcome, gif),
      h("div", { style: "flex:1; min-width:380px" },
        h("h2", {}, "Replay a click plan"), h("div", { class: "controls" }, h("label", {}, "known plans ", planSelect),
          h("span", { class: "muted" }, "[[time_s, block_index], ...]; block indices count every block (eligible: " +
            `${data.eliminable_blocks.join(", ") || "none"})`)), planText, planButton,
        h("h2", {}, "Replay a policy"), policyBox,
        h("h2", {}, "What is known of this level"), info,
        h("h2", {}, "Level JSON"), h("pre", { id: "level-json" }, JSON.stringify(data.level, null, 1)))));
}

// where a level added online came from: the run, its pool index, and the examples that prompted it
function onlineNote(online) {
  if (!online) return null;
  const examples = online.examples.map((e, k) => [k ? ", " : "",
    e.collection !== undefined ? h("a", { href: `#/level/${e.collection}/${e.index}`, class: "online-example" }, e.name) :
      h("span", { class: "muted" }, `level ${e.hash}`), ` (success ${pct(e.success, 0)})`]);
  return h("p", { class: "note", id: "level-online" },
    "Added online to the pool of run ", h("a", { href: `#/run/${online.run}` }, online.run_name),
    ` as pool level ${online.pool_index}, after iteration ${online.added_after_iteration ?? "?"}; ` +
    `prompted by the examples of policy iteration ${online.examples_iteration ?? "?"}`,
    examples.length ? [": ", ...examples.flat()] : "", ".");
}

// ------------------------------------------------------------------------------ a run
const DEFAULT_METRICS = ["curriculum/train_success_rate", "curriculum/train_mean_return", "losses/total",
  "losses/entropy", "curriculum/buffer_mean_score", "curriculum/vsfl_buffer_mean_success",
  "curriculum/sfl_candidates_mean_learnability"];

async function runPage(rid) {
  const run = await api(`/api/run/${rid}`);
  const crumbs = [[run.name, null]];
  const facts = h("table", { id: "run-facts" },
    [["path", run.path], ["kind", run.kind], ["method", run.method], ["preset", run.preset],
      ["seeds", JSON.stringify(run.seeds)], ["steps per seed", num(run.steps)], ["checkpoints", run.checkpoints.join(", ") || "none"],
      ["evaluations", run.evaluations], ["pool", run.pool ? `${run.pool.path} (${run.pool.size} levels)` : null],
      ["curriculum", run.curriculum ? JSON.stringify(run.curriculum) : null]]
      .filter(([, v]) => v !== null && v !== undefined).map(([k, v]) => h("tr", {}, h("th", {}, k), h("td", {}, String(v)))));
  const notes = (run.collections.notes || []).map((n) => h("p", { class: "note" }, n));
  if (run.collections.online) notes.push(h("p", { id: "online-levels" }, "online re-grounding: ",
    h("a", { href: `#/collection/${run.collections.online}` }, "the levels added to the pool while training")));
  const curves = h("div", { class: "charts", id: "training-curves" });
  const chosen = DEFAULT_METRICS.filter((m) => run.metrics.includes(m)).slice(0, 4);
  if (!chosen.length && run.metrics.length) chosen.push(run.metrics[0]);
  const metricSel = h("select", { id: "metric-select" }, h("option", { value: "" }, "add a chart…"), run.metrics.map((m) => h("option", { value: m }, m)));
  async function addCurve(name) {
    const data = await api(`/api/run/${rid}/metric?name=${encodeURIComponent(name)}`);
    curves.append(lineChart(data.series.map((se) => ({ label: se.lane, points: se.points })), { title: name, xLabel: "training agent-steps per lane" }));
  }
  metricSel.addEventListener("input", () => { if (metricSel.value) { addCurve(metricSel.value); metricSel.value = ""; } });
  const zeroShot = h("div", { class: "charts", id: "zero-shot" });
  const heat = h("div", { id: "heatmap-box" });
  const bufferBox = h("div", { id: "buffer-box" }, h("p", { class: "muted" }, "loading…"));
  setPage(run.name, crumbs, h("h1", {}, run.name, h("span", { class: "muted" }, ` (${run.kind} run, ${run.method || ""})`)),
    facts, ...notes, h("h2", {}, "Training curves"), h("div", { class: "controls" }, metricSel), curves,
    h("h2", {}, "Zero-shot success over training"), zeroShot,
    h("h2", {}, "Per-level success over evaluations"), heat,
    h("h2", {}, "What the curriculum's buffer held"), bufferBox);
  for (const name of chosen) await addCurve(name);
  const evals = await api(`/api/run/${rid}/evaluations`);
  drawZeroShot(run, evals, zeroShot);
  drawHeatmaps(run, evals, heat);
  drawBuffer(rid, run, bufferBox);
}

function drawZeroShot(run, evals, box) {
  if (!evals.sets.length) { box.replaceChildren(h("p", { class: "muted" }, "no zero-shot evaluation recorded (eval.jsonl)")); return; }
  const series = [];
  evals.sets.forEach((set, i) => {
    const colour = COLOURS[i % COLOURS.length];
    series.push({ label: set.set, colour, points: set.evals.map((e) => [e.train_steps ?? e.iteration, e.mean]) });
    const base = run.headroom[set.set];
    if (base && set.evals.length) {
      const xs = set.evals.map((e) => e.train_steps ?? e.iteration);
      series.push({ label: `${set.set} random policy`, colour, dashed: true,
        points: [[Math.min(...xs), base.random_policy], [Math.max(...xs), base.random_policy]] });
    }
  });
  box.replaceChildren(lineChart(series, { title: "mean over lanes (dashed: the random policy's success)", xLabel: "training agent-steps per lane",
    yMin: 0, yMax: 1, percent: true, width: 640, height: 320 }));
  const table = h("table", { id: "zero-shot-table" }, h("tr", {}, h("th", {}, "set"), h("th", { class: "num" }, "levels"),
    h("th", { class: "num" }, "first"), h("th", { class: "num" }, "last"), h("th", {}, "last, per lane"),
    h("th", { class: "num" }, "random policy"), h("th", { class: "num" }, "solvable ≥")),
  evals.sets.map((set) => {
    const first = set.evals[0], last = set.evals[set.evals.length - 1], base = run.headroom[set.set];
    return h("tr", {}, h("td", {}, set.set), h("td", { class: "num" }, set.levels), h("td", { class: "num" }, pct(first.mean)),
      h("td", { class: "num" }, pct(last.mean)), h("td", {}, Object.entries(last.lanes).map(([k, v]) => `${k}: ${pct(v)}`).join(", ")),
      h("td", { class: "num" }, pct(base && base.random_policy)), h("td", { class: "num" }, pct(base && base.solvable)));
  }));
  box.append(table);
}

function drawHeatmaps(run, evals, box) {
  if (!evals.sets.length) { box.replaceChildren(h("p", { class: "muted" }, "no evaluation recorded")); return; }
  const setSel = h("select", { id: "heatmap-set" }, evals.sets.map((st, i) => h("option", { value: i }, `${st.set} (${st.levels} levels)`)));
  const laneSel = h("select", { id: "heatmap-lane" });
  const orderSel = h("select", { id: "heatmap-order" }, h("option", { value: "index" }, "level order"),
    h("option", { value: "last" }, "by last success"), h("option", { value: "gain" }, "by gain over training"));
  const area = h("div", { class: "heatmap-wrap", id: "heatmap" });
  let collectionNames = {};
  async function draw() {
    const set = evals.sets[setSel.value];
    const matrix = set.matrix[laneSel.value] || set.matrix.mean;
    const cid = run.collections.sets[set.set];
    let names = collectionNames[cid];
    if (cid && !names) {
      const c = await api(`/api/collection/${cid}`);
      names = collectionNames[cid] = c.rows.map((r) => r.name);
    }
    const order = matrix.map((_, i) => i);
    const lastOf = (row) => { for (let e = row.length - 1; e >= 0; e--) if (row[e] !== null) return row[e]; return -1; };
    const firstOf = (row) => { for (const v of row) if (v !== null) return v; return 0; };
    if (orderSel.value === "last") order.sort((a, b) => lastOf(matrix[b]) - lastOf(matrix[a]));
    if (orderSel.value === "gain") order.sort((a, b) => (lastOf(matrix[b]) - firstOf(matrix[b])) - (lastOf(matrix[a]) - firstOf(matrix[a])));
    const cols = set.evals.length, cell = Math.max(4, Math.min(40, Math.floor(900 / Math.max(cols, 1))));
    const rowH = matrix.length > 120 ? 4 : matrix.length > 60 ? 7 : 12, LW = rowH >= 12 ? 150 : 40, TOP = 30;
    const svgEl = s("svg", { width: LW + cols * cell + 10, height: TOP + matrix.length * rowH + 10, id: "heatmap-svg" });
    set.evals.forEach((e, j) => {
      if (j % Math.max(1, Math.ceil(40 / cell)) === 0) svgEl.append(s("text", { x: LW + j * cell, y: 22, "font-size": 9 }, num(e.train_steps ?? e.iteration)));
    });
    order.forEach((i, r) => {
      const name = names ? names[i] : `level ${i}`;
      if (rowH >= 12) svgEl.append(s("text", { x: LW - 4, y: TOP + r * rowH + rowH - 2, "text-anchor": "end", "font-size": 10 }, name.length > 22 ? name.slice(0, 21) + "…" : name));
      matrix[i].forEach((v, j) => {
        const rect = s("rect", { x: LW + j * cell, y: TOP + r * rowH, width: cell - 1, height: rowH - 1, fill: heatColour(v), class: "heat-cell" },
          s("title", {}, `${name} · iteration ${set.evals[j].iteration} · ${pct(v)}`));
        if (cid) { rect.style.cursor = "pointer"; rect.addEventListener("click", () => { location.hash = `#/level/${cid}/${i}`; }); }
        svgEl.append(rect);
      });
    });
    area.replaceChildren(svgEl);
  }
  function fillLanes() {
    const set = evals.sets[setSel.value];
    laneSel.replaceChildren(h("option", { value: "mean" }, "mean over lanes"), ...set.lanes.map((l) => h("option", { value: l }, l)));
  }
  setSel.addEventListener("input", () => { fillLanes(); draw(); });
  laneSel.addEventListener("input", draw);
  orderSel.addEventListener("input", draw);
  fillLanes();
  const legend = h("span", { class: "muted" }, "success: ", [0, 0.25, 0.5, 0.75, 1].map((v) => h("span", {},
    h("span", { class: "legend-swatch", style: `background:${heatColour(v)}` }), pct(v, 0), " ")),
  h("span", { class: "legend-swatch", style: `background:${heatColour(null)}` }), "not evaluated");
  box.replaceChildren(h("div", { class: "controls" }, h("label", {}, "set ", setSel), h("label", {}, "lane ", laneSel),
    h("label", {}, "rows ", orderSel), legend), h("p", { class: "muted" }, "rows: levels; columns: evaluations (x: training agent-steps); click a cell to open the level"), area);
  draw();
}

async function drawBuffer(rid, run, box) {
  if (["dr", "v-uniform"].includes(run.method)) {
    box.replaceChildren(h("p", { class: "muted", id: "buffer-none" }, `${run.method} keeps no level buffer: every level is drawn fresh`));
    return;
  }
  const data = await api(`/api/run/${rid}/buffer`);
  if (!data.snapshots.length) {
    box.replaceChildren(h("p", { class: "muted", id: "buffer-none" },
      "this run recorded no buffer (buffer.jsonl): a run without evaluations, or one made before vsfl recorded it"));
    return;
  }
  const lanes = [...new Set(data.snapshots.map((x) => x.lane))];
  const byLane = (lane) => data.snapshots.filter((x) => x.lane === lane);
  const charts = h("div", { class: "charts" },
    lineChart(lanes.map((lane) => ({ label: lane, points: byLane(lane).map((x) => [x.train_steps ?? x.iteration, x.mean_score]) })),
      { title: `buffer mean ${data.snapshots[0].score}`, xLabel: "training agent-steps per lane" }),
    lineChart(lanes.map((lane) => ({ label: lane, points: byLane(lane).map((x) => [x.train_steps ?? x.iteration, x.size]) })),
      { title: "levels held", xLabel: "training agent-steps per lane", yMin: 0 }));
  const snapSel = h("select", { id: "buffer-snapshot" }, data.snapshots.map((x, i) => h("option", { value: i },
    `iteration ${x.iteration} · ${x.lane} · ${x.size} levels`)));
  snapSel.value = String(data.snapshots.length - 1);
  const top = h("input", { type: "number", id: "buffer-top", min: 1, value: 48 });
  const tiles = h("div", { class: "tiles", id: "buffer-tiles" });
  const caption = h("p", { class: "muted", id: "buffer-caption" });
  const cache = {};
  async function rowsOf(cid) {
    if (!cache[cid]) cache[cid] = (await api(`/api/collection/${cid}`)).rows;
    return cache[cid];
  }
  async function draw() {
    const snap = data.snapshots[snapSel.value];
    const shown = snap.entries.slice(0, Math.max(1, Number(top.value) || 48));
    const out = [];
    for (const entry of shown) {
      const extra = `${snap.score} ${num(entry.score)}` + (entry.success !== undefined ? ` · p ${pct(entry.success, 0)}` : "") +
        (entry.staleness !== undefined ? ` · stale ${entry.staleness}` : "") +
        (entry.collection !== undefined && entry.collection === data.collections.online ? " · added online" : "");
      if (entry.collection === undefined) { out.push(h("div", { class: "tile" }, h("div", { class: "caption" }, entry.hash || `pool level ${entry.pool_index}`), h("div", { class: "stats" }, extra))); continue; }
      const rows = await rowsOf(entry.collection);
      out.push(tileFor(entry.collection, rows[entry.index], extra));
    }
    tiles.replaceChildren(...out);
    caption.textContent = `iteration ${snap.iteration} (${num(snap.train_steps)} training steps), ${snap.lane}: ${snap.size} levels held, ` +
      `the ${shown.length} of highest ${snap.score} shown`;
  }
  snapSel.addEventListener("input", draw);
  top.addEventListener("input", draw);
  box.replaceChildren(charts, h("div", { class: "controls" }, h("label", {}, "snapshot ", snapSel), h("label", {}, "show the top ", top)), caption, tiles);
  draw();
}

// ------------------------------------------------------------------------------ a sweep
async function sweepPage(wid) {
  const sweep = await api(`/api/sweep/${wid}`);
  const sets = [...new Set(sweep.runs.flatMap((r) => Object.keys(r.final_success)))];
  const table = h("table", { id: "sweep-runs" },
    h("tr", {}, h("th", {}, "run"), h("th", {}, "method"), h("th", {}, "preset"), h("th", { class: "num" }, "seeds"),
      h("th", { class: "num" }, "steps"), h("th", { class: "num" }, "evaluations"), sets.map((x) => h("th", { class: "num" }, x))),
    sweep.runs.map((r) => h("tr", {}, h("td", {}, h("a", { href: `#/run/${r.id}` }, r.name)), h("td", {}, r.method || ""),
      h("td", {}, r.preset || ""), h("td", { class: "num" }, (r.seeds || []).length), h("td", { class: "num" }, num(r.steps)),
      h("td", { class: "num" }, r.evaluations), sets.map((x) => h("td", { class: "num" }, pct(r.final_success[x]))))));
  setPage(sweep.name, [[sweep.name, null]], h("h1", {}, sweep.name, h("span", { class: "muted" }, ` (sweep, ${sweep.runs.length} runs)`)),
    h("p", { class: "muted" }, sweep.path), h("p", {}, "last zero-shot success per set, mean over lanes:"), table,
    sweep.not_started.length ? h("p", { id: "sweep-not-started" }, `not started when vsfl view began (no run.json; ` +
      `restart vsfl view to see them): ${sweep.not_started.join(", ")}`) : null);
}

// ------------------------------------------------------------------------------ router
async function route() {
  pageTimers.forEach(clearInterval);
  pageTimers = [];
  const parts = location.hash.replace(/^#\/?/, "").split("/").filter(Boolean);
  window.scrollTo(0, 0);
  try {
    if (!parts.length) await homePage();
    else if (parts[0] === "collection") await collectionPage(parts[1], parts[2]);
    else if (parts[0] === "level") await levelPage(parts[1], Number(parts[2]));
    else if (parts[0] === "run") await runPage(parts[1]);
    else if (parts[0] === "sweep") await sweepPage(parts[1]);
    else throw new Error(`no such page: ${location.hash}`);
    document.body.dataset.page = parts[0] || "home";
  } catch (err) {
    showError(err);
  }
}
window.addEventListener("hashchange", route);
route();
